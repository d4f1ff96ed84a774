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

from snapseg.data.classes import NO_SURFACE, NUM_OBJECT, NUM_SURFACE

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
# class-frequency weights: the official `balancing_weights` scheme and the alternatives
# --------------------------------------------------------------------------------------------
WEIGHT_SCHEMES = ("paper", "sqrt", "capped", "posweight", "focal", "none")
WEIGHT_CAP = 10.0  # "capped": the largest surface weight and positive/negative object weight ratio
FOCAL_GAMMA = 2.0  # "focal": the focusing exponent of both losses


@dataclass
class ClassWeights:
    """Per-class loss weights: ``surface`` (5,), ``object_pos`` (5,), ``object_neg`` (5,); ``focal_gamma`` > 0
    multiplies every per-cell loss term by (1 - p_t)^gamma (focal loss); ``scheme`` names where they came from."""

    surface: Tensor
    object_pos: Tensor
    object_neg: Tensor
    focal_gamma: float = 0.0
    scheme: str = "none"

    @classmethod
    def uniform(cls) -> ClassWeights:
        return cls(torch.ones(NUM_SURFACE), torch.ones(NUM_OBJECT), torch.ones(NUM_OBJECT))

    @classmethod
    def from_frequencies(cls, surface_freq: Tensor, object_freq: Tensor, scheme: str = "paper") -> ClassWeights:
        """Weights of ``scheme`` from the train labels' frequencies (surface shares (5,), object positive rates (5,)).

        - ``paper`` (official): multi-class: renormalise to sum 1, clip >= 1e-3, w_c = 1 / (f_c K). Binary (per
          object class, K = number of object classes): f clipped >= 1e-3 first, then w_pos = 1 / (f K),
          w_neg = 1 / (clip(1 - f) K): positives and negatives weigh the same in total;
        - ``sqrt``: surfaces w_c ~ 1 / sqrt(f_c); objects w_pos / w_neg = sqrt((1 - f) / f);
        - ``capped``: surfaces min(paper w_c, 10); objects w_pos / w_neg = min((1 - f) / f, 10);
        - ``posweight``: surfaces as paper; objects BCE with torch's ``pos_weight`` = (1 - f) / f, w_neg = 1;
        - ``focal``: no weights, focal loss (gamma 2) on both heads;
        - ``none``: weight 1 everywhere.

        ``sqrt`` and ``capped`` are normalised to a mean weight of 1 over the train cells (surfaces: sum f_c w_c
        = 1, as paper's; objects: f w_pos + (1 - f) w_neg = 1 per class)."""
        if scheme not in WEIGHT_SCHEMES:
            raise ValueError(f"class weights must be one of {WEIGHT_SCHEMES}, got {scheme!r}")
        if scheme in ("none", "focal"):
            w = cls.uniform()
            return cls(w.surface, w.object_pos, w.object_neg, FOCAL_GAMMA if scheme == "focal" else 0.0, scheme)
        fs = surface_freq.double()
        fs = (fs / fs.sum().clamp_min(1e-12)).clamp_min(EPS_FREQUENCY)
        fo = object_freq.double().clamp_min(EPS_FREQUENCY)
        not_fo = (1 - fo).clamp_min(EPS_FREQUENCY)
        k = len(fo)
        paper_surface = 1.0 / (fs * len(fs))
        if scheme == "paper":
            surface, pos, neg = paper_surface, 1.0 / (fo * k), 1.0 / (not_fo * k)
        elif scheme == "posweight":
            surface, pos, neg = paper_surface, not_fo / fo, torch.ones_like(fo)
        else:
            ratio = (not_fo / fo).sqrt() if scheme == "sqrt" else (not_fo / fo).clamp_max(WEIGHT_CAP)
            neg = 1.0 / (fo * ratio + not_fo)
            pos = ratio * neg
            if scheme == "sqrt":
                surface = fs.rsqrt() / (fs * fs.rsqrt()).sum()
            else:
                surface = paper_surface.clamp_max(WEIGHT_CAP)
        return cls(surface.float(), pos.float(), neg.float(), 0.0, scheme)

    def to_dict(self) -> dict:
        return {
            "scheme": self.scheme,
            "surface": self.surface.tolist(),
            "object_pos": self.object_pos.tolist(),
            "object_neg": self.object_neg.tolist(),
            "focal_gamma": self.focal_gamma,
        }

    @classmethod
    def from_json(cls, d: dict) -> ClassWeights:
        return cls(
            torch.tensor(d["surface"]),
            torch.tensor(d["object_pos"]),
            torch.tensor(d["object_neg"]),
            float(d.get("focal_gamma", 0.0)),
            d.get("scheme", "paper"),
        )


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


def _focal(nll: Tensor, gamma: float) -> Tensor:
    """Per-element negative log-likelihoods -> focal terms (1 - exp(-nll))^gamma * nll (unchanged at gamma 0)."""
    return nll if gamma == 0 else (-torch.expm1(-nll)).pow(gamma) * nll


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
    averaged over ``object_mask`` cells. total = (surface + objects) / 2. With ``weights.focal_gamma`` = g > 0
    each per-cell term (CE, and each class's BCE) is first multiplied by (1 - p_t)^g, p_t = exp(-term): the
    probability given to the true label (focal loss, Lin et al. 2017).
    """
    w = weights or ClassWeights.uniform()
    dev = surface_logits.device
    labelled = surface != NO_SURFACE
    target = torch.where(labelled, surface, torch.zeros_like(surface))
    ce = _focal(F.cross_entropy(surface_logits.float(), target, reduction="none"), w.focal_gamma)
    ce = ce * w.surface.to(dev)[target]
    l_surface = _masked_mean(ce, labelled)

    bce = _focal(F.binary_cross_entropy_with_logits(object_logits.float(), objects, reduction="none"), w.focal_gamma)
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
        shape = (-1,) + (1,) * (t.dim() - 1)
        t = torch.where(flip_x.view(shape), t.flip(-1), t)
        out[name] = torch.where(flip_y.view(shape), t.flip(-2), t)
    return out


def random_flips(batch_size: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """Two independent Bernoulli(0.5) flags per example: (flip_x (B,), flip_y (B,)) bool."""
    r = torch.rand(2, batch_size, generator=generator)
    return r[0] < 0.5, r[1] < 0.5
