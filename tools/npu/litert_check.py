#!/usr/bin/env python3
"""Runs an exported TFLite file (`quantize export`) with TFLite's own int8 reference kernels
(LiteRT, `OpResolverType.BUILTIN_REF`, the arithmetic TFLite Micro's reference ops and
CMSIS-NN reproduce) on a Cornell-format folder, and compares every output map with the
eca-grasp runtime's on the same network input.

Per image:
  1. `quantize detect --blob M --rgb R --depth D --save-frame F`: the runtime's int8 network
     input (HWC, the bytes of the input tensor; NHWC with N = 1 for TFLite);
  2. LiteRT runs the .tflite file on F; its four int8 maps are written planar (pos, cos, sin,
     width), the layout of `detect --save-maps`;
  3. `quantize detect --blob M --input-raw F --compare-maps L --json J`: the runtime on the
     same input, the per-map differences and whether the top-1 grasps decoded from both
     agree (the Cornell rectangle metric, as `eval`'s int8-vs-float agreement).

A 16x8 model (`quantize --precision int16`, then `export`) takes and gives int16: the frame
and the maps are then two bytes a value (little-endian), as `detect` reads and writes them
for an int16 blob, and the differences are in int16 steps. A mixed model (`--precision
auto`) takes its input tensor's type and gives its heads' (each its own width).

Prints a per-network summary (images with byte-identical maps, per-map max |difference|,
pixels that differ, top-1 agreement) and exits 1 when a requirement given on the command
line fails (--exact: every map byte-identical; --min-agree N: at least N images agree).
Only numpy and ai-edge-litert are needed (see .ci/npu-venv.sh).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

HEADS = ["pos_output", "cos_output", "sin_output", "width_output"]

_interp = None


def fail(msg):
    print(f"litert_check: {msg}", file=sys.stderr)
    sys.exit(2)


def samples(data):
    """Every pcdXXXX stem with both an r.png and a d.tiff, sorted."""
    out = []
    for r in sorted(Path(data).rglob("pcd*r.png")):
        stem = str(r)[: -len("r.png")]
        if Path(stem + "d.tiff").is_file():
            out.append(stem)
    return out


def _init(tflite):
    global _interp
    from ai_edge_litert.interpreter import Interpreter, OpResolverType

    _interp = Interpreter(
        model_path=tflite,
        experimental_op_resolver_type=OpResolverType.BUILTIN_REF,
    )
    _interp.allocate_tensors()


def run_litert(frame_path, maps_path):
    import numpy as np

    it = _interp
    inp = it.get_input_details()[0]
    x = np.fromfile(frame_path, dtype=inp["dtype"])
    if x.size != int(np.prod(inp["shape"])):
        raise RuntimeError(
            f"{frame_path}: {x.size} bytes, the model's input has {int(np.prod(inp['shape']))}"
        )
    it.set_tensor(inp["index"], x.reshape(inp["shape"]))
    it.invoke()
    by_name = {o["name"]: o for o in it.get_output_details()}
    planes = []
    for h in HEADS:
        if h not in by_name:
            raise RuntimeError(f"the model has no output named {h}")
        planes.append(it.get_tensor(by_name[h]["index"]).reshape(-1))
    planes = np.concatenate(planes)
    if planes.dtype not in (np.int8, np.int16):
        raise RuntimeError(f"outputs of type {planes.dtype}, not int8 or int16")
    planes.tofile(maps_path)


def one(args):
    quantize, blob, stem, work = args
    name = Path(stem).name
    frame = os.path.join(work, name + ".frame.bin")
    maps = os.path.join(work, name + ".litert.bin")
    out_json = os.path.join(work, name + ".compare.json")
    for p in (frame, maps, out_json):
        if os.path.exists(p):
            os.remove(p)
    cmd = [quantize, "detect", "--blob", blob, "--rgb", stem + "r.png",
           "--depth", stem + "d.tiff", "--save-frame", frame, "--schedule", "tensors"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {r.stderr.strip()}")
    run_litert(frame, maps)
    cmd = [quantize, "detect", "--blob", blob, "--input-raw", frame,
           "--compare-maps", maps, "--json", out_json, "--schedule", "tensors"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {r.stderr.strip()}")
    with open(out_json) as f:
        res = json.load(f)
    res["image"] = name
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quantize", required=True, help="the quantize binary")
    ap.add_argument("--blob", required=True)
    ap.add_argument("--tflite", required=True)
    ap.add_argument("--data", required=True, help="Cornell-format folder")
    ap.add_argument("--name", default=None, help="network name for the report")
    ap.add_argument("--images", type=int, default=0, help="at most this many images (0: all)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--exact", action="store_true",
                    help="fail unless every map of every image is byte-identical")
    ap.add_argument("--min-agree", type=int, default=None,
                    help="fail unless at least this many images' top-1 grasps agree")
    ap.add_argument("--json", default=None, help="write the per-image results here")
    ap.add_argument("--work", default=None, help="folder for the frames and maps")
    a = ap.parse_args()
    for p, what in ((a.quantize, "--quantize"), (a.blob, "--blob"), (a.tflite, "--tflite")):
        if not os.path.isfile(p):
            fail(f"{what} {p}: no such file")
    if not os.path.isdir(a.data):
        fail(f"--data {a.data}: no such folder")
    try:
        import ai_edge_litert  # noqa: F401
        import numpy  # noqa: F401
    except ImportError as e:
        fail(f"LiteRT is not installed in this Python ({sys.executable}): {e}; run .ci/npu-venv.sh")
    stems = samples(a.data)
    if a.images > 0:
        stems = stems[: a.images]
    if not stems:
        fail(f"--data {a.data}: no pcdXXXXr.png / d.tiff pairs")
    name = a.name or Path(a.tflite).stem
    work = a.work or tempfile.mkdtemp(prefix="litert-check-")
    os.makedirs(work, exist_ok=True)
    jobs = [(a.quantize, a.blob, s, work) for s in stems]
    try:
        with ProcessPoolExecutor(max_workers=max(1, a.jobs), initializer=_init,
                                 initargs=(a.tflite,)) as ex:
            results = list(ex.map(one, jobs))
    except RuntimeError as e:
        fail(str(e))
    n = len(results)
    identical = sum(1 for r in results if r["compare"]["identical"])
    agree = sum(1 for r in results if r["compare"]["agree"])
    print(f"network {name}: {n} images ({a.data}), LiteRT BUILTIN_REF vs the eca-grasp runtime")
    print(f"  byte-identical maps (all four): {identical}/{n}")
    for k, h in enumerate(HEADS):
        mx = max(r["compare"]["maps"][k]["max_abs_diff"] for r in results)
        px = sum(r["compare"]["maps"][k]["differing"] for r in results)
        tot = sum(r["compare"]["maps"][k]["pixels"] for r in results)
        print(f"  {h:<13} max |diff| {mx:3d} LSB, differing pixels {px}/{tot}"
              f" ({100.0 * px / tot:.3f}%)")
    print(f"  top-1 grasps agree: {agree}/{n}")
    bad = [r["image"] for r in results if not r["compare"]["agree"]]
    if bad:
        print(f"  disagree on: {' '.join(bad)}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"network": name, "images": n, "identical": identical, "agree": agree,
                       "results": results}, f, indent=1)
    ok = True
    if a.exact and identical != n:
        print(f"FAIL: --exact, but {n - identical} of {n} images have maps that differ")
        ok = False
    if a.min_agree is not None and agree < a.min_agree:
        print(f"FAIL: top-1 agreement {agree}/{n} is below --min-agree {a.min_agree}")
        ok = False
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
