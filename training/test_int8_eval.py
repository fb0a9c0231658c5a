"""Test of `train.py --int8-eval` (the int8 runtime inside the training loop, through the
eca_grasp bindings), on scenes `quantize synth` writes.

    QUANTIZE_BIN=target/release/quantize PYTHONPATH=<folder with eca_grasp> \
        python training/test_int8_eval.py

Needs torch (the training venv), the eca_grasp module importable (.ci/python.sh puts the one
it builds on PYTHONPATH) and the `quantize` binary ($QUANTIZE_BIN, else target/release/quantize).
Exits non-zero on any failure; about 40 s on 2 cores.

Each run starts from the shipped ECA-GraspNet C=16 weights (--init) at lr 1e-6, so that the
figures are not those of a random network (which finds no grasp, in float and in int8 alike):

  1. Cornell format, 6 generated scenes, image-wise 3-fold (2 validation images), 2 epochs of one
     step: every epoch's log record has the int8 fields (int8_correct, int8_n, int8_acc,
     int8_agreement, int8_float_correct) and no int8_error; int8_n = val_n; the Rust float
     reference on the same weights and images scores what PyTorch scores (int8_float_correct =
     val_correct, which is above 0); the stdout line shows them.
  2. The logged int8 figures are the runtime's: the `quantize` CLI on the weights and folders the
     run left in runs/<name>/int8/ (quantize --calib, quantize eval --blob) gives the last record's
     int8_correct and int8_agreement; the validation folder holds exactly the run's validation
     images (best.pt) and the calibration folder 3 training images, none of them validation ones;
     the weights file is the last epoch's (last.pt).
  3. Jacquard format (4 generated scenes, image-wise 2-fold, 1 epoch): the int8 fields too, with the
     calibration frames written as Cornell samples of the resized training frames.
  4. Without eca_grasp (a module of that name that fails to import, first on PYTHONPATH):
     a one-line error naming eca_grasp, exit status 2, no traceback, before any training.
  5. Case 1 under torchrun (2 gloo processes, --standalone): the same int8 fields in every
     epoch record, and the CLI on what the run left (runs/<name>/int8/, which rank 0 writes)
     gives its logged int8 figures.
"""
import json
import os
import shutil
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
QUANTIZE = os.environ.get("QUANTIZE_BIN", os.path.join(ROOT, "target", "release", "quantize"))
WEIGHTS = os.path.join(ROOT, "models", "eca-graspnet-c16.safetensors")
INT8_KEYS = ("int8_correct", "int8_n", "int8_acc", "int8_agreement", "int8_float_correct")
results = []


def check(cond, msg):
    results.append(bool(cond))
    print(("ok   " if cond else "FAIL ") + msg, flush=True)


def cli(*args):
    p = subprocess.run([QUANTIZE, *map(str, args)], capture_output=True, text=True)
    return p


def train(tmp, data, name, extra=(), env=None, nproc=None):
    """train.py --int8-eval, as a plain process or under torchrun --standalone (nproc ranks)."""
    launch = [sys.executable] if nproc is None else [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc)]
    cmd = [*launch, os.path.join(HERE, "train.py"), "--data", data, "--runs", os.path.join(tmp, "runs"),
           "--name", name, "--teacher", "none", "--channels", "16", "--input-size", "224", "--batch", "2",
           "--epochs", "2", "--steps-per-epoch", "1", "--lr", "1e-6", "--init", WEIGHTS, "--int8-eval",
           "--int8-calib", "3", "--split", "image", "--folds", "3", "--fold", "0",
           "--threads", "2" if nproc is None else "1", *extra]
    e = dict(os.environ if env is None else env)
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"):
        e.pop(k, None)
    return subprocess.run(cmd, capture_output=True, text=True, env=e)


def records(tmp, name):
    with open(os.path.join(tmp, "runs", name, "log.jsonl")) as f:
        return [json.loads(l) for l in f.read().splitlines() if l.strip()]


