#!/usr/bin/env python3
"""Run Arm's Vela on int8 TFLite files for named Ethos-U configurations and tabulate its estimates.

For every file and every configuration this runs

    vela FILE --accelerator-config ACC --config Arm/vela.ini --system-config SYS --memory-mode MEM
         --show-cpu-operations --output-dir DIR/<file>/<config>

reads `<name>_summary_<SYS>.csv` (inference time, SRAM / flash / DRAM used, NN MACs, cycles) and
the console summary ("CPU operators = N", "NPU operators = N", the `CPU: ...` lines that
--show-cpu-operations adds and the "Warning (supported operators)" blocks that say why an
operator fell back), and prints one markdown table per network.

Only the Python standard library is used: any python3 runs this; Vela is found through --vela,
then $VELA, then `vela` on PATH (e.g. the venv from .ci/npu-venv.sh).

Exit status: 0 on success, 1 with --require-npu-only when any file has CPU operators, 2 on any
error (Vela missing or failing, unreadable output).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

PROG = "vela_report"


@dataclass(frozen=True)
class Config:
    name: str
    accelerator: str
    system_config: str
    memory_mode: str
    note: str


# The system configs and memory modes are sections of Vela's bundled Arm/vela.ini.
# The U55 and U65 rows are Vela's own defaults (what it picks, with a warning, when none is
# named); the U85 row is Vela's default for the U85 too (an application-class system with DRAM).
# ethos-u85-256-flash is an MCU-style U85 system (SRAM + flash, like the U55 rows); it is not in
# the default set.
CONFIGS = {
    c.name: c
    for c in [
        Config("ethos-u55-256", "ethos-u55-256", "Ethos_U55_High_End_Embedded", "Shared_Sram",
               "SRAM 4 GB/s, flash 0.5 GB/s"),
        Config("ethos-u55-128", "ethos-u55-128", "Ethos_U55_High_End_Embedded", "Shared_Sram",
               "SRAM 4 GB/s, flash 0.5 GB/s"),
        Config("ethos-u65-256", "ethos-u65-256", "Ethos_U65_Client_Server", "Dedicated_Sram_384KB",
               "SRAM 16 GB/s, DRAM 12 GB/s"),
        Config("ethos-u85-256", "ethos-u85-256", "Ethos_U85_SYS_DRAM_Mid", "Dedicated_Sram_384KB",
               "SRAMx2 32 GB/s, DRAM 12 GB/s"),
        Config("ethos-u85-256-flash", "ethos-u85-256", "Ethos_U85_SYS_Flash_High", "Shared_Sram",
               "SRAMx2 16 GB/s, flash 0.5 GB/s"),
    ]
}
DEFAULT_CONFIGS = ["ethos-u55-256", "ethos-u55-128", "ethos-u65-256", "ethos-u85-256"]
ACCELERATORS = [
    "ethos-u55-32", "ethos-u55-64", "ethos-u55-128", "ethos-u55-256", "ethos-u65-256",
    "ethos-u65-512", "ethos-u85-128", "ethos-u85-256", "ethos-u85-512", "ethos-u85-1024",
    "ethos-u85-2048",
]


class ReportError(Exception):
    pass


def parse_config(spec: str) -> Config:
    """A name from CONFIGS, or ACCELERATOR:SYSTEM_CONFIG:MEMORY_MODE."""
    if spec in CONFIGS:
        return CONFIGS[spec]
    parts = spec.split(":")
    if len(parts) == 3 and all(parts):
        acc, sys_cfg, mem = parts
        if acc not in ACCELERATORS:
            raise ReportError(f"--config {spec}: unknown accelerator '{acc}' (one of {', '.join(ACCELERATORS)})")
        return Config(spec, acc, sys_cfg, mem, "custom")
    raise ReportError(
        f"--config {spec}: not one of {', '.join(CONFIGS)} nor ACCELERATOR:SYSTEM_CONFIG:MEMORY_MODE"
    )


def find_vela(explicit: str | None) -> str:
    cand = explicit or os.environ.get("VELA") or shutil.which("vela")
    if not cand:
        raise ReportError("vela not found: pass --vela PATH, set $VELA, or put vela on PATH (.ci/npu-venv.sh)")
    path = shutil.which(cand) or cand
    if not (os.path.isfile(path) and os.access(path, os.X_OK)):
        raise ReportError(f"vela '{cand}' is not an executable file")
    return path


def vela_version(vela: str) -> str:
    try:
        p = subprocess.run([vela, "--version"], capture_output=True, text=True, timeout=120)
    except OSError as e:
        raise ReportError(f"cannot run {vela}: {e}") from e
    if p.returncode != 0:
        raise ReportError(f"{vela} --version failed (exit {p.returncode}): {last_line(p.stderr or p.stdout)}")
    return p.stdout.strip().splitlines()[-1].strip() if p.stdout.strip() else "?"


def last_line(text: str) -> str:
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else "(no output)"


WARN_RE = re.compile(r"^Warning \(supported operators\) operator: (\S+?), ofm: '(.*)'\s*$")
CPU_LINE_RE = re.compile(r"^\s*CPU: (\S+) = (.*?) \(outputs (\[.*?\])\)\s*$")
COUNT_RE = {
    "cpu": re.compile(r"^CPU operators = (\d+)", re.M),
    "npu": re.compile(r"^NPU operators = (\d+)", re.M),
}


def parse_console(text: str) -> dict:
    counts = {}
    for key, rx in COUNT_RE.items():
        m = rx.search(text)
        if not m:
            raise ReportError(f"Vela's console summary has no '{key.upper()} operators = N' line")
        counts[key] = int(m.group(1))
    # "Warning (supported operators) operator: OP, ofm: 'NAME'" then "Reason: ..." and detail lines
    # up to a blank line: why each operator was left to the CPU.
    reasons = {}
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = WARN_RE.match(lines[i])
        if m:
            op, ofm = m.group(1), m.group(2)
            reason, detail = "", []
            j = i + 1
            while j < len(lines) and lines[j].strip():
                if lines[j].startswith("Reason:") and not reason:
                    reason = lines[j][len("Reason:"):].strip()
                else:
                    detail.append(lines[j].rstrip())
                j += 1
            reasons.setdefault(ofm, []).append({"op": op, "reason": reason, "detail": detail})
            i = j
        else:
            i += 1
    cpu_ops = []
    for ln in lines:
        m = CPU_LINE_RE.match(ln)
        if m:
            kind, name, shape = m.groups()
            why = reasons.get(name, [])
            cpu_ops.append({
                "name": name,
                "vela_type": kind,
                "tflite_op": why[0]["op"] if why else None,
                "output_shape": shape,
                "reasons": [w["reason"] for w in why],
                "reason_detail": [w["detail"] for w in why],
            })
    # Warnings for ofms that are not among the CPU lines (e.g. the op was otherwise handled).
    other = [{"ofm": k, **w} for k, ws in reasons.items() if k not in {c["name"] for c in cpu_ops} for w in ws]
    m = re.search(r"^Accelerator clock\s+(\d+(?:\.\d+)?) MHz", text, re.M)
    return {
        "cpu_operators": counts["cpu"],
        "npu_operators": counts["npu"],
        "cpu_ops": cpu_ops,
        "other_warnings": other,
        "console_clock_mhz": float(m.group(1)) if m else None,
    }


def fnum(row: dict, key: str, csv_path: str) -> float:
    try:
        return float(row[key])
    except (KeyError, ValueError) as e:
        raise ReportError(f"{csv_path}: no numeric '{key}' field") from e


def run_one(vela: str, vela_ini: str, tfl: str, cfg: Config, out_dir: str, extra: list[str], keep: bool) -> dict:
    os.makedirs(out_dir, exist_ok=True)
    cmd = [
        vela, tfl,
        "--accelerator-config", cfg.accelerator,
        "--config", vela_ini,
        "--system-config", cfg.system_config,
        "--memory-mode", cfg.memory_mode,
        "--show-cpu-operations",
        "--output-dir", out_dir,
        *extra,
    ]
    t0 = time.monotonic()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True)
    except OSError as e:
        raise ReportError(f"cannot run {vela}: {e}") from e
    seconds = time.monotonic() - t0
    log = os.path.join(out_dir, "vela.log")
    with open(log, "w") as f:
        f.write("$ " + " ".join(cmd) + "\n" + p.stdout + ("\n--- stderr\n" + p.stderr if p.stderr else ""))
    where = f"log {log}" if keep else "rerun with --output-dir DIR to keep Vela's log"
    if p.returncode != 0:
        status = f"signal {-p.returncode}" if p.returncode < 0 else f"exit {p.returncode}"
        raise ReportError(
            f"vela failed on {tfl} for {cfg.name} ({status}): {last_line(p.stderr + p.stdout)} ({where})"
        )
    stem = os.path.splitext(os.path.basename(tfl))[0]
    csv_path = os.path.join(out_dir, f"{stem}_summary_{cfg.system_config}.csv")
    if not os.path.isfile(csv_path):
        raise ReportError(f"vela wrote no {os.path.basename(csv_path)} for {tfl} / {cfg.name} ({where})")
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ReportError(f"{csv_path}: empty")
    row = rows[0]
    try:
        console = parse_console(p.stdout)
    except ReportError as e:
        raise ReportError(f"{tfl} / {cfg.name}: {e} ({where})") from e
    return {
        "file": tfl,
        "network": stem,
        "config": cfg.name,
        "accelerator": cfg.accelerator,
        "accelerator_configuration": row.get("accelerator_configuration"),
        "system_config": cfg.system_config,
        "memory_mode": cfg.memory_mode,
        "clock_mhz": fnum(row, "core_clock", csv_path) / 1e6,
        "inference_time_ms": fnum(row, "inference_time", csv_path) * 1e3,
        "inferences_per_second": fnum(row, "inferences_per_second", csv_path),
        "sram_used_kib": fnum(row, "sram_memory_used", csv_path),
        "off_chip_flash_used_kib": fnum(row, "off_chip_flash_memory_used", csv_path),
        "dram_used_kib": fnum(row, "dram_memory_used", csv_path),
        "on_chip_flash_used_kib": fnum(row, "on_chip_flash_memory_used", csv_path),
        "arena_cache_size": fnum(row, "arena_cache_size", csv_path),
        "nn_macs": int(fnum(row, "nn_macs", csv_path)),
        "cycles_total": int(fnum(row, "cycles_total", csv_path)),
        "cycles_npu": int(fnum(row, "cycles_npu", csv_path)),
        "compile_seconds": round(seconds, 3),
        **console,
        "extra_vela_args": extra,
        "summary_csv": csv_path,
        "log": log,
    }


def kib_mb(kib: float) -> str:
    return f"{kib:.1f} KiB ({kib * 1024 / 1e6:.2f} MB)"


def markdown(results: list[dict]) -> str:
    out = []
    by_file: dict[str, list[dict]] = {}
    for r in results:
        by_file.setdefault(r["file"], []).append(r)
    for tfl, rs in by_file.items():
        size = os.path.getsize(tfl) if os.path.exists(tfl) else 0
        out.append(f"### {rs[0]['network']} ({tfl}, {size} bytes)\n")
        out.append(
            "| config | system config | memory mode | clock | inference (ms) | frames/s | SRAM used | "
            "off-chip flash used | DRAM used | NN MACs | NPU ops | CPU ops | compile (s) |"
        )
        out.append("|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for r in rs:
            extra = f" `{' '.join(r['extra_vela_args'])}`" if r["extra_vela_args"] else ""
            out.append(
                f"| {r['config']}{extra} | {r['system_config']} | {r['memory_mode']} | {r['clock_mhz']:.0f} MHz | "
                f"{r['inference_time_ms']:.2f} | {r['inferences_per_second']:.1f} | {kib_mb(r['sram_used_kib'])} | "
                f"{r['off_chip_flash_used_kib']:.1f} KiB | {r['dram_used_kib']:.1f} KiB | {r['nn_macs'] / 1e9:.3f} G | "
                f"{r['npu_operators']} | {r['cpu_operators']} | {r['compile_seconds']:.2f} |"
            )
        fallbacks = [(r["config"], op) for r in rs for op in r["cpu_ops"]]
        if fallbacks:
            out.append("")
            out.append("CPU fallbacks:")
            seen = set()
            for cfgname, op in fallbacks:
                key = (op["name"], tuple(op["reasons"]))
                cfgs = [c for c, o in fallbacks if (o["name"], tuple(o["reasons"])) == key]
                if key in seen:
                    continue
                seen.add(key)
                why = "; ".join(op["reasons"]) or "(Vela gave no reason)"
                out.append(
                    f"- `{op['name']}` ({op['tflite_op'] or op['vela_type']}, output {op['output_shape']}) "
                    f"on {', '.join(cfgs)}: {why}"
                )
        out.append("")
    out.append("MB = 10^6 bytes; KiB = 1024 bytes. Times are Vela's static estimates, not measurements;")
    out.append("where CPU ops > 0 they cover the NPU part only (the CPU operators' time is not included).")
    return "\n".join(out)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description="Run Vela on int8 TFLite files for named Ethos-U configurations; print markdown tables.",
        epilog="configurations: " + "; ".join(
            f"{c.name} = {c.accelerator} {c.system_config} {c.memory_mode}" for c in CONFIGS.values()
        ) + f". Default: {', '.join(DEFAULT_CONFIGS)}.",
    )
    ap.add_argument("tflite", nargs="+", help="int8 .tflite file(s)")
    ap.add_argument("--config", action="append", metavar="NAME",
                    help="configuration name, or ACCELERATOR:SYSTEM_CONFIG:MEMORY_MODE (repeatable; default all four)")
    ap.add_argument("--require-npu-only", action="store_true",
                    help="exit 1 when any file has CPU operators > 0")
    ap.add_argument("--json", metavar="OUT", help="write machine-readable results here")
    ap.add_argument("--vela", metavar="PATH", help="the vela executable (default $VELA, then vela on PATH)")
    ap.add_argument("--vela-config", default="Arm/vela.ini", metavar="INI",
                    help="Vela .ini holding the system configs and memory modes (default Arm/vela.ini, Vela's bundled file)")
    ap.add_argument("--output-dir", metavar="DIR",
                    help="keep Vela's outputs (optimised tflite, summary CSV, console log) here; default a temporary directory")
    ap.add_argument("--optimise", choices=["Size", "Performance"], help="passed to Vela")
    ap.add_argument("--arena-cache-size", type=int, metavar="BYTES", help="passed to Vela")
    ap.add_argument("--vela-arg", action="append", default=[], metavar="ARG",
                    help="any further argument for Vela, e.g. --vela-arg=--verbose-performance (repeatable)")
    args = ap.parse_args(argv)

    try:
        configs = [parse_config(c) for c in (args.config or DEFAULT_CONFIGS)]
        for t in args.tflite:
            if not os.path.isfile(t):
                raise ReportError(f"{t}: no such file")
        vela = find_vela(args.vela)
        version = vela_version(vela)
        extra = list(args.vela_arg)
        if args.optimise:
            extra += ["--optimise", args.optimise]
        if args.arena_cache_size is not None:
            extra += ["--arena-cache-size", str(args.arena_cache_size)]

        tmp = None
        out_root = args.output_dir
        if out_root is None:
            tmp = tempfile.TemporaryDirectory(prefix="vela_report-")
            out_root = tmp.name
        results = []
        try:
            for i, t in enumerate(args.tflite):
                stem = os.path.splitext(os.path.basename(t))[0]
                for cfg in configs:
                    d = os.path.join(out_root, f"{i:02d}-{stem}", cfg.name.replace(":", "_"))
                    results.append(run_one(vela, args.vela_config, t, cfg, d, extra, args.output_dir is not None))
        finally:
            if tmp is not None and args.output_dir is None:
                tmp.cleanup()
                for r in results:
                    r["summary_csv"] = r["log"] = None
    except ReportError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2

    print(f"Vela {version} ({vela}), Vela config {args.vela_config}\n")
    print(markdown(results))

    if args.json:
        with open(args.json, "w") as f:
            json.dump({"vela": vela, "vela_version": version, "vela_config": args.vela_config,
                       "results": results}, f, indent=2)
            f.write("\n")

    if args.require_npu_only:
        bad = [r for r in results if r["cpu_operators"] > 0]
        if bad:
            for r in bad:
                names = ", ".join(
                    f"{o['name']} ({o['tflite_op'] or o['vela_type']}: {'; '.join(o['reasons']) or 'no reason given'})"
                    for o in r["cpu_ops"]
                ) or "(not listed)"
                print(f"{PROG}: FAIL: {r['file']} on {r['config']}: {r['cpu_operators']} CPU operator(s): {names}",
                      file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
