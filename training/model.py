"""PyTorch reference definitions of the project's networks (DESIGN.md section 2).

These classes fix the state_dict layout that the Rust `quantize` tool reads:

* ``EcaGraspNet``  (arch ``eca-graspnet``): 110 tensors, 1,604,914 parameters at
  C = 32 and 404,896 at C = 16 (4 input channels).
* ``GRConvNet3``   (arch ``grconvnet3``): the GenerativeResnet of Kumra et al.,
  115 tensors, 479,156 parameters at C = 16; loads the published Cornell teacher
  ``../shared/models/grconvnet3_cornell_rgbd_ch16.safetensors`` with strict=True.

Run ``python model.py`` for a self-test (key counts, parameter counts, output
shapes, and, when ``../shared`` is present, the teacher against its golden files).
"""
import math
import os
import sys

import torch
import torch.nn as nn
import torch.nn.functional as F


def eca_kernel_size(channels: int, gamma: int = 2, b: int = 1) -> int:
    """ECA kernel size: t = int(|(log2(C) + b) / gamma|), made odd (t + 1 if even)."""
    t = int(abs((math.log2(channels) + b) / gamma))
    return t if t % 2 else t + 1


class ECA(nn.Module):
    """Efficient Channel Attention (Wang et al., CVPR 2020).

    Global average pool per channel -> Conv1d(1, 1, k, padding (k-1)/2, no bias)
    across the channel axis -> sigmoid -> per-channel scale. Key ``conv.weight``
    of shape [1, 1, k].
    """

    def __init__(self, channels: int):
        super().__init__()
        k = eca_kernel_size(channels)
        self.conv = nn.Conv1d(1, 1, kernel_size=k, padding=(k - 1) // 2, bias=False)

    def forward(self, x):
        y = x.mean(dim=(2, 3))                  # [B, C]
        y = self.conv(y.unsqueeze(1))           # [B, 1, C]
        y = torch.sigmoid(y).squeeze(1)         # [B, C]
        return x * y[:, :, None, None]


class ResidualBlock(nn.Module):
    """conv1 (3x3) -> bn1 -> ReLU -> conv2 (3x3) -> bn2, plus the input; no ReLU after the add."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x_in):
        x = F.relu(self.bn1(self.conv1(x_in)))
        x = self.bn2(self.conv2(x))
        return x + x_in


class EcaGraspNet(nn.Module):
    """ECA-GraspNet, DESIGN.md section 2 (the project's reading of the paper; final).

    forward(x) returns (pos, cos, sin, width), each [B, 1, H, W].
    forward(x, return_acts=True) also returns a dict of intermediate activations:
    'bn1' (e1, after ReLU), 'eca2' (e2), 'eca3' (e3), 'res1'..'res4', 'eca4' (d4),
    'eca5' (d5), 'bn6' (d6, after ReLU).
    """

    arch = "eca-graspnet"

    def __init__(self, input_channels: int = 4, channel_size: int = 32):
        super().__init__()
        C = channel_size
        self.input_channels = input_channels
        self.channel_size = C
        self.conv1 = nn.Conv2d(input_channels, C, 9, stride=1, padding=4)
        self.bn1 = nn.BatchNorm2d(C)
        self.conv2 = nn.Conv2d(C, 2 * C, 4, stride=2, padding=1)
        self.bn2 = nn.BatchNorm2d(2 * C)
        self.eca2 = ECA(2 * C)
        self.conv3 = nn.Conv2d(2 * C, 4 * C, 4, stride=2, padding=1)
        self.bn3 = nn.BatchNorm2d(4 * C)
        self.eca3 = ECA(4 * C)
        self.res1 = ResidualBlock(4 * C)
        self.res2 = ResidualBlock(4 * C)
        self.res3 = ResidualBlock(4 * C)
        self.res4 = ResidualBlock(4 * C)
        self.conv4 = nn.ConvTranspose2d(4 * C, 2 * C, 4, stride=2, padding=1)
        self.bn4 = nn.BatchNorm2d(2 * C)
        self.eca4 = ECA(2 * C)
        self.conv5 = nn.ConvTranspose2d(2 * C, C, 4, stride=2, padding=1)
        self.bn5 = nn.BatchNorm2d(C)
        self.eca5 = ECA(C)
        self.conv6 = nn.ConvTranspose2d(C, C, 9, stride=1, padding=4)
        self.bn6 = nn.BatchNorm2d(C)
        self.pos_output = nn.Conv2d(C, 1, 1)
        self.cos_output = nn.Conv2d(C, 1, 1)
        self.sin_output = nn.Conv2d(C, 1, 1)
        self.width_output = nn.Conv2d(C, 1, 1)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.xavier_uniform_(m.weight, gain=1)

    def forward(self, x, return_acts: bool = False):
        acts = {}
        e1 = F.relu(self.bn1(self.conv1(x)))
        acts["bn1"] = e1
        e2 = self.eca2(F.relu(self.bn2(self.conv2(e1))))
        acts["eca2"] = e2
        e3 = self.eca3(F.relu(self.bn3(self.conv3(e2))))
        acts["eca3"] = e3
        r = e3
        for i, blk in enumerate((self.res1, self.res2, self.res3, self.res4), 1):
            r = blk(r)
            acts["res%d" % i] = r
        d4 = self.eca4(F.relu(self.bn4(self.conv4(r))))
        acts["eca4"] = d4
        d5 = self.eca5(F.relu(self.bn5(self.conv5(d4 + e2))))
        acts["eca5"] = d5
        d6 = F.relu(self.bn6(self.conv6(d5 + e1)))
        acts["bn6"] = d6
        out = (self.pos_output(d6), self.cos_output(d6), self.sin_output(d6), self.width_output(d6))
        if return_acts:
            return out, acts
        return out


class GRConvNet3(nn.Module):
    """GR-ConvNet3 (GenerativeResnet of skumra/robotic-grasping), DESIGN.md section 2.

    Dropout before the heads is inactive at inference and therefore omitted (it has
    no parameters). forward(x) returns (pos, cos, sin, width).
    """

    arch = "grconvnet3"

    def __init__(self, input_channels: int = 4, channel_size: int = 32):
        super().__init__()
        C = channel_size
        self.input_channels = input_channels
        self.channel_size = C
        self.conv1 = nn.Conv2d(input_channels, C, 9, stride=1, padding=4)
        self.bn1 = nn.BatchNorm2d(C)
        self.conv2 = nn.Conv2d(C, 2 * C, 4, stride=2, padding=1)
        self.bn2 = nn.BatchNorm2d(2 * C)
        self.conv3 = nn.Conv2d(2 * C, 4 * C, 4, stride=2, padding=1)
        self.bn3 = nn.BatchNorm2d(4 * C)
        self.res1 = ResidualBlock(4 * C)
        self.res2 = ResidualBlock(4 * C)
        self.res3 = ResidualBlock(4 * C)
        self.res4 = ResidualBlock(4 * C)
        self.res5 = ResidualBlock(4 * C)
        self.conv4 = nn.ConvTranspose2d(4 * C, 2 * C, 4, stride=2, padding=1, output_padding=1)
        self.bn4 = nn.BatchNorm2d(2 * C)
        self.conv5 = nn.ConvTranspose2d(2 * C, C, 4, stride=2, padding=2, output_padding=1)
        self.bn5 = nn.BatchNorm2d(C)
        self.conv6 = nn.ConvTranspose2d(C, C, 9, stride=1, padding=4)
        self.pos_output = nn.Conv2d(C, 1, 2)
        self.cos_output = nn.Conv2d(C, 1, 2)
        self.sin_output = nn.Conv2d(C, 1, 2)
        self.width_output = nn.Conv2d(C, 1, 2)

    def forward(self, x, return_acts: bool = False):
        # Activation names follow ../shared/golden/grconvnet3-ch16: 'bnK' is the
        # BatchNorm output BEFORE the ReLU (that is what those files hold, although
        # DESIGN section 8 says "after the ReLU"); 'reluK' is after it.
        acts = {}
        for i, (conv, bn) in enumerate(((self.conv1, self.bn1), (self.conv2, self.bn2),
                                        (self.conv3, self.bn3)), 1):
            x = bn(conv(x))
            acts["bn%d" % i] = x
            x = F.relu(x)
            acts["relu%d" % i] = x
        for i, blk in enumerate((self.res1, self.res2, self.res3, self.res4, self.res5), 1):
            x = blk(x)
            acts["res%d" % i] = x
        for i, (conv, bn) in ((4, (self.conv4, self.bn4)), (5, (self.conv5, self.bn5))):
            x = bn(conv(x))
            acts["bn%d" % i] = x
            x = F.relu(x)
            acts["relu%d" % i] = x
        x = self.conv6(x)
        acts["conv6"] = x
        out = (self.pos_output(x), self.cos_output(x), self.sin_output(x), self.width_output(x))
        if return_acts:
            return out, acts
        return out


ARCHS = {"eca-graspnet": EcaGraspNet, "grconvnet3": GRConvNet3}


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def load_safetensors_model(path: str, arch: str = None, channel_size: int = None,
                           input_channels: int = None) -> nn.Module:
    """Build a model from a safetensors state_dict (strict=True), in eval mode.

    arch / channel_size / input_channels come from the file's metadata when it has
    them, else from the weights' shapes (arch defaults to 'res5' present -> grconvnet3).
    """
    from safetensors import safe_open
    from safetensors.torch import load_file

    sd = load_file(path)
    with safe_open(path, "pt") as f:
        meta = f.metadata() or {}
    if arch is None:
        arch = meta.get("arch")
        if arch not in ARCHS:  # e.g. a free-text description in a third-party file
            arch = "grconvnet3" if "res5.conv1.weight" in sd else "eca-graspnet"
    w1 = sd["conv1.weight"]
    if channel_size is None:
        channel_size = int(w1.shape[0])
    if input_channels is None:
        input_channels = int(w1.shape[1])
    model = ARCHS[arch](input_channels=input_channels, channel_size=channel_size)
    model.load_state_dict(sd, strict=True)
    model.eval()
    return model


def shared_dir() -> str:
    """Location of the project's shared data: $GRASP_SHARED or ../shared next to the repo."""
    env = os.environ.get("GRASP_SHARED")
    if env:
        return env
    here = os.path.dirname(os.path.abspath(__file__))
    return os.path.normpath(os.path.join(here, "..", "..", "shared"))


def rel_l2(a, b) -> float:
    a = torch.as_tensor(a, dtype=torch.float64)
    b = torch.as_tensor(b, dtype=torch.float64)
    return float(torch.linalg.vector_norm(a - b) / torch.linalg.vector_norm(b))


def _self_test() -> int:
    import numpy as np

    torch.set_num_threads(2)
    ok = True

    def check(cond, msg):
        nonlocal ok
        print(("ok   " if cond else "FAIL ") + msg)
        ok = ok and cond

    for C, want in ((32, 1_604_914), (16, 404_896)):
        m = EcaGraspNet(4, C)
        n = count_params(m)
        nt = len(m.state_dict())
        check(n == want, "eca-graspnet C=%d params %d (want %d)" % (C, n, want))
        check(nt == 110, "eca-graspnet C=%d state_dict tensors %d (want 110)" % (C, nt))
    m = EcaGraspNet(4, 32)
    check(tuple(m.eca3.conv.weight.shape) == (1, 1, 5), "eca3 kernel 5 at 128 channels")
    check(tuple(m.eca2.conv.weight.shape) == (1, 1, 3), "eca2 kernel 3 at 64 channels")
    m = EcaGraspNet(4, 16).eval()
    with torch.no_grad():
        outs, acts = m(torch.randn(1, 4, 224, 224), return_acts=True)
    check(all(tuple(o.shape) == (1, 1, 224, 224) for o in outs), "eca-graspnet output 1x1x224x224")
    check(tuple(acts["eca2"].shape) == (1, 32, 112, 112) and tuple(acts["res4"].shape) == (1, 64, 56, 56),
          "eca-graspnet intermediate shapes")
    g = GRConvNet3(4, 16)
    check(count_params(g) == 479_156, "grconvnet3 C=16 params %d (want 479156)" % count_params(g))
    check(len(g.state_dict()) == 115, "grconvnet3 state_dict tensors %d (want 115)" % len(g.state_dict()))

    sh = shared_dir()
    teacher = os.path.join(sh, "models", "grconvnet3_cornell_rgbd_ch16.safetensors")
    gold = os.path.join(sh, "golden", "grconvnet3-ch16")
    if os.path.exists(teacher) and os.path.isdir(gold):
        t = load_safetensors_model(teacher, arch="grconvnet3")
        for stem in ("pcd0100", "pcd0101", "pcd0102"):
            x = torch.from_numpy(np.load(os.path.join(gold, stem + "_input.npy")).astype(np.float32))
            with torch.no_grad():
                outs, acts = t(x[None], return_acts=True)
            for name, o in zip(("pos", "cos", "sin", "width"), outs):
                ref = np.load(os.path.join(gold, "%s_out_%s.npy" % (stem, name))).squeeze()
                e = rel_l2(o.squeeze(), ref)
                check(e < 1e-5, "teacher %s %s rel L2 %.2e" % (stem, name, e))
            if stem == "pcd0100":
                for a in ("bn1", "bn2", "bn3", "res1", "res2", "res3", "res4", "res5",
                          "bn4", "bn5", "conv6"):
                    ref = np.load(os.path.join(gold, "%s_act_%s.npy" % (stem, a))).squeeze()
                    e = rel_l2(acts[a].squeeze(), ref)
                    check(e < 1e-5, "teacher %s act %s rel L2 %.2e" % (stem, a, e))
    else:
        print("skip teacher golden check: %s not found (set GRASP_SHARED)" % sh)
    print("self-test", "passed" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(_self_test())
