"""MapperConfig: every architectural number of the neural mapper, JSON-serialisable, with presets.

Presets: ``tiny`` (unit tests, seconds), ``cpu`` (trains on 2 CPU cores), ``paper`` (SNAP: BiT R50,
128/32 dims, 60 height planes over 12 m, 32 depth bins over [1, 32] m, 4 views per point).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace

from snapseg.infra.errors import InputError

from .backbones import BackboneSpec

MODALITIES = ("streetview", "aerial")
COLUMN_POOLINGS = ("max", "mean", "depth")
MONOCULAR_PRIORS = ("occupancy", "none", "ray_mlp")


@dataclass
class MapperConfig:
    # --- image backbone of the ground-level encoder (snapseg.model.backbones)
    backbone: str = "bit_resnet"  # "bit_resnet" (the paper's BiT ResNet-v2) or "efficientnet_lite0" / 1 / 2
    backbone_weights: str = "none"  # "none" (fresh), "imagenet" (EfficientNet's, from its wheel) or a file path
    backbone_frozen_stages: int = 0  # 0: train all; 1: freeze the stem; k: the stem and the first k - 1 stages
    # BatchNorm of EfficientNet: "frozen" (ImageNet statistics, eval mode; measured in docs/benchmarks.md) or
    # "batch" (statistics of each batch of map views)
    backbone_norm: str = "frozen"
    backbone_blocks: list[int] = field(default_factory=lambda: [3, 4, 6, 3])  # bit_resnet: units per stage (R50)
    backbone_width: int = 64  # bit_resnet: root width; stage i has 64*w*2^i mid channels, 4x that out
    backbone_levels: int = 3  # EfficientNet: FPN levels at strides 4, 8, 16 (4: also 32)
    image_scale: float = 1.0  # input images are resized by this factor before encoding
    # --- aerial backbone: bit_resnet at stride 1 (no root block), or EfficientNet at stride 2 on a crop
    # sampled at half the cell size, so that both give features at the cell size
    aerial_backbone: str = "bit_resnet"
    aerial_weights: str = "none"
    aerial_frozen_stages: int = 0
    aerial_blocks: list[int] = field(default_factory=lambda: [3, 4, 6, 3])
    aerial_width: int = 64
    aerial_levels: int = 4  # EfficientNet: FPN levels at strides 2, 4, 8, 16
    # --- features
    feature_dim: int = 128  # C: neural-map feature channels
    matching_dim: int = 32  # Cm: matching features (L2-normalised)
    fusion_hidden: int = 256  # hidden width of the per-point fusion MLP (2C+1 -> hidden -> C)
    # --- ground-level lifting
    depth_bins: int = 32  # D log-spaced depth-score bins per pixel
    depth_min: float = 1.0  # metres, first bin
    depth_max: float = 32.0  # metres, last bin
    height_planes: int = 60  # K planes per BEV column
    z_below: float = 4.0  # the column starts this far below the (median) camera height
    z_height: float = 12.0  # column height in metres (plane spacing = z_height / height_planes)
    views_per_point: int = 4  # closest visible views kept per 3D point
    fusion_variance: bool = True  # feed the across-view feature variance to the fusion MLP (paper: yes)
    # pooling of a column's points: "max" (the paper: channel-wise max over the valid points), "mean" (the
    # paper's vertical-pooling ablation: the mean over the valid points) or "depth" (a mean weighted by the
    # softmax over the column of each point's best depth score: visible surfaces)
    column_pooling: str = "max"
    # --- ablations of the ground-level encoder (paper appendix, "Design decisions"); the defaults are SNAP
    # (a) fixed-height plane: lift onto ONE horizontal plane this far below the camera (the map: the median
    # camera height; paper: 2.5 m) instead of the column of height_planes planes; the query's train-time
    # height jitter does not move it. None: the column.
    fixed_plane_below: float | None = None
    # how the views of a 3D point are combined before the fusion MLP:
    # "occupancy" (SNAP): weights softmax(depth score) over the views, plus the max-score channel;
    # "none" ((b), no monocular occupancy): uniform weights over the visible views, no score channel;
    # "ray_mlp" ((d), ray conditioning): every observation's feature f becomes f + MLP([f, log10 depth,
    # unit ray in the camera frame]), then uniform weights, no score channel.
    # The paper's (c) "no multi-view variance" is monocular_prior="none" with fusion_variance=False.
    monocular_prior: str = "occupancy"
    max_view_distance: float | None = None  # metres; points farther from every kept view are invalid
    chunk_cells: int = 1024  # BEV columns per lifting chunk
    checkpoint_lifting: bool = True  # gradient-checkpoint each chunk (memory for compute)
    checkpoint_backbones: bool = True  # gradient-checkpoint every ResNet unit (memory for compute)
    encoder_chunk: int = 4  # views per gradient-checkpointed image-encoder call (0: one call, no checkpoint)
    # --- map / query
    cell: float = 0.2  # expected map cell (metres); the tile's own cell is used when building
    modalities: list[str] = field(default_factory=lambda: list(MODALITIES))  # map modalities
    modality_dropout: float = 0.5  # probability to drop a modality at train time (all dropped -> keep all)
    query_depth: float = 16.0  # query frustum depth, metres
    query_hfov_deg: float = 72.0  # query frustum horizontal field of view, degrees
    query_cell: float = 0.2  # query grid spacing, metres (>= cell)

    def __post_init__(self):
        self.backbone_blocks = [int(b) for b in self.backbone_blocks]
        self.aerial_blocks = [int(b) for b in self.aerial_blocks]
        self.modalities = list(self.modalities)
        bad = [m for m in self.modalities if m not in MODALITIES]
        if bad or not self.modalities:
            raise ValueError(f"modalities must be a non-empty subset of {MODALITIES}, got {self.modalities}")
        if not self.backbone_blocks or not self.aerial_blocks or min(self.backbone_blocks + self.aerial_blocks) < 1:
            raise ValueError("backbone_blocks and aerial_blocks need at least one stage of >= 1 unit")
        self.image_spec.check("backbone")
        self.aerial_spec.check("aerial_backbone")
        if self.query_cell < self.cell - 1e-9:
            raise ValueError("query_cell must be >= cell")
        if self.column_pooling not in COLUMN_POOLINGS:
            raise ValueError(f"column_pooling must be one of {COLUMN_POOLINGS}, got {self.column_pooling!r}")
        if self.monocular_prior not in MONOCULAR_PRIORS:
            raise ValueError(f"monocular_prior must be one of {MONOCULAR_PRIORS}, got {self.monocular_prior!r}")
        if self.column_pooling == "depth" and self.monocular_prior != "occupancy":
            raise ValueError("column_pooling 'depth' weighs by the depth scores: it needs monocular_prior 'occupancy'")
        if self.fixed_plane_below is not None:
            self.fixed_plane_below = float(self.fixed_plane_below)
            if not math.isfinite(self.fixed_plane_below):
                raise ValueError("fixed_plane_below must be a finite number of metres (or None)")
        if not 0 <= self.modality_dropout < 1:
            raise ValueError("modality_dropout must be in [0, 1)")
        if self.depth_bins < 2 or self.depth_min <= 0 or self.depth_max <= self.depth_min:
            raise ValueError("need depth_bins >= 2 and 0 < depth_min < depth_max")

    @property
    def image_spec(self) -> BackboneSpec:
        """The ground-level encoder's backbone."""
        return BackboneSpec(
            self.backbone,
            self.backbone_weights,
            self.backbone_frozen_stages,
            self.backbone_norm,
            tuple(self.backbone_blocks),
            self.backbone_width,
            self.backbone_levels,
            first_stride=4,
        )

    @property
    def aerial_spec(self) -> BackboneSpec:
        """The aerial encoder's backbone (its BatchNorm follows ``backbone_norm``)."""
        return BackboneSpec(
            self.aerial_backbone,
            self.aerial_weights,
            self.aerial_frozen_stages,
            self.backbone_norm,
            tuple(self.aerial_blocks),
            self.aerial_width,
            self.aerial_levels,
            first_stride=1 if self.aerial_backbone == "bit_resnet" else 2,
        )

    @property
    def has_backbone_weights(self) -> bool:
        """Whether a backbone the mapper uses starts from weights (else the ImageNet-init control would equal the
        random-init one)."""
        return self.backbone_weights != "none" or ("aerial" in self.modalities and self.aerial_weights != "none")

    @property
    def plane_spacing(self) -> float:
        return self.z_height / self.height_planes

    @property
    def lifted_planes(self) -> int:
        """Points per BEV column: 1 for the fixed-height plane, else height_planes."""
        return 1 if self.fixed_plane_below is not None else self.height_planes

    # --- presets and JSON --------------------------------------------------------------------
    @classmethod
    def preset(cls, name: str, **overrides) -> MapperConfig:
        if name not in PRESETS:
            raise ValueError(f"unknown mapper preset {name!r}; choose from {sorted(PRESETS)}")
        return replace(cls(**PRESETS[name]), **overrides)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "mapper config") -> MapperConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(where, f"unknown mapper config keys {unknown}")
        try:
            return cls(**d)
        except (TypeError, ValueError) as e:
            raise InputError(where, f"invalid mapper config: {e}") from None

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"


