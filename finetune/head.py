"""The semantic head: a small two-head CNN on neural maps, its losses, class weights and flips.

Shapes: a batch of B neural maps ``features`` (B, C, R, W) float32 with ``valid`` (B, R, W) bool, in the
tile raster layout (row = tile y, col = tile x). Labels in the same layout:

- ``surface`` (B, R, W) int64: surface id 0-4, or 255 (``NO_SURFACE``) where the cell is not scored
  (no surface label, unobserved, or outside the neural map's validity);
- ``objects`` (B, 5, R, W) float32 in {0, 1} with ``object_mask`` (B, R, W) bool (observed and valid).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from snapseg.classes import NO_SURFACE, NUM_OBJECT, NUM_SURFACE

EPS_FREQUENCY = 1e-3  # frequencies are clipped to at least this before inversion (official code)


@dataclass
class HeadConfig:
    """JSON-serialisable configuration of :class:`SemanticHead`."""

    in_dim: int  # channels of the neural map (mapper config.feature_dim)
    hidden: int = 64  # channels of both 3x3 conv layers
    groups: int = 8  # GroupNorm groups after each conv

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> HeadConfig:
        return cls(**{k: d[k] for k in ("in_dim", "hidden", "groups") if k in d})


class SemanticHead(nn.Module):
    """Two 3x3 conv layers (GroupNorm + ReLU) then a 1x1 conv to 5 surface + 5 object logits.

    The receptive field is 5 x 5 cells (1 m at 0.2 m cells), as in the official decoder.
    Logits are zero at invalid cells.
    """

    def __init__(self, config: HeadConfig):
        super().__init__()
        self.config = config
        c, h = config.in_dim, config.hidden
        self.body = nn.Sequential(
            nn.Conv2d(c, h, 3, padding=1),
            nn.GroupNorm(config.groups, h),
            nn.ReLU(inplace=True),
            nn.Conv2d(h, h, 3, padding=1),
            nn.GroupNorm(config.groups, h),
            nn.ReLU(inplace=True),
        )
        self.out = nn.Conv2d(h, NUM_SURFACE + NUM_OBJECT, 1)

    def forward(self, features: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        """(B, C, R, W), (B, R, W) -> surface logits (B, 5, R, W), object logits (B, 5, R, W)."""
        m = valid.unsqueeze(1).to(features.dtype)
        logits = self.out(self.body(features * m)) * m
        return logits[:, :NUM_SURFACE], logits[:, NUM_SURFACE:]


# --------------------------------------------------------------------------------------------
# class-frequency weights (the official `balancing_weights` scheme)
# --------------------------------------------------------------------------------------------
@dataclass
class ClassWeights:
    """Per-class loss weights: ``surface`` (5,), ``object_pos`` (5,), ``object_neg`` (5,)."""

    surface: Tensor
    object_pos: Tensor
    object_neg: Tensor

    @classmethod
    def uniform(cls) -> ClassWeights:
        return cls(torch.ones(NUM_SURFACE), torch.ones(NUM_OBJECT), torch.ones(NUM_OBJECT))

    @classmethod
    def from_frequencies(cls, surface_freq: Tensor, object_freq: Tensor) -> ClassWeights:
        """Multi-class: renormalise to sum 1, clip >= 1e-3, w_c = 1 / (f_c K).
        Binary (per object class, K = number of object classes): f clipped >= 1e-3 first, then
        w_pos = 1 / (f K), w_neg = 1 / (clip(1 - f) K)."""
        fs = surface_freq.double()
        fs = (fs / fs.sum().clamp_min(1e-12)).clamp_min(EPS_FREQUENCY)
        fo = object_freq.double().clamp_min(EPS_FREQUENCY)
        k = len(fo)
        return cls(
            (1.0 / (fs * len(fs))).float(),
            (1.0 / (fo * k)).float(),
            (1.0 / ((1 - fo).clamp_min(EPS_FREQUENCY) * k)).float(),
        )

    def to_dict(self) -> dict:
        return {
            "surface": self.surface.tolist(),
            "object_pos": self.object_pos.tolist(),
            "object_neg": self.object_neg.tolist(),
        }

    @classmethod
    def from_json(cls, d: dict) -> ClassWeights:
        return cls(torch.tensor(d["surface"]), torch.tensor(d["object_pos"]), torch.tensor(d["object_neg"]))


def label_frequencies(surface: Tensor, objects: Tensor, object_mask: Tensor) -> tuple[Tensor, Tensor]:
    """Class frequencies over scored cells. surface (N,) ids with 255 = not scored; objects (N, 5) {0, 1};
    object_mask (N,) bool -> surface (5,) shares of labelled cells, objects (5,) positive rates."""
    s = surface[surface != NO_SURFACE].long()
    sf = torch.bincount(s, minlength=NUM_SURFACE).double()
    sf = sf / sf.sum().clamp_min(1)
    pos = objects[object_mask].bool().sum(0).double()
    of = pos / object_mask.sum().double().clamp_min(1)
    return sf.float(), of.float()


# --------------------------------------------------------------------------------------------
# losses
# --------------------------------------------------------------------------------------------
def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """sum(x * m) / #m, and 0 (still in the graph) if the mask is empty."""
    return (x * mask).sum() / mask.sum().clamp_min(1)


