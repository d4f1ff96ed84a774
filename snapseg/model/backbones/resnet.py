"""BiT ResNet-v2: pre-activation bottleneck units, GroupNorm and weight-standardized convolutions.

Stage i has ``4 * width * 2^i`` output channels; the first unit of every stage after the first has
stride 2. With the root block (7x7 stride-2 conv + 3x3 stride-2 max-pool) stage i sits at stride
4 * 2^i; without it (aerial) a 3x3 stride-1 stem puts stage i at stride 2^i.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint


def group_norm(channels: int, groups: int = 32) -> nn.GroupNorm:
    """GroupNorm with 32 groups (fewer when the channel count is not a multiple), eps 1e-5."""
    return nn.GroupNorm(math.gcd(groups, channels), channels, eps=1e-5)


class StdConv2d(nn.Conv2d):
    """Conv2d whose kernel is standardized over (in, kh, kw) per output channel at every call."""

    def __init__(self, *args, eps: float = 1e-10, **kwargs):
        kwargs.setdefault("bias", False)
        super().__init__(*args, **kwargs)
        self.eps = eps
        nn.init.kaiming_normal_(self.weight, mode="fan_in", nonlinearity="linear")  # lecun normal

    def forward(self, x: Tensor) -> Tensor:
        w = self.weight.float()
        var, mean = torch.var_mean(w, dim=(1, 2, 3), keepdim=True, unbiased=False)
        w = ((w - mean) / torch.sqrt(var + self.eps)).to(self.weight.dtype)
        return F.conv2d(x, w, self.bias, self.stride, self.padding, self.dilation, self.groups)


class Bottleneck(nn.Module):
    """GN-ReLU (pre-activation, also feeding the projection) -> 1x1 -> GN-ReLU -> 3x3 (stride) -> GN-ReLU -> 1x1."""

    def __init__(self, cin: int, mid: int, cout: int, stride: int):
        super().__init__()
        self.pre = group_norm(cin)
        self.proj = StdConv2d(cin, cout, 1, stride=stride) if (stride != 1 or cin != cout) else None
        self.conv1 = StdConv2d(cin, mid, 1)
        self.gn1 = group_norm(mid)
        self.conv2 = StdConv2d(mid, mid, 3, stride=stride, padding=1)
        self.gn2 = group_norm(mid)
        self.conv3 = StdConv2d(mid, cout, 1)

    def forward(self, x: Tensor) -> Tensor:
        a = F.relu(self.pre(x))
        shortcut = x if self.proj is None else self.proj(a)
        y = self.conv1(a)
        y = self.conv2(F.relu(self.gn1(y)))
        y = self.conv3(F.relu(self.gn2(y)))
        return y + shortcut


class ResNetV2(nn.Module):
    """Returns the output of every stage, finest first: list of (B, 4*width*2^i, H/s_i, W/s_i)."""

    def __init__(
        self,
        blocks: list[int],
        width: int = 64,
        root: bool = True,
        in_channels: int = 3,
        checkpoint_units: bool = False,
    ):
        super().__init__()
        self.root = root
        self.checkpoint_units = checkpoint_units  # recompute each unit in backward (keeps only unit inputs)
        if root:
            self.stem = StdConv2d(in_channels, width, 7, stride=2, padding=3)
        else:
            self.stem = StdConv2d(in_channels, width, 3, stride=1, padding=1)
        stages, cin = [], width
        for i, n in enumerate(blocks):
            mid = width * 2**i
            units = [
                Bottleneck(cin if u == 0 else 4 * mid, mid, 4 * mid, 2 if (u == 0 and i > 0) else 1) for u in range(n)
            ]
            stages.append(nn.Sequential(*units))
            cin = 4 * mid
        self.stages = nn.ModuleList(stages)
        self.channels = [4 * width * 2**i for i in range(len(blocks))]
        self.strides = [(4 if root else 1) * 2**i for i in range(len(blocks))]

    @property
    def units(self) -> list[nn.Module]:
        """The freezable units in order: the stem, then each stage."""
        return [self.stem, *self.stages]

    @property
    def num_units(self) -> int:
        return 1 + len(self.stages)

    def _unit(self, u: int, x: Tensor) -> Tensor:
        """Unit ``u`` (0: the stem, u >= 1: stage u - 1) on its input."""
        if u == 0:
            x = self.stem(x * 2 - 1)  # [0, 1] -> [-1, 1]
            return F.max_pool2d(x, 3, stride=2, padding=1) if self.root else x
        remat = self.checkpoint_units and torch.is_grad_enabled()
        for unit in self.stages[u - 1]:
            x = checkpoint(unit, x, use_reentrant=False) if remat else unit(x)
        return x

    def forward_units(self, x: Tensor, start: int, stop: int, outs: list[Tensor] = ()) -> tuple[list[Tensor], Tensor]:
        """Units [start, stop) on ``x`` (the images for start 0, else unit start - 1's output) -> (``outs`` plus
        the stage outputs they produce, the last unit's output)."""
        outs = list(outs)
        for u in range(start, stop):
            x = self._unit(u, x)
            if u > 0:
                outs.append(x)
        return outs, x

    def forward(self, x: Tensor) -> list[Tensor]:
        return self.forward_units(x, 0, self.num_units)[0]