def check_records(recs, what, n=2):
    check(len(recs) == n, "%s: %d epoch records" % (what, n))
    for r in recs:
        have = all(k in r for k in INT8_KEYS) and "int8_error" not in r
        check(have, "%s epoch %d: int8 fields %s" % (what, r["epoch"], {k: r.get(k) for k in INT8_KEYS + ("int8_error",)}))
        if have:
            check(r["int8_n"] == r["val_n"] and 0 <= r["int8_agreement"] <= 1
                  and r["int8_acc"] == r["int8_correct"] / r["int8_n"],
                  "%s epoch %d: int8 over the %d validation images, agreement %.2f"
                  % (what, r["epoch"], r["val_n"], r["int8_agreement"]))
            check(r["int8_float_correct"] == r["val_correct"],
                  "%s epoch %d: the Rust float reference scores what PyTorch scores (%d/%d and %d/%d)"
                  % (what, r["epoch"], r["int8_float_correct"], r["int8_n"], r["val_correct"], r["val_n"]))


def main():
    if not (os.path.isfile(QUANTIZE) and os.access(QUANTIZE, os.X_OK)):
        print("FAIL no quantize binary at %s (cargo build --release -p quantize-tool, or set QUANTIZE_BIN)" % QUANTIZE)
        return 1
    try:
        import eca_grasp  # noqa: F401
    except ImportError as e:
        print("FAIL eca_grasp is not importable here (%s); put the built module on PYTHONPATH" % e)
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        # 1. Cornell
        cs = os.path.join(tmp, "cornell")
        check(cli("synth", "--out", cs, "--count", 6).returncode == 0, "quantize synth --count 6")
        p = train(tmp, cs, "c")
        check(p.returncode == 0, "train.py --int8-eval (Cornell) ran (%s)" % p.stderr.strip()[-300:])
        if p.returncode == 0:
            recs = records(tmp, "c")
            check_records(recs, "cornell")
            last = recs[-1]
            check(last.get("val_correct", 0) > 0, "the validation accuracy is not zero (%s/%s): the int8 figures "
                  "are of a network that finds grasps" % (last.get("val_correct"), last.get("val_n")))
            lines = [l for l in p.stdout.splitlines() if l.startswith("epoch ")]
            check(len(lines) == 2 and all(" int8 " in l and "agreement" in l for l in lines),
                  "the per-epoch stdout lines show int8 and agreement: %r" % (lines[-1] if lines else None))

            # 2. the same figures from the CLI on what the run left behind
            base = os.path.join(tmp, "runs", "c", "int8")
            blob = os.path.join(tmp, "cli.egq")
            q = cli("--weights", os.path.join(base, "weights.safetensors"), "--calib", os.path.join(base, "calib"),
                    "--size", 224, "--arch", "eca-graspnet", "--precision", "int8", "--out", blob)
            js = os.path.join(tmp, "cli.json")
            e = cli("eval", "--weights", os.path.join(base, "weights.safetensors"), "--blob", blob,
                    "--data", os.path.join(base, "val"), "--size", 224, "--json", js)
            check(q.returncode == 0 and e.returncode == 0, "quantize + quantize eval on runs/c/int8 (%s)"
                  % (q.stderr + e.stderr).strip()[-200:])
            if e.returncode == 0:
                rep = json.load(open(js))
                check(rep["int8"]["correct"] == last["int8_correct"] and rep["agreement"] == last["int8_agreement"]
                      and rep["float"]["correct"] == last["int8_float_correct"],
                      "the CLI gives the logged int8 %d/%d, agreement %.3f (logged %d, %.3f)"
                      % (rep["int8"]["correct"], rep["int8"]["total"], rep["agreement"], last["int8_correct"],
                         last["int8_agreement"]))
            import torch
            best = torch.load(os.path.join(tmp, "runs", "c", "best.pt"), weights_only=False)
            val = sorted(im["stem"] for im in best["val"]["images"])
            in_val = sorted({f[:7] for f in os.listdir(os.path.join(base, "val"))})
            in_cal = sorted({f[:7] for f in os.listdir(os.path.join(base, "calib"))})
            check(in_val == val and len(val) == last["val_n"] == 2 and len(in_cal) == 3 and not set(in_cal) & set(val),
                  "int8/val = the validation images %s; int8/calib = 3 training images %s" % (in_val, in_cal))
            from safetensors.torch import load_file
            w = load_file(os.path.join(base, "weights.safetensors"))
            ck = torch.load(os.path.join(tmp, "runs", "c", "last.pt"), weights_only=False)["model"]
            check(sorted(w) == sorted(ck) and all(torch.equal(w[k], ck[k].to(w[k].dtype)) for k in w),
                  "int8/weights.safetensors holds the last epoch's weights (last.pt)")

            # 5. under torchrun, 2 gloo processes: rank 0 quantizes and evaluates, the figures
            # are the runtime's on what that run left (as in 2).
            p = train(tmp, cs, "c2", nproc=2)
            check(p.returncode == 0, "torchrun x2 train.py --int8-eval ran (%s)" % p.stderr.strip()[-300:])
            if p.returncode == 0:
                recs2 = records(tmp, "c2")
                check_records(recs2, "torchrun x2")
                base2 = os.path.join(tmp, "runs", "c2", "int8")
                blob2 = os.path.join(tmp, "cli2.egq")
                q = cli("--weights", os.path.join(base2, "weights.safetensors"), "--calib",
                        os.path.join(base2, "calib"), "--size", 224, "--arch", "eca-graspnet", "--precision", "int8",
                        "--out", blob2)
                js2 = os.path.join(tmp, "cli2.json")
                e = cli("eval", "--weights", os.path.join(base2, "weights.safetensors"), "--blob", blob2,
                        "--data", os.path.join(base2, "val"), "--size", 224, "--json", js2)
                ok = q.returncode == 0 and e.returncode == 0
                rep = json.load(open(js2)) if ok else None
                check(ok and rep["int8"]["correct"] == recs2[-1]["int8_correct"]
                      and rep["agreement"] == recs2[-1]["int8_agreement"],
                      "torchrun x2: the CLI gives the logged int8 figures (%s)"
                      % (("CLI %d, %.3f; logged %d, %.3f" % (rep["int8"]["correct"], rep["agreement"],
                                                             recs2[-1]["int8_correct"], recs2[-1]["int8_agreement"]))
                         if ok else (q.stderr + e.stderr).strip()[-200:]))
                check(sorted(os.listdir(base2)) == ["calib", "val", "weights.safetensors"],
                      "torchrun x2: runs/c2/int8 holds calib/, val/ and the weights: %s" % sorted(os.listdir(base2)))

        # 3. Jacquard
        jq = os.path.join(tmp, "jacquard")
        check(cli("synth", "--format", "jacquard", "--out", jq, "--count", 4).returncode == 0,
              "quantize synth --format jacquard --count 4")
        p = train(tmp, jq, "j", ["--format", "jacquard", "--folds", "2", "--epochs", "1"])
        check(p.returncode == 0, "train.py --format jacquard --int8-eval ran (%s)" % p.stderr.strip()[-300:])
        if p.returncode == 0:
            check_records(records(tmp, "j"), "jacquard", n=1)
            cal = sorted(os.listdir(os.path.join(tmp, "runs", "j", "int8", "calib")))
            check(len(cal) == 6 and all(os.path.isfile(os.path.join(tmp, "runs", "j", "int8", "calib", f)) for f in cal),
                  "jacquard calibration: the 2 training frames written as Cornell samples (%s)" % ", ".join(cal))

        # 4. without eca_grasp
        fake = os.path.join(tmp, "fake")
        os.makedirs(fake)
        with open(os.path.join(fake, "eca_grasp.py"), "w") as f:
            f.write("raise ImportError('planted: no eca_grasp here')\n")
        env = dict(os.environ)
        env["PYTHONPATH"] = fake + os.pathsep + env.get("PYTHONPATH", "")
        p = train(tmp, cs, "no", [], env=env)
        err = p.stderr.strip()
        check(p.returncode == 2 and len(err.splitlines()) == 1 and "eca_grasp" in err and "Traceback" not in err
              and not os.path.exists(os.path.join(tmp, "runs", "no", "last.pt")),
              "without eca_grasp: %r" % err[:220])
        shutil.rmtree(os.path.join(tmp, "runs"), ignore_errors=True)

    n_ok = sum(results)
    print("%d passed, %d failed" % (n_ok, len(results) - n_ok))
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
