"""Train ECA-GraspNet on Cornell-format data, optionally distilling from GR-ConvNet3.

Loss (DESIGN 5): smooth L1 (beta 1, mean) on pos, cos, sin, width, summed, against
the ground-truth maps; plus, with a teacher, `--distill-weight` times the same loss
against the teacher's maps on the same augmented crop. The published teacher
writes its width map in a different scale than DESIGN's clip(length, 0, 150) / 150
(it was trained with / 112 but decodes with * 150); its width map is multiplied by
`--teacher-width-scale` (default 112 / 150) before it is used as a target. On the
50 shared images the teacher itself scores 41/50 as published and 47/50 with its
width rescaled that way, so the rescaled width is the better target.

An "epoch" here is `--steps-per-epoch` optimizer steps (default 50 = about ten
passes over the 39 training images at batch 8); after each one the model is
evaluated on the validation objects (rectangle metric, top-1, reference
post-processing) and a line is appended to runs/<name>/log.jsonl.

Checkpoints: runs/<name>/last.pt every `--ckpt-minutes` and at each epoch end,
runs/<name>/best.pt whenever the validation accuracy (then mean max-IoU) improves.
`--resume` continues from last.pt (same optimizer, schedule, step and RNG state).

Example:
    nice -n 19 python train.py --data ../../shared/cornell --name eca16 --channels 16
"""
import argparse
import json
import math
import os
import random
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from data import VAL_STEMS, CornellDataset, split_description  # noqa: E402
from grasp import evaluate_outputs  # noqa: E402
from model import EcaGraspNet, count_params, load_safetensors_model, shared_dir  # noqa: E402

MAPS = ("pos", "cos", "sin", "width")


def map_loss(outs, target):
    """Sum over the four maps of smooth L1 (beta 1, mean). target: [B, 4, H, W]."""
    return sum(F.smooth_l1_loss(o, target[:, i:i + 1], beta=1.0) for i, o in enumerate(outs))


@torch.no_grad()
def evaluate_model(model, ds, indices=None):
    """Rectangle metric, top-1, on un-augmented samples. Returns a dict with per-image results."""
    model.eval()
    if indices is None:
        indices = range(len(ds))
    results, losses = [], []
    for i in indices:
        x, y, rects = ds.sample(i)
        outs = model(torch.from_numpy(x)[None])
        losses.append(float(map_loss(outs, torch.from_numpy(y)[None])))
        ok, iou, grasps = evaluate_outputs([o.numpy() for o in outs], rects)
        results.append(dict(stem=ds.stems[i], success=bool(ok), max_iou=iou,
                            grasp=grasps[0] if grasps else None))
    n = len(results)
    return dict(correct=sum(r["success"] for r in results), n=n,
                acc=sum(r["success"] for r in results) / max(n, 1),
                mean_iou=sum(r["max_iou"] for r in results) / max(n, 1),
                loss=sum(losses) / max(n, 1), images=results)


