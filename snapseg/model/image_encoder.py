"""Image encoders: a backbone (BiT ResNet-v2 or EfficientNet-Lite, :mod:`.backbones`) + FPN. Ground-level
images give C features + D depth-bin scores at stride 4; aerial images give C features at stride
``aerial stride`` of the image they are given (1 for BiT without root block, 2 for EfficientNet)."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from .backbones import BackboneSpec
from .fpn import FPNDecoder
from .frozen_cache import FrozenPrefixCache, PrefixRunner


def _pad_to(x: Tensor, multiple: int) -> Tensor:
    """Zero-pad (B, C, H, W) bottom/right to multiples of ``multiple``."""
    h, w = x.shape[-2:]
    return F.pad(x, (0, -w % multiple, 0, -h % multiple))


class _Encoder(nn.Module):
    """A backbone (fresh; :meth:`load_backbone` fills it from ``spec.weights``) and an FPN decoder to
    ``feature_dim`` at the backbone's finest stride. Frozen units (``spec.frozen_stages``) get no gradient, and
    their BatchNorm statistics (every BatchNorm's with ``spec.norm == "frozen"``) never change, in any mode."""

    def __init__(self, spec: BackboneSpec, feature_dim: int, checkpoint: bool, setting: str):
        super().__init__()
        self.spec, self.setting = spec, setting
        self.backbone = spec.build(checkpoint)
        spec.freeze(self.backbone)
        self.prefix = PrefixRunner(self.backbone, spec.frozen_stages, spec.arch)
        self.frozen_cache: FrozenPrefixCache | None = None  # outputs of the frozen units, computed once per image
        self.decoder = FPNDecoder(self.backbone.channels, feature_dim, activate_inputs=spec.arch == "bit_resnet")
        self.stride = self.backbone.strides[0]
        self.multiple = self.backbone.strides[-1]

    def load_backbone(self) -> str | None:
        """Load ``spec.weights`` into the backbone (strict); returns the file read (None: "none")."""
        return self.spec.load(self.backbone, self.setting)

    def backbone_features(self, x: Tensor) -> list[Tensor]:
        """The backbone's stage outputs on padded images; the frozen units' come from :attr:`frozen_cache`."""
        if self.frozen_cache is None or self.prefix.units == 0:
            return self.backbone(x)
        outs, x = self.prefix(x, self.frozen_cache)
        return self.backbone.forward_units(x, self.prefix.units, self.backbone.num_units, outs)[0]

    def decode(self, images: Tensor) -> Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, C, ceil(H / stride), ceil(W / stride)) decoder output."""
        h, w = images.shape[-2:]
        y = self.decoder(self.backbone_features(_pad_to(images, self.multiple)))
        return y[..., : -(-h // self.stride), : -(-w // self.stride)]


class ImageEncoder(_Encoder):
    """(V, 3, H, W) images in [0, 1] -> features (V, C, ceil(H/4), ceil(W/4)) and depth scores
    (V, D, ceil(H/4), ceil(W/4)). Pixel (i, j) of the output covers input pixels [4j, 4j+4)."""

    def __init__(self, spec: BackboneSpec, feature_dim: int, depth_bins: int, checkpoint: bool = False):
        super().__init__(spec, feature_dim, checkpoint, "backbone_weights")
        if self.stride != 4:
            raise ValueError(f"the ground-level backbone must start at stride 4, got {self.stride}")
        self.head = nn.Linear(feature_dim, feature_dim + depth_bins)  # per pixel, after a ReLU
        nn.init.xavier_uniform_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.feature_dim = feature_dim

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor]:
        y = self.head(F.relu(self.decode(images)).permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        return y[:, : self.feature_dim], y[:, self.feature_dim :]


class AerialEncoder(_Encoder):
    """(1, 3, H, W) orthophoto in [0, 1] -> (1, C, ceil(H / stride), ceil(W / stride)) features; pixel (i, j)
    covers input pixels [stride * j, stride * (j + 1))."""

    def __init__(self, spec: BackboneSpec, feature_dim: int, checkpoint: bool = False):
        super().__init__(spec, feature_dim, checkpoint, "aerial_weights")

    def forward(self, image: Tensor) -> Tensor:
        return self.decode(image)
