"""Tests of train.py's distributed path, on tiny generated Cornell-format scenes (CPU, gloo).

    python training/test_ddp.py          # exits non-zero on any failure; 3-4 minutes on 2 cores

What is checked (each check prints ok/FAIL and the measured number):
  1. 2 processes (torchrun --nproc-per-node 2, gloo) give the same final weights as 1 plain
     process with the same global batch and seed. In float64 (--float64, which takes float32
     rounding out of the picture): max abs difference over every state_dict tensor < TOL64.
     In float32 (the default), over all tensors except the 14 conv biases that feed a
     BatchNorm and those BNs' running means (their gradient is zero up to rounding; Adam moves
     them by rounding noise, which differs even between 1 and 2 threads in one process: the
     test prints both): the relative L2 difference < TOL32_REL and every element < TOL32_MAX
     (Adam also turns the rounding noise of any element whose gradient nearly cancels into
     steps of up to lr, so single elements differ by more than rounding, and by how much
     depends on the CPU's kernels); with --freeze-pre-bn-biases every element of every tensor
     < TOL32. A float32 run with the broken sampler must exceed 10 x TOL32_REL.
  2. Resume equals an uninterrupted run: 3 of 8 steps (stopping inside an epoch), then --resume
     to 8; with the same world size (1 -> 1) and with another (2 -> 1, 1 -> 2). float64, < TOL64.
     Also: 2 data-loader workers (--workers 2) give the weights of none.
  3. Sharded evaluation: --eval-only of one checkpoint on 2 processes gives exactly (==) the
     1-process result (every per-image value, accuracy, mean IoU, loss).
  4. The checks can fail: the same comparisons with a deliberately broken sampler (every rank
     takes the same share of the global batch), with another seed, and with the evaluation
     gather switched off must show a difference (asserted).
  5. User errors: a global batch not divisible by the world size, and a --resume with another
     --batch, end with a one-line message and no traceback from train.py.

The scenes: 13 samples (pcd0100-0104, pcd0106-0113) of 80 x 96 pixels, a box on a table with
three grasp rectangles each; the object-wise split makes pcd0102-0104 validation (3 images,
an odd count, so the sharding is uneven) and the other 10 training. Model C = 4, input 64.
"""
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
TRAIN = os.path.join(HERE, "train.py")
TOL64 = 1e-7   # --float64: max abs difference of any weight or buffer between runs that must agree
TOL32 = 1e-4   # float32 (measured: a few 1e-6 to 6e-5, as much as 1 vs 2 threads in ONE process)
TOL32_REL = 1e-3  # float32 without --freeze-pre-bn-biases: ||a - b|| / ||a|| over the tensors compared
                  # (measured 5.8e-05 on an AVX-512 EPYC, whose max element differed by 2.4e-4)
TOL32_MAX = 2e-3  # ... and any one element: a ninth of the 8 steps' summed lr (0.018), Adam's reach
NEG_MIN = 1e-3  # a run that must differ has to differ by at least this much
STEMS = [100, 101, 102, 103, 104] + list(range(106, 114))
DIST_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "GROUP_RANK", "ROLE_RANK",
            "MASTER_ADDR", "MASTER_PORT", "TORCHELASTIC_RUN_ID")

results = []


def check(cond, msg):
    results.append(bool(cond))
    print(("ok   " if cond else "FAIL ") + msg, flush=True)