def semantic_losses(
    surface_logits: Tensor,
    object_logits: Tensor,
    surface: Tensor,
    objects: Tensor,
    object_mask: Tensor,
    weights: ClassWeights | None = None,
) -> dict[str, Tensor]:
    """Weighted, masked losses of one batch -> {"surface", "objects", "total"} scalars.

    surface: per-cell softmax CE x w[label], averaged over cells with a label (255 ignored).
    objects: per-cell, per-class sigmoid BCE x (w_pos if positive else w_neg), mean over classes,
    averaged over ``object_mask`` cells. total = (surface + objects) / 2.
    """
    w = weights or ClassWeights.uniform()
    dev = surface_logits.device
    labelled = surface != NO_SURFACE
    target = torch.where(labelled, surface, torch.zeros_like(surface))
    ce = F.cross_entropy(surface_logits.float(), target, reduction="none")
    ce = ce * w.surface.to(dev)[target]
    l_surface = _masked_mean(ce, labelled)

    bce = F.binary_cross_entropy_with_logits(object_logits.float(), objects, reduction="none")
    wp, wn = (t.to(dev).view(1, -1, 1, 1) for t in (w.object_pos, w.object_neg))
    bce = (bce * torch.where(objects > 0.5, wp, wn)).mean(1)
    l_objects = _masked_mean(bce, object_mask)
    return {"surface": l_surface, "objects": l_objects, "total": (l_surface + l_objects) / 2}


# --------------------------------------------------------------------------------------------
# augmentation
# --------------------------------------------------------------------------------------------
def flip_maps(tensors: dict[str, Tensor], flip_x: Tensor, flip_y: Tensor) -> dict[str, Tensor]:
    """Flip each example of every tensor along the tile x (last dim, cols) and/or y (second-to-last,
    rows) axes. ``tensors``: name -> (B, ..., R, W); ``flip_x``, ``flip_y``: (B,) bool."""
    out = {}
    for name, t in tensors.items():
        t = t.clone()
        for b in range(t.shape[0]):
            dims = [d for d, f in ((-1, flip_x[b]), (-2, flip_y[b])) if bool(f)]
            if dims:
                t[b] = t[b].flip(dims)
        out[name] = t
    return out


def random_flips(batch_size: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """Two independent Bernoulli(0.5) flags per example: (flip_x (B,), flip_y (B,)) bool."""
    r = torch.rand(2, batch_size, generator=generator)
    return r[0] < 0.5, r[1] < 0.5