def save_atomic(obj, path):
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def lr_at(step, args):
    """Linear warm-up for 100 steps, then cosine from lr to lr * min_lr_frac over all steps."""
    total = args.epochs * args.steps_per_epoch
    if step < 100:
        return args.lr * (step + 1) / 100
    t = min(1.0, (step - 100) / max(1, total - 100))
    return args.lr * (args.min_lr_frac + (1 - args.min_lr_frac) * 0.5 * (1 + math.cos(math.pi * t)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=os.path.join(shared_dir(), "cornell"), help="Cornell-format folder")
    p.add_argument("--name", default="eca16", help="run name: checkpoints in runs/<name>/")
    p.add_argument("--runs", default=os.path.join(HERE, "runs"))
    p.add_argument("--channels", type=int, default=16, help="channel_size C")
    p.add_argument("--input-size", type=int, default=224)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--min-lr-frac", type=float, default=0.02)
    p.add_argument("--weight-decay", type=float, default=0.0)
    p.add_argument("--epochs", type=int, default=300)
    p.add_argument("--steps-per-epoch", type=int, default=50)
    p.add_argument("--teacher", default=os.path.join(shared_dir(), "models",
                                                      "grconvnet3_cornell_rgbd_ch16.safetensors"),
                   help="GR-ConvNet3 safetensors for distillation; 'none' to train on GT only")
    p.add_argument("--distill-weight", type=float, default=1.0)
    p.add_argument("--teacher-width-scale", type=float, default=112.0 / 150.0)
    p.add_argument("--ckpt-minutes", type=float, default=5.0)
    p.add_argument("--full-eval-every", type=int, default=5,
                   help="every N epochs also evaluate on the training images")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue from runs/<name>/last.pt")
    args = p.parse_args(argv)

    torch.set_num_threads(args.threads)
    run_dir = os.path.join(args.runs, args.name)
    os.makedirs(run_dir, exist_ok=True)
    last_path = os.path.join(run_dir, "last.pt")
    best_path = os.path.join(run_dir, "best.pt")
    log_path = os.path.join(run_dir, "log.jsonl")

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)

    found = CornellDataset(args.data, output_size=args.input_size)
    val_stems = [s for s in VAL_STEMS if s in found.stems]
    train_stems = [s for s in found.stems if s not in val_stems]
    train_ds = CornellDataset(args.data, train_stems, augment=True, output_size=args.input_size)
    val_ds = CornellDataset(args.data, val_stems, augment=False, output_size=args.input_size)
    eval_train_ds = CornellDataset(args.data, train_stems, augment=False, output_size=args.input_size)
    print("data: %s; %d train, %d val images" % (args.data, len(train_ds), len(val_ds)), flush=True)
    print(split_description(), flush=True)

    model = EcaGraspNet(input_channels=train_ds.channels, channel_size=args.channels)
    print("eca-graspnet C=%d: %d parameters" % (args.channels, count_params(model)), flush=True)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)

    teacher = None
    if args.teacher and args.teacher.lower() != "none" and args.distill_weight > 0:
        teacher = load_safetensors_model(args.teacher)
        for q in teacher.parameters():
            q.requires_grad_(False)
        print("teacher: %s (%s)" % (args.teacher, type(teacher).__name__), flush=True)

    state = dict(epoch=0, step=0, best=None, elapsed=0.0)
    if args.resume and os.path.exists(last_path):
        ck = torch.load(last_path, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        state = ck["state"]
        random.setstate(ck["rng"]["python"])
        np.random.set_state(ck["rng"]["numpy"])
        torch.set_rng_state(ck["rng"]["torch"])
        print("resumed from %s: epoch %d, step %d, best %s" % (last_path, state["epoch"], state["step"],
                                                              state["best"]), flush=True)
    elif args.resume:
        print("--resume: no %s, starting fresh" % last_path, flush=True)

    teacher_json = os.path.join(run_dir, "teacher_eval.json")
    if teacher is not None and not os.path.exists(teacher_json):
        tv = evaluate_model(teacher, val_ds)
        tt = evaluate_model(teacher, eval_train_ds)
        rec = dict(val=dict(correct=tv["correct"], n=tv["n"], mean_iou=tv["mean_iou"]),
                   train=dict(correct=tt["correct"], n=tt["n"]),
                   all=dict(correct=tv["correct"] + tt["correct"], n=tv["n"] + tt["n"]),
                   val_images=tv["images"],
                   note="teacher trained on the whole Cornell set: its accuracy here is optimistic")
        with open(teacher_json, "w") as f:
            json.dump(rec, f, indent=1)
        print("teacher: val %d/%d, all %d/%d (optimistic: it saw these images)"
              % (tv["correct"], tv["n"], rec["all"]["correct"], rec["all"]["n"]), flush=True)

    def checkpoint():
        save_atomic(dict(model=model.state_dict(), optimizer=opt.state_dict(), state=state,
                         args=vars(args),
                         rng=dict(python=random.getstate(), numpy=np.random.get_state(),
                                  torch=torch.get_rng_state())), last_path)

    loader = torch.utils.data.DataLoader(train_ds, batch_size=args.batch, shuffle=True, drop_last=True,
                                         num_workers=0)
    it = iter(loader)
    t_ck = time.time()
    while state["epoch"] < args.epochs:
        model.train()
        t0 = time.time()
        sums = dict(loss=0.0, gt=0.0, distill=0.0)
        n_steps = 0
        while n_steps < args.steps_per_epoch:
            try:
                x, y, _ = next(it)
            except StopIteration:
                it = iter(loader)
                x, y, _ = next(it)
            for g in opt.param_groups:
                g["lr"] = lr_at(state["step"], args)
            outs = model(x)
            gt = map_loss(outs, y)
            loss = gt
            if teacher is not None:
                with torch.no_grad():
                    tp = teacher(x)
                tmap = torch.cat([tp[0], tp[1], tp[2], tp[3] * args.teacher_width_scale], dim=1)
                dl = map_loss(outs, tmap)
                loss = gt + args.distill_weight * dl
                sums["distill"] += float(dl)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sums["loss"] += float(loss)
            sums["gt"] += float(gt)
            n_steps += 1
            state["step"] += 1
            if time.time() - t_ck > args.ckpt_minutes * 60:
                state["elapsed"] += time.time() - t_ck
                t_ck = time.time()
                checkpoint()
        state["epoch"] += 1
        train_s = time.time() - t0
        v = evaluate_model(model, val_ds)
        rec = dict(epoch=state["epoch"], step=state["step"], lr=lr_at(state["step"], args),
                   loss=sums["loss"] / n_steps, gt_loss=sums["gt"] / n_steps,
                   distill_loss=sums["distill"] / n_steps if teacher is not None else None,
                   val_loss=v["loss"], val_correct=v["correct"], val_n=v["n"], val_acc=v["acc"],
                   val_mean_iou=v["mean_iou"], s_per_step=train_s / n_steps)
        if args.full_eval_every and state["epoch"] % args.full_eval_every == 0:
            tr = evaluate_model(model, eval_train_ds)
            rec.update(train_correct=tr["correct"], train_n=tr["n"],
                       all_correct=tr["correct"] + v["correct"], all_n=tr["n"] + v["n"])
        key = (v["correct"], v["mean_iou"])
        if state["best"] is None or key > tuple(state["best"]["key"]):
            state["best"] = dict(key=list(key), epoch=state["epoch"], step=state["step"],
                                 val_correct=v["correct"], val_n=v["n"], val_mean_iou=v["mean_iou"])
            save_atomic(dict(model=model.state_dict(), epoch=state["epoch"], step=state["step"],
                             val=dict(correct=v["correct"], n=v["n"], mean_iou=v["mean_iou"],
                                      images=v["images"]),
                             args=vars(args), channels=args.channels,
                             input_channels=train_ds.channels), best_path)
            rec["new_best"] = True
        state["elapsed"] += time.time() - t_ck
        t_ck = time.time()
        rec["elapsed_s"] = round(state["elapsed"], 1)
        checkpoint()
        with open(log_path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        print("epoch %d step %d lr %.2e loss %.4f (gt %.4f, distill %s) val %d/%d iou %.3f val_loss %.4f "
              "%.2fs/step%s%s" % (
                  rec["epoch"], rec["step"], rec["lr"], rec["loss"], rec["gt_loss"],
                  "%.4f" % rec["distill_loss"] if rec["distill_loss"] is not None else "-",
                  v["correct"], v["n"], v["mean_iou"], v["loss"], rec["s_per_step"],
                  " train %d/%d all %d/%d" % (rec["train_correct"], rec["train_n"], rec["all_correct"],
                                              rec["all_n"]) if "train_correct" in rec else "",
                  " *best" if rec.get("new_best") else ""), flush=True)
    print("done: %d epochs, best %s" % (state["epoch"], state["best"]), flush=True)


if __name__ == "__main__":
    main()