def make_scenes(root, h=80, w=96):
    """Tiny Cornell-format samples: r.png (RGB), d.tiff (float32 depth, metres), cpos.txt."""
    import tifffile
    from PIL import Image
    for num in STEMS:
        rng = np.random.default_rng(1000 + num)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
        cy, cx = h / 2 + rng.uniform(-6, 6), w / 2 + rng.uniform(-8, 8)
        ang = rng.uniform(0, math.pi)
        half_l, half_w = rng.uniform(10, 16), rng.uniform(4, 7)
        u = (xx - cx) * math.cos(ang) + (yy - cy) * math.sin(ang)
        v = -(xx - cx) * math.sin(ang) + (yy - cy) * math.cos(ang)
        inside = (np.abs(u) <= half_l) & (np.abs(v) <= half_w)
        depth = 0.9 + 0.002 * rng.standard_normal((h, w)) + 0.0005 * (xx - w / 2) / w
        depth[inside] -= rng.uniform(0.03, 0.08)
        rgb = np.empty((h, w, 3), np.float64)
        rgb[:] = rng.uniform(90, 160, 3)
        rgb[inside] = rng.uniform(20, 235, 3)
        rgb += 8 * rng.standard_normal((h, w, 3))
        prefix = os.path.join(root, "%02d" % (num // 10 - 9), "pcd%04d" % num)
        os.makedirs(os.path.dirname(prefix), exist_ok=True)
        Image.fromarray(np.clip(rgb, 0, 255).astype(np.uint8)).save(prefix + "r.png")
        tifffile.imwrite(prefix + "d.tiff", depth.astype(np.float32))
        lines = []
        # grasps across the box's short side at three points along its long axis
        for t in (-0.5, 0.0, 0.5):
            gx, gy = cx + t * half_l * math.cos(ang), cy + t * half_l * math.sin(ang)
            L, W = 2 * half_w + 8, 6.0   # jaw opening across the box, jaw width
            ax, ay = -math.sin(ang), math.cos(ang)  # across the box
            bx, by = math.cos(ang), math.sin(ang)   # along the box
            pts = [(gx - ax * L / 2 - bx * W / 2, gy - ay * L / 2 - by * W / 2),
                   (gx + ax * L / 2 - bx * W / 2, gy + ay * L / 2 - by * W / 2),
                   (gx + ax * L / 2 + bx * W / 2, gy + ay * L / 2 + by * W / 2),
                   (gx - ax * L / 2 + bx * W / 2, gy - ay * L / 2 + by * W / 2)]
            lines += ["%.2f %.2f" % p for p in pts]
        with open(prefix + "cpos.txt", "w") as f:
            f.write("\n".join(lines) + "\n")


def run(tmp, name, extra, nproc=None, expect_ok=True):
    """train.py as a plain process (nproc None) or under torchrun --standalone --nproc-per-node."""
    args = ["--data", os.path.join(tmp, "data"), "--runs", os.path.join(tmp, "runs"), "--name", name,
            "--teacher", "none", "--channels", "4", "--input-size", "64", "--batch", "4",
            "--epochs", "4", "--steps-per-epoch", "2", "--lr", "0.05", "--full-eval-every", "2",
            "--ckpt-minutes", "100"] + extra
    if nproc is None:
        cmd = [sys.executable, TRAIN] + args
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc),
               TRAIN] + args
    env = {k: v for k, v in os.environ.items() if k not in DIST_ENV}
    env["OMP_NUM_THREADS"] = "1"
    t0 = time.time()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    dt = time.time() - t0
    if expect_ok and r.returncode != 0:
        print("---- %s failed (rc %d):\n%s\n%s" % (" ".join(cmd), r.returncode, r.stdout[-3000:],
                                                  r.stderr[-5000:]), flush=True)
        raise SystemExit(1)
    print("     [%s: %s, %.1f s]" % (name, "plain" if nproc is None else "torchrun x%d" % nproc, dt), flush=True)
    return r


def weights(tmp, name):
    import torch
    ck = torch.load(os.path.join(tmp, "runs", name, "last.pt"), map_location="cpu", weights_only=False)
    return ck["model"], ck["state"]["step"]


def noise_keys():
    """The 14 conv biases that feed a BatchNorm and the 14 running means of those BatchNorms:
    their gradient is zero up to rounding, so without --freeze-pre-bn-biases Adam moves them by
    rounding noise (which differs with the thread count even in one process)."""
    from model import EcaGraspNet
    from train import pre_bn_biases
    biases = pre_bn_biases(EcaGraspNet(4, 4))
    means = []
    for b in biases:
        head, _, last = b[:-len(".bias")].rpartition(".")
        means.append((head + "." if head else "") + last.replace("conv", "bn", 1) + ".running_mean")
    return set(biases) | set(means)


def max_diff(a, b, skip=()):
    """(max abs diff over all tensors not in skip, max abs diff over those in skip)."""
    sa, stepa = a
    sb, stepb = b
    assert stepa == stepb, "steps differ: %d vs %d" % (stepa, stepb)
    assert sa.keys() == sb.keys()
    d, ds = 0.0, 0.0
    for k in sa:
        if sa[k].is_floating_point():
            x = float((sa[k].double() - sb[k].double()).abs().max())
        else:
            x = 0.0 if bool((sa[k] == sb[k]).all()) else float("inf")
        if k in skip:
            ds = max(ds, x)
        else:
            d = max(d, x)
    return d, ds


