"""FPN decoder (the paper's "U-Net"): coarse-to-fine sum of 1x1 projections, finest level returned."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from snapseg.model.backbones.resnet import group_norm


class FPNDecoder(nn.Module):
    """Per level: ReLU (``activate_inputs``: for pre-activation stage outputs such as BiT's; EfficientNet's are
    linear bottlenecks, whose negative half a ReLU would drop) -> GroupNorm -> 1x1 conv to ``out_dim`` (no
    bias), plus the 2x bilinearly upsampled coarser output. Input: stage outputs finest first; output
    (B, out_dim, h0, w0)."""

    def __init__(self, in_channels: list[int], out_dim: int, activate_inputs: bool = True):
        super().__init__()
        self.activate_inputs = activate_inputs
        self.norms = nn.ModuleList(group_norm(c) for c in in_channels)
        self.convs = nn.ModuleList(nn.Conv2d(c, out_dim, 1, bias=False) for c in in_channels)
        for conv in self.convs:
            nn.init.kaiming_normal_(conv.weight, mode="fan_in", nonlinearity="linear")

    def forward(self, feats: list[Tensor]) -> Tensor:
        out = None
        for x, norm, conv in reversed(list(zip(feats, self.norms, self.convs))):
            y = conv(norm(F.relu(x) if self.activate_inputs else x))
            if out is not None:
                y = y + F.interpolate(out, size=y.shape[-2:], mode="bilinear", align_corners=False)
            out = y
        return out
