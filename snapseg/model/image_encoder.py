"""Image encoders: ResNetV2 + FPN. Ground-level images give C features + D depth-bin scores at
stride 4; aerial images give C features at stride 1."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from .fpn import FPNDecoder
from .resnet import ResNetV2


def _pad_to(x: Tensor, multiple: int) -> Tensor:
    """Zero-pad (B, C, H, W) bottom/right to multiples of ``multiple``."""
    h, w = x.shape[-2:]
    return F.pad(x, (0, -w % multiple, 0, -h % multiple))


class ImageEncoder(nn.Module):
    """(V, 3, H, W) images in [0, 1] -> features (V, C, ceil(H/4), ceil(W/4)) and depth scores
    (V, D, ceil(H/4), ceil(W/4)). Pixel (i, j) of the output covers input pixels [4j, 4j+4)."""

    stride = 4

    def __init__(self, blocks: list[int], width: int, feature_dim: int, depth_bins: int, checkpoint: bool = False):
        super().__init__()
        self.backbone = ResNetV2(blocks, width, root=True, checkpoint_units=checkpoint)
        self.decoder = FPNDecoder(self.backbone.channels, feature_dim)
        self.head = nn.Linear(feature_dim, feature_dim + depth_bins)  # per pixel, after a ReLU
        nn.init.xavier_uniform_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.feature_dim = feature_dim
        self.multiple = self.backbone.strides[-1]

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor]:
        h, w = images.shape[-2:]
        y = self.decoder(self.backbone(_pad_to(images, self.multiple)))
        y = y[..., : -(-h // self.stride), : -(-w // self.stride)]
        y = self.head(F.relu(y).permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        return y[:, : self.feature_dim], y[:, self.feature_dim :]


class AerialEncoder(nn.Module):
    """(1, 3, H, W) orthophoto in [0, 1] -> (1, C, H, W) features (stride 1, no root block)."""

    def __init__(self, blocks: list[int], width: int, feature_dim: int, checkpoint: bool = False):
        super().__init__()
        self.backbone = ResNetV2(blocks, width, root=False, checkpoint_units=checkpoint)
        self.decoder = FPNDecoder(self.backbone.channels, feature_dim)
        self.multiple = self.backbone.strides[-1]

    def forward(self, image: Tensor) -> Tensor:
        h, w = image.shape[-2:]
        return self.decoder(self.backbone(_pad_to(image, self.multiple)))[..., :h, :w]