def rel_l2(a, b, skip=()):
    """(||a - b|| / ||a|| over all floating tensors not in skip, elements differing by > TOL32)."""
    sa, _ = a
    sb, _ = b
    num = den = 0.0
    over = 0
    for k in sa:
        if k in skip or not sa[k].is_floating_point():
            continue
        x, d = sa[k].double(), sa[k].double() - sb[k].double()
        num += float((d * d).sum())
        den += float((x * x).sum())
        over += int((d.abs() > TOL32).sum())
    return math.sqrt(num / den), over


def main():
    tmp = tempfile.mkdtemp(prefix="test_ddp_")
    t_all = time.time()
    try:
        make_scenes(os.path.join(tmp, "data"))
        import torch
        print("tiny scenes in %s; torch %s" % (tmp, torch.__version__), flush=True)
        noisy = noise_keys()
        assert len(noisy) == 28, sorted(noisy)
        from model import EcaGraspNet

        # ---- float64 (--float64): the distributed logic alone; float32 rounding is out of the way
        F64 = ["--float64", "--threads", "1"]
        run(tmp, "one64", F64)                                # 8 steps, 1 plain process
        ref = weights(tmp, "one64")
        torch.manual_seed(0)
        init = EcaGraspNet(4, 4).state_dict()
        moved = max(float((ref[0][k].double() - init[k].double()).abs().max())
                    for k in init if init[k].is_floating_point() and "running" not in k)
        check(ref[1] == 8 and moved > 10 * NEG_MIN,
              "reference run (float64): 8 steps, parameters moved by up to %.3g from their initial values" % moved)
        run(tmp, "two64", F64, nproc=2)
        d, _ = max_diff(ref, weights(tmp, "two64"))
        check(d < TOL64, "float64: 2 processes (gloo) == 1 process, global batch 4, seed 0: max abs diff %.3g "
              "over all tensors (< %g)" % (d, TOL64))

        run(tmp, "r11", F64 + ["--max-steps", "3"])
        run(tmp, "r11", F64 + ["--resume"])
        d, _ = max_diff(ref, weights(tmp, "r11"))
        check(d < TOL64, "float64: 1 proc 3 steps (inside epoch 2), resume on 1 proc to 8 == uninterrupted: %.3g" % d)
        run(tmp, "r21", F64 + ["--max-steps", "3"], nproc=2)
        run(tmp, "r21", F64 + ["--resume"])
        d, _ = max_diff(ref, weights(tmp, "r21"))
        check(d < TOL64, "float64: 2 procs 3 steps, resume on 1 proc to 8 == uninterrupted: %.3g" % d)
        run(tmp, "r12", F64 + ["--max-steps", "5"])
        run(tmp, "r12", F64 + ["--resume"], nproc=2)
        d, _ = max_diff(ref, weights(tmp, "r12"))
        check(d < TOL64, "float64: 1 proc 5 steps, resume on 2 procs to 8 == uninterrupted: %.3g" % d)

        run(tmp, "workers", F64 + ["--workers", "2", "--no-eval"])
        d, _ = max_diff(ref, weights(tmp, "workers"))
        check(d < TOL64, "float64: 1 proc with 2 data-loader workers == without: %.3g" % d)

        # the same comparisons must be able to fail
        run(tmp, "broken", F64 + ["--debug-break-sampler", "--no-eval"], nproc=2)
        d, _ = max_diff(ref, weights(tmp, "broken"))
        check(d > NEG_MIN, "negative: 2 procs with a broken sampler (every rank the same share) differ: %.3g" % d)
        run(tmp, "seed1", F64 + ["--seed", "1", "--no-eval"])
        d, _ = max_diff(ref, weights(tmp, "seed1"))
        check(d > NEG_MIN, "negative: another seed differs: %.3g" % d)
        run(tmp, "nosync", F64 + ["--no-sync-bn", "--no-eval"], nproc=2)
        d, _ = max_diff(ref, weights(tmp, "nosync"))
        check(d > NEG_MIN, "negative: per-process BatchNorm under DDP (--no-sync-bn) differs from 1 process: %.3g" % d)

        # ---- float32, the default: the same up to float32 rounding (amplified by Adam)
        run(tmp, "one", [])
        ref32 = weights(tmp, "one")
        run(tmp, "two", [], nproc=2)
        two32 = weights(tmp, "two")
        d, dn = max_diff(ref32, two32, noisy)
        r, over = rel_l2(ref32, two32, noisy)
        check(r < TOL32_REL and d < TOL32_MAX,
              "float32: 2 processes == 1 process over all tensors but the 28 below: relative L2 diff %.3g "
              "(< %g), max abs diff %.3g (< %g; %d elements over %g)" % (r, TOL32_REL, d, TOL32_MAX, over, TOL32))
        run(tmp, "one_t1", ["--threads", "1", "--no-eval"])
        d1, dn1 = max_diff(ref32, weights(tmp, "one_t1"), noisy)
        print("     the 14 conv biases that feed a BatchNorm and those 14 BN running means: 2 procs vs 1 differ\n"
              "     by %.3g there; 1 process with 1 thread vs 2 threads differs by %.3g there and %.3g elsewhere:\n"
              "     Adam's steps on the rounding noise of a zero gradient (see --freeze-pre-bn-biases)"
              % (dn, dn1, d1))
        run(tmp, "broken32", ["--debug-break-sampler", "--no-eval"], nproc=2)
        r, _ = rel_l2(ref32, weights(tmp, "broken32"), noisy)
        check(r > 10 * TOL32_REL, "negative: float32, 2 procs with a broken sampler: relative L2 diff %.3g "
              "(> %g)" % (r, 10 * TOL32_REL))
        FZ = ["--freeze-pre-bn-biases"]
        run(tmp, "onef", FZ + ["--no-eval"])
        run(tmp, "twof", FZ + ["--no-eval"], nproc=2)
        d, _ = max_diff(weights(tmp, "onef"), weights(tmp, "twof"))
        check(d < TOL32, "float32, --freeze-pre-bn-biases: 2 processes == 1 process: max abs diff %.3g over ALL "
              "tensors" % d)

        # -- sharded evaluation == 1-process evaluation, exactly
        # 8 steps do not get the pos map over the detector's threshold (0.2): a copy of the float32
        # checkpoint with the pos head's bias raised by 1, so that grasps are found (and their
        # float fields compared too).
        ck = torch.load(os.path.join(tmp, "runs", "one", "last.pt"), map_location="cpu", weights_only=False)
        ck["model"]["pos_output.bias"] += 1.0
        os.makedirs(os.path.join(tmp, "runs", "ev"))
        torch.save(ck, os.path.join(tmp, "runs", "ev", "last.pt"))
        evals = {}
        for label, nproc, extra in (("1", None, []), ("2", 2, []), ("2-broken", 2, ["--debug-break-eval-gather"])):
            run(tmp, "ev", ["--eval-only"] + extra, nproc=nproc)
            with open(os.path.join(tmp, "runs", "ev", "eval.json")) as f:
                e = json.load(f)
            evals[label] = (e["val"], e["train"])
        v1, t1 = evals["1"]
        print("     eval: val %d/%d iou %.4f loss %.6f, train %d/%d iou %.4f"
              % (v1["correct"], v1["n"], v1["mean_iou"], v1["loss"], t1["correct"], t1["n"], t1["mean_iou"]))
        n_grasps = sum(im["grasp"] is not None for im in v1["images"] + t1["images"])
        check(v1["n"] == 3 and t1["n"] == 10 and n_grasps >= 3,
              "evaluation covers 3 val and 10 train images, a grasp (row, col, angle, ...) found in %d" % n_grasps)
        check(evals["2"] == evals["1"], "sharded evaluation on 2 procs == 1-process evaluation (exactly, all fields)")
        check(evals["2-broken"] != evals["1"] and evals["2-broken"][0]["n"] == 2,
              "negative: without the gather rank 0 sees %d of 3 val images" % evals["2-broken"][0]["n"])

        # -- user errors: one line, no traceback from train.py
        r = run(tmp, "err", ["--batch", "3"], nproc=2, expect_ok=False)
        msgs = [l for l in r.stderr.splitlines() if "train.py: error:" in l]
        check(r.returncode != 0 and len(msgs) == 1 and "not divisible by the world size 2" in msgs[0]
              and "File \"%s\"" % TRAIN not in r.stderr,
              "batch 3 on 2 procs: rc %d, one-line message: %s" % (r.returncode, msgs[0] if msgs else None))
        r = run(tmp, "one", ["--resume", "--batch", "8"], expect_ok=False)
        lines = [l for l in r.stderr.splitlines() if l.strip()]
        check(r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr,
              "--resume with another --batch: rc %d, stderr %r" % (r.returncode, lines))
    finally:
        if os.environ.get("TEST_DDP_KEEP"):
            print("kept", tmp)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    n_fail = results.count(False)
    print("test_ddp: %.1f s" % (time.time() - t_all))
    print("%d passed, %d failed" % (results.count(True), n_fail))
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.path.insert(0, HERE)
    sys.exit(main())
