"""Export a trained ECA-GraspNet checkpoint to safetensors, plus golden files.

Writes
  <out>/eca-graspnet-c<C>.safetensors   PyTorch state_dict (110 tensors, float32 except
                                        bnK.num_batches_tracked int64) with metadata:
                                        arch, C, input_channels, input_order, input_size,
                                        recipe, data, split, epoch, accuracies, status.
  <out>/golden-eca-c<C>/                float-reference golden files computed by PyTorch
                                        from that exact state_dict (see manifest.json there):
      case0/, case1/   4x224x224 seeded synthetic RGB-D-like inputs (no Cornell data):
                       input.npy, out_{pos,cos,sin,width}.npy ([1,224,224] each);
                       case0 also act_eca2.npy, act_res4.npy (full) and
                       act_{bn1,eca5,bn6}_c0-3.npy (channels 0..3 only, to stay small)
      small/           a 4x64x64 input with all outputs and the full activations
                       act_{bn1,eca2,res4,eca5,bn6}.npy
  Activation names: 'bn1' = ReLU(bn1(conv1(x))) (e1), 'eca2' = e2, 'res4' = output
  of the 4th residual block, 'eca5' = d5, 'bn6' = ReLU(bn6(conv6(d5 + e1))) (d6).

Golden files and weights are written together: regenerate both whenever the weights change.

Example:
    python export.py --checkpoint runs/eca16/best.pt --early
"""
import argparse
import datetime
import hashlib
import json
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from model import EcaGraspNet, count_params, shared_dir  # noqa: E402

RECIPE_FMT = ("Adam lr {lr:g} (100-step warm-up, cosine to {min_lr:g} x lr over {epochs} x {spe} steps), "
              "batch {batch}, {size}x{size} crops, reference augmentation (random multiple of 90 deg "
              "rotation about the crop centre, zoom 0.5-1.0), loss = sum over pos/cos/sin/width of "
              "smooth L1 (beta 1) to the DESIGN-5 targets (centre-third rectangles, width / 150)"
              "{distill}; seed {seed}")


def synthetic_scene(seed, size=224):
    """Deterministic smooth RGB-D-like frame, pre-processed like DESIGN 4 -> [4, size, size] float32.

    A tilted table plane at ~0.7 m with a few raised rectangles / ellipses (3-8 cm), smooth
    noise; RGB: a light background, coloured objects, shading. No Cornell data is used.
    """
    from scipy.ndimage import gaussian_filter

    rs = np.random.RandomState(seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64) / size
    depth = 0.70 + 0.03 * (xx - 0.5) + 0.02 * (yy - 0.5)
    rgb = np.empty((3, size, size))
    base = rs.uniform(190, 235, 3)
    for c in range(3):
        rgb[c] = base[c] - 20 * yy + 8 * xx
    for _ in range(rs.randint(2, 5)):
        cy, cx = rs.uniform(0.25, 0.75, 2)
        a, b = rs.uniform(0.05, 0.18, 2)
        th = rs.uniform(0, np.pi)
        u = (xx - cx) * np.cos(th) + (yy - cy) * np.sin(th)
        v = -(xx - cx) * np.sin(th) + (yy - cy) * np.cos(th)
        if rs.rand() < 0.5:
            m = (np.abs(u) < a) & (np.abs(v) < b)
        else:
            m = (u / a) ** 2 + (v / b) ** 2 < 1
        m = gaussian_filter(m.astype(np.float64), 1.0)
        depth -= m * rs.uniform(0.03, 0.08)
        col = rs.uniform(20, 200, 3)
        for c in range(3):
            rgb[c] = rgb[c] * (1 - m) + col[c] * m
    depth += gaussian_filter(rs.randn(size, size), 2.0) * 0.002
    rgb += gaussian_filter(rs.randn(3, size, size), (0, 1.5, 1.5)) * 6
    rgb = np.clip(rgb, 0, 255)
    d = np.clip(depth - depth.mean(), -1, 1)
    c = rgb / 255.0
    c = c - c.mean()
    return np.concatenate([d[None], c], axis=0).astype(np.float32)


