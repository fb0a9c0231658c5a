"""Distributed-training helpers for train.py (torchrun / DistributedDataParallel).

* `Dist`: reads torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK, LOCAL_WORLD_SIZE).
  Without those variables (plain `python train.py`), or with WORLD_SIZE = 1, it is a
  plain single process: no process group, no DDP, exactly the single-process path.
* `SampleStream`: the training sample stream as a pure function of (seed, step, position
  in the global batch). Step s uses positions s*B .. s*B+B-1 of an endless concatenation of
  per-pass permutations of the training images (pass p: numpy default_rng([seed, 0, p])),
  and the sample at position j of step s gets its augmentation (rotation k, zoom) from
  default_rng([seed, 1, s, j]). Rank r of W takes positions r*B/W .. (r+1)*B/W - 1. So the
  samples and their augmentation per step do not depend on the world size, on the number
  of data-loader workers, or on what ran before (a resume needs only the step).
* `DistBatchNorm2d`: synchronised BatchNorm for CPU / gloo (torch.nn.SyncBatchNorm needs
  CUDA: in torch 2.5.1 its forward raises "SyncBatchNorm expected input tensor to be on GPU
  or privateuseone" for CPU tensors). Batch mean and (biased) variance over the GLOBAL batch, by two all_reduce sums
  whose backward all_reduces the gradient, so forward, backward and the running statistics
  equal a 1-process BatchNorm2d over the whole global batch. Same parameters and buffers as
  BatchNorm2d, so the state_dict is unchanged.
"""
import os

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn


class Dist:
    """The process's place in a torchrun job (or a plain single process)."""

    def __init__(self):
        env = os.environ
        self.world = int(env.get("WORLD_SIZE", "1"))
        self.rank = int(env.get("RANK", "0")) if self.world > 1 else 0
        self.local_rank = int(env.get("LOCAL_RANK", "0")) if self.world > 1 else 0
        self.local_world = int(env.get("LOCAL_WORLD_SIZE", str(self.world))) if self.world > 1 else 1
        self.enabled = self.world > 1
        self.backend = None
        self.bn_group = None

    @property
    def main(self):
        return self.rank == 0

    def init(self, backend):
        if not self.enabled:
            return
        self.backend = backend
        dist.init_process_group(backend=backend)
        # A separate group for the BatchNorm all_reduces, so they never interleave with DDP's
        # gradient buckets on one group.
        self.bn_group = dist.new_group(backend=backend)

    def barrier(self):
        if self.enabled:
            dist.barrier()

    def all_gather_object(self, obj):
        if not self.enabled:
            return [obj]
        out = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def broadcast_object(self, obj):
        """rank 0's obj on every rank (identity without DDP)."""
        if not self.enabled:
            return obj
        box = [obj if self.main else None]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def all_reduce_mean(self, values, device):
        """Mean over ranks of a list of floats (identity without DDP)."""
        if not self.enabled:
            return list(values)
        t = torch.tensor(list(values), dtype=torch.float64, device=device)
        dist.all_reduce(t)
        return [float(v) / self.world for v in t.cpu()]

    def close(self):
        if self.enabled and dist.is_initialized():
            dist.destroy_process_group()


class SampleStream:
    """(seed, step, global position) -> (image index, rotation k, zoom). See the module docstring."""

    def __init__(self, n_images, seed, global_batch):
        self.n = n_images
        self.seed = seed
        self.batch = global_batch
        self._perms = {}

    def _perm(self, p):
        if p not in self._perms:
            if len(self._perms) > 4:
                self._perms.clear()
            self._perms[p] = np.random.default_rng([self.seed, 0, p]).permutation(self.n)
        return self._perms[p]

    def item(self, step, j):
        g = step * self.batch + j
        p, k = divmod(g, self.n)
        rng = np.random.default_rng([self.seed, 1, step, j])
        rot_k = int(rng.integers(4))
        zoom = float(rng.uniform(0.5, 1.0))
        return int(self._perm(p)[k]), rot_k, zoom

    def local(self, step, rank, world, broken=False):
        """The items of `rank`'s share of step's global batch. broken (tests only): every rank
        takes the first share, the classic bug of a per-process sampler."""
        b = self.batch // world
        r = 0 if broken else rank
        return [self.item(step, j) for j in range(r * b, (r + 1) * b)]


class StepBatches(torch.utils.data.Dataset):
    """Item i = this rank's local batch (x, y) of step start + i; for a DataLoader with batch_size=None."""

    def __init__(self, ds, stream, start, count, rank, world, broken=False):
        self.ds, self.stream = ds, stream
        self.start, self.count = start, count
        self.rank, self.world, self.broken = rank, world, broken

    def __len__(self):
        return self.count

    def __getitem__(self, i):
        xs, ys = [], []
        for idx, rot_k, zoom in self.stream.local(self.start + i, self.rank, self.world, self.broken):
            x, y, _ = self.ds.sample(idx, rot_k, zoom)
            xs.append(torch.from_numpy(x))
            ys.append(torch.from_numpy(y))
        return torch.stack(xs), torch.stack(ys)


class _AllReduceSum(torch.autograd.Function):
    """y = sum over ranks of x; backward: the gradient summed over ranks (as SyncBatchNorm does)."""

    @staticmethod
    def forward(ctx, x, group):
        ctx.group = group
        y = x.clone()
        dist.all_reduce(y, group=group)
        return y

    @staticmethod
    def backward(ctx, g):
        g = g.contiguous().clone()
        dist.all_reduce(g, group=ctx.group)
        return g, None


class DistBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d whose training-mode statistics are over the global batch (all ranks).

    Every rank must hold the same number of samples (train.py guarantees it). In eval mode, or
    without an initialised process group, it is plain BatchNorm2d.
    """

    group = None
    world = 1

    def forward(self, x):
        if not (self.training and self.world > 1 and dist.is_initialized()):
            return super().forward(x)
        xf = x if x.dtype == torch.float64 else x.float()
        count = xf.numel() // xf.shape[1] * self.world
        mean = _AllReduceSum.apply(xf.sum(dim=(0, 2, 3)), self.group) / count
        xc = xf - mean[None, :, None, None]
        var = _AllReduceSum.apply((xc * xc).sum(dim=(0, 2, 3)), self.group) / count
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * (count / (count - 1)), alpha=m)
        y = xc * torch.rsqrt(var + self.eps)[None, :, None, None]
        if self.affine:
            y = y * self.weight[None, :, None, None] + self.bias[None, :, None, None]
        return y.to(x.dtype)


def convert_dist_batchnorm(module, group, world):
    """Replace every BatchNorm2d in `module` by a DistBatchNorm2d holding the same tensors (objects)."""
    for name, child in list(module.named_children()):
        if type(child) is nn.BatchNorm2d:
            new = DistBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine,
                                  child.track_running_stats)
            # The same Parameter and buffer objects (as SyncBatchNorm.convert_sync_batchnorm does),
            # so an optimizer built before the conversion still updates them.
            if child.affine:
                new.weight, new.bias = child.weight, child.bias
            if child.track_running_stats:
                new.running_mean, new.running_var = child.running_mean, child.running_var
                new.num_batches_tracked = child.num_batches_tracked
            new.train(child.training)
            new.group, new.world = group, world
            setattr(module, name, new)
        else:
            convert_dist_batchnorm(child, group, world)
    return module
