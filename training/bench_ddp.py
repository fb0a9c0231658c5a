"""Time per epoch of train.py with 1 process and with N processes (torchrun, gloo), side by side.

    nice -n 19 python training/bench_ddp.py                    # 1 vs 2 processes, README's recipe
    nice -n 19 python training/bench_ddp.py --repeat 2         # 1, 2, 1, 2 and the means
    python training/bench_ddp.py --nproc 4 -- --channels 32    # extra train.py arguments after --

Runs, one after the other on the same data and settings (defaults: C = 16, global batch 8,
224 x 224, distillation from the shared teacher, 1 epoch of --steps-per-epoch 25 steps):
    python train.py ...                                       (1 plain process, 2 threads)
    torchrun --standalone --nproc-per-node N train.py ...    (N processes, cores/N threads each)
and prints, for each, the training time of the epoch, the validation evaluation after it (11
images, sharded over the processes) and their sum, from runs/<name>/log.jsonl. Writes only into
a temporary folder.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nproc", type=int, default=2, help="processes of the second run (default 2)")
    p.add_argument("--steps-per-epoch", type=int, default=25)
    p.add_argument("--batch", type=int, default=8, help="global batch (both runs)")
    p.add_argument("--repeat", type=int, default=1,
                   help="alternate the two runs this many times (1, N, 1, N, ...) and print the means")
    p.add_argument("extra", nargs="*", help="more train.py arguments (after --)")
    a = p.parse_args()
    from model import shared_dir
    tmp = tempfile.mkdtemp(prefix="bench_ddp_")
    common = [os.path.join(HERE, "train.py"), "--data", os.path.join(shared_dir(), "cornell"),
              "--runs", tmp, "--channels", "16", "--batch", str(a.batch), "--epochs", "1",
              "--steps-per-epoch", str(a.steps_per_epoch), "--full-eval-every", "0",
              "--ckpt-minutes", "1000"] + a.extra
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR",
                                                             "MASTER_PORT", "LOCAL_WORLD_SIZE")}
    rows = []
    try:
        pair = (("1 process", [sys.executable] + common),
                ("%d processes" % a.nproc, [sys.executable, "-m", "torch.distributed.run", "--standalone",
                                            "--nproc-per-node", str(a.nproc)] + common))
        for rep, (label, cmd) in [(i, x) for i in range(a.repeat) for x in pair]:
            name = "r%d-%s" % (rep, label.split()[0])
            cmd = cmd + ["--name", name]
            # the teacher's one-off evaluation (teacher_eval.json) is not part of an epoch: done once
            # per run folder before the timed epoch; the log's times exclude it anyway
            t0 = time.time()
            r = subprocess.run(cmd, env=env, capture_output=True, text=True)
            wall = time.time() - t0
            if r.returncode != 0:
                print(r.stdout[-2000:], r.stderr[-4000:])
                sys.exit("bench_ddp: %s failed (rc %d)" % (label, r.returncode))
            with open(os.path.join(tmp, name, "log.jsonl")) as f:
                rec = json.loads(f.readline())
            rows.append((label, rec, wall))
            print("%-12s epoch = %d steps: train %.1f s (%.2f s/step) + val eval %.1f s = %.1f s  "
                  "[whole command %.0f s]" % (label, a.steps_per_epoch, rec["train_s"], rec["s_per_step"],
                                              rec["eval_s"], rec["train_s"] + rec["eval_s"], wall), flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    def mean(label):
        recs = [r for l, r, _ in rows if l == label]
        return (sum(r["train_s"] + r["eval_s"] for r in recs) / len(recs),
                sum(r["s_per_step"] for r in recs) / len(recs))
    (e1, s1), (e2, s2) = mean(pair[0][0]), mean(pair[1][0])
    print("mean of %d: %s %.1f s per epoch (%.2f s/step), %s %.1f s per epoch (%.2f s/step); ratio %.2f (%s)"
          % (a.repeat, pair[0][0], e1, s1, pair[1][0], e2, s2, e2 / e1, "faster" if e2 < e1 else "NOT faster"))
    print("machine: %d cores visible (os.sched_getaffinity); global batch %d; load average %s"
          % (len(os.sched_getaffinity(0)), a.batch, " ".join("%.2f" % x for x in os.getloadavg())))


if __name__ == "__main__":
    main()