def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_golden(model, gdir, weights_file):
    os.makedirs(gdir, exist_ok=True)
    files = {}

    def save(rel, arr, what):
        path = os.path.join(gdir, rel)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        arr = np.ascontiguousarray(arr, dtype=np.float32)
        np.save(path, arr)
        files[rel] = dict(shape=list(arr.shape), what=what)

    cases = [("case0", 0, 224, "subset"), ("case1", 1, 224, None), ("small", 2, 64, "full")]
    model.eval()
    for name, seed, size, acts_mode in cases:
        x = synthetic_scene(seed, size)
        with torch.no_grad():
            outs, acts = model(torch.from_numpy(x)[None], return_acts=True)
        save("%s/input.npy" % name, x, "network input [depth, R, G, B], synthetic_scene(seed=%d, size=%d)"
             % (seed, size))
        for k, o in zip(("pos", "cos", "sin", "width"), outs):
            save("%s/out_%s.npy" % (name, k), o[0].numpy(), "raw %s_output" % k)
        if acts_mode == "full":
            for a in ("bn1", "eca2", "res4", "eca5", "bn6"):
                save("%s/act_%s.npy" % (name, a), acts[a][0].numpy(), "activation %s (all channels)" % a)
        elif acts_mode == "subset":
            for a in ("eca2", "res4"):
                save("%s/act_%s.npy" % (name, a), acts[a][0].numpy(), "activation %s (all channels)" % a)
            for a in ("bn1", "eca5", "bn6"):
                save("%s/act_%s_c0-3.npy" % (name, a), acts[a][0, 0:4].numpy(),
                     "activation %s, channels 0..3 only" % a)
    manifest = dict(
        weights=os.path.basename(weights_file), weights_sha256=sha256(weights_file),
        producer="training/export.py (PyTorch %s, float32, CPU)" % torch.__version__,
        activations=("bn1 = ReLU(bn1(conv1(x))) = e1; eca2 = e2 (after ReLU and ECA); res4 = output of "
                     "residual block 4; eca5 = d5 (after ReLU and ECA); bn6 = ReLU(bn6(conv6(d5 + e1))) = d6"),
        tolerance="a float reference should match with relative L2 <= 1e-4",
        layout="numpy .npy, little-endian float32, C-order; [C, H, W] (batch dimension dropped)",
        files=files)
    with open(os.path.join(gdir, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=1)
    total = sum(os.path.getsize(os.path.join(gdir, k)) for k in files)
    return total


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=os.path.join(HERE, "runs", "eca16", "best.pt"),
                   help="best.pt or last.pt from train.py")
    p.add_argument("--out", default=os.path.normpath(os.path.join(HERE, "..", "models")))
    p.add_argument("--data", default=os.path.join(shared_dir(), "cornell"),
                   help="Cornell folder to evaluate on (val + all); skipped when absent")
    p.add_argument("--early", action="store_true", help="mark as an early (still training) checkpoint")
    p.add_argument("--no-golden", action="store_true")
    p.add_argument("--recipe-note", default="",
                   help="appended to the recipe metadata (e.g. a schedule changed on --resume)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    ck = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    targs = ck["args"]
    sd = ck["model"]
    C = int(sd["conv1.weight"].shape[0])
    n_in = int(sd["conv1.weight"].shape[1])
    model = EcaGraspNet(input_channels=n_in, channel_size=C)
    model.load_state_dict(sd, strict=True)
    model.eval()
    epoch = ck.get("epoch", ck.get("state", {}).get("epoch"))
    step = ck.get("step", ck.get("state", {}).get("step"))

    meta = dict(
        arch="eca-graspnet", C=str(C), input_channels=str(n_in),
        input_order="depth,R,G,B" if n_in == 4 else ("depth" if n_in == 1 else "R,G,B"),
        input_size=str(targs.get("input_size", 224)),
        params=str(count_params(model)),
        format="PyTorch state_dict, keys as DESIGN.md section 2 (110 tensors), float32 "
               "(bnK.num_batches_tracked int64)",
        preprocessing="DESIGN.md 4: 224 crop; depth clip(d - mean, -1, 1); RGB / 255 minus mean",
        postprocessing="DESIGN.md 5: q = pos; angle = atan2(sin, cos) / 2; width_px = width * 150",
    )
    distill = ""
    if targs.get("teacher") and str(targs["teacher"]).lower() != "none" and targs.get("distill_weight", 0) > 0:
        distill = (" + %g x the same loss to the maps of the published GR-ConvNet3 RGB-D C=16 Cornell "
                   "model (%s; its width map x %.4f) on the same augmented crops"
                   % (targs["distill_weight"], os.path.basename(targs["teacher"]), targs["teacher_width_scale"]))
    meta["recipe"] = RECIPE_FMT.format(lr=targs["lr"], min_lr=targs["min_lr_frac"], epochs=targs["epochs"],
                                       spe=targs["steps_per_epoch"], batch=targs["batch"],
                                       size=targs.get("input_size", 224), distill=distill, seed=targs["seed"])
    if args.recipe_note:
        meta["recipe"] += " " + args.recipe_note
    from data import split_description
    meta["data"] = ("Cornell grasping dataset, the 50 images pcd0100-pcd0149 of ../shared/cornell/01 "
                    "(trained on 39 of them; the images are not shipped)")
    meta["split"] = split_description()
    meta["epoch"] = str(epoch)
    meta["step"] = str(step)
    meta["epoch_definition"] = "%d optimizer steps" % targs["steps_per_epoch"]
    meta["exported"] = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")

    if os.path.isdir(args.data):
        from data import VAL_STEMS, CornellDataset
        from train import evaluate_model
        ds = CornellDataset(args.data, output_size=int(meta["input_size"]))
        r = evaluate_model(model, ds)
        val = [im for im in r["images"] if im["stem"] in VAL_STEMS]
        nv = sum(im["success"] for im in val)
        meta["val_accuracy"] = "%d/%d" % (nv, len(val))
        meta["all50_accuracy"] = "%d/%d" % (r["correct"], r["n"])
        meta["train_accuracy"] = "%d/%d" % (r["correct"] - nv, r["n"] - len(val))
        meta["metric"] = ("Cornell rectangle metric, top-1, IoU > 0.25 and angle within 30 deg of any GT "
                          "rectangle (DESIGN 6), float32 PyTorch")
        print("accuracy: val %s, all %s" % (meta["val_accuracy"], meta["all50_accuracy"]))
    status = "final" if not args.early else (
        "EARLY CHECKPOINT (training still running): epoch %s, step %s, val %s" %
        (epoch, step, meta.get("val_accuracy", "?")))
    meta["status"] = status

    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "eca-graspnet-c%d.safetensors" % C)
    from safetensors.torch import save_file
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, path, metadata=meta)
    print("wrote %s (%d bytes, %d tensors)" % (path, os.path.getsize(path), len(model.state_dict())))
    for k in ("status", "val_accuracy", "all50_accuracy"):
        if k in meta:
            print("  %s: %s" % (k, meta[k]))
    if not args.no_golden:
        gdir = os.path.join(args.out, "golden-eca-c%d" % C)
        total = write_golden(model, gdir, path)
        print("wrote %s (%.1f MB)" % (gdir, total / 1e6))


if __name__ == "__main__":
    main()