PRESETS: dict[str, dict] = {
    "paper": {},
    "cpu": dict(
        # ImageNet EfficientNet-Lite0 (against BiT from scratch: docs/benchmarks.md, "Pretrained backbones"),
        # frozen but for its last stage (stride 16, 112 channels), which trains on top of the cached frozen
        # outputs: 10 minutes reach val loss 2.27 nats below chance and 22.9% multi-modal localization, against
        # 14.01 / 10.4% in 5 minutes frozen whole (docs/benchmarks.md, "The learning curve with frozen means frozen")
        backbone="efficientnet_lite0",
        backbone_weights="imagenet",
        backbone_frozen_stages=5,  # the stem and the first 4 of the 5 stages of the 3 FPN levels
        image_scale=1.0,
        # the aerial encoder on the same weights, frozen the same way (mean AP of the semantic head 0.41 against
        # 0.32 with a width-8 BiT from scratch, at the same step time: docs/benchmarks.md, "The aerial encoder on
        # ImageNet weights")
        aerial_backbone="efficientnet_lite0",
        aerial_weights="imagenet",
        aerial_frozen_stages=5,
        aerial_blocks=[1, 1, 1],  # used by aerial_backbone=bit_resnet: the width-8 BiT of before
        aerial_width=8,
        feature_dim=48,
        matching_dim=32,
        fusion_hidden=64,
        depth_bins=16,
        height_planes=12,
        views_per_point=2,
        chunk_cells=8192,
        checkpoint_lifting=False,
        checkpoint_backbones=False,
        encoder_chunk=0,
        query_cell=0.8,  # 0.8 m query grid (~290 cells): 2x faster steps than 0.4 m on 2 cores
    ),
    "tiny": dict(
        backbone_blocks=[1, 1],
        backbone_width=8,
        aerial_blocks=[1],
        aerial_width=8,
        feature_dim=16,
        matching_dim=8,
        fusion_hidden=16,
        depth_bins=8,
        height_planes=4,
        views_per_point=2,
        chunk_cells=256,
        checkpoint_backbones=False,
        encoder_chunk=0,
        query_depth=8.0,
        query_cell=0.8,
    ),
}

# The paper's ablations of the ground-level encoder as MapperConfig overrides (appendix tables "ground-level
# encoder" (a)-(d) and "pooling operators", vertical pooling); "snap" is the model itself. The paper's (d)
# also halved the batch size and the height planes to fit its GPU memory; here every variant keeps the preset.
ABLATIONS: dict[str, dict] = {
    "snap": {},
    "fixed_plane": {"fixed_plane_below": 2.5},  # (a)
    "no_occupancy": {"monocular_prior": "none"},  # (b)
    "no_variance": {"monocular_prior": "none", "fusion_variance": False},  # (c): no variance and no occupancy
    "ray_mlp": {"monocular_prior": "ray_mlp"},  # (d)
    "mean_pooling": {"column_pooling": "mean"},
}
