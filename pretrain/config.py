"""PretrainConfig: every number of the contrastive pretraining, JSON-serialisable, with presets.

Presets: ``paper`` (SNAP's R50 recipe; needs a GPU), ``cpu`` (trains on 2 cores in minutes),
``tiny`` (tests).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace

from snapseg.errors import InputError
from snapseg.model import MapperConfig


@dataclass
class PretrainConfig:
    mapper: MapperConfig = field(default_factory=lambda: MapperConfig.preset("paper"))
    # --- optimisation
    lr: float = 5e-5  # Adam; constant for the first half, then cosine decay to 0
    max_steps: int = 400_000  # optimizer steps
    batch_size: int = 1  # examples per device and step
    grad_clip: float = 1.0  # gradient-norm clipping
    precision: str = "bf16-mixed"  # Lightning precision ("32-true", "bf16-mixed", "16-mixed")
    seed: int = 0
    # --- objective
    num_poses: int = 10_000  # RANSAC pose samples (hard negatives) per training example
    val_num_poses: int = 10_000  # pose samples per validation example
    retries: int = 8  # minimal sets drawn per pose; the most rigid pair is kept
    init_log_temperature: float = 2.0  # learnable log inverse temperature, scores scale by exp()
    mask_out_of_map: bool = False  # score points outside the map / footprint as 0 instead of the border
    # relu(q . M) as the paper; off, plain dot products: a small model trained from scratch can push every
    # similarity below 0, where the ReLU passes no gradient and the loss sits at chance for good
    clip_negative_scores: bool = True
    # weight of a dense point-level loss added to the pose InfoNCE: -log softmax over map cells of each
    # query cell's similarity, read bilinearly at its GT location (the official code's early BEVMatcher
    # objective). 0 = the paper's objective; it gives short CPU runs a much denser learning signal.
    point_loss_weight: float = 0.0
    # --- data
    map_views: int = 20  # map views per example (random subset at train, evenly spaced at val)
    view_margin: float = 16.0  # metres around the tile where a map view's camera may stand
    query_z_jitter: float = 2.0  # query height planes shift by U(-j, j) metres at train
    num_workers: int = 4
    # --- logging / validation
    val_every_steps: int = 5000
    val_examples: int = 8192  # at most this many validation examples per validation run
    log_every_steps: int = 100

    def __post_init__(self):
        if isinstance(self.mapper, dict):
            self.mapper = MapperConfig(**self.mapper)

    @classmethod
    def preset(cls, name: str, **overrides) -> PretrainConfig:
        if name not in PRESETS:
            raise ValueError(f"unknown pretrain preset {name!r}; choose from {sorted(PRESETS)}")
        return replace(PRESETS[name](), **overrides)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "pretrain config") -> PretrainConfig:
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise InputError(where, f"unknown pretrain config keys {unknown}")
        d = dict(d)
        if isinstance(d.get("mapper"), dict):
            d["mapper"] = MapperConfig.from_dict(d["mapper"], where)
        try:
            return cls(**d)
        except (TypeError, ValueError) as e:
            raise InputError(where, f"invalid pretrain config: {e}") from None

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"


PRESETS = {
    "paper": lambda: PretrainConfig(),
    "cpu": lambda: PretrainConfig(
        mapper=MapperConfig.preset("cpu"), lr=1e-3, max_steps=400, precision="32-true",
        num_poses=1000, val_num_poses=2000, map_views=8, num_workers=0, point_loss_weight=1.0,
        clip_negative_scores=False,
        val_every_steps=100, val_examples=16, log_every_steps=10,
    ),
    "tiny": lambda: PretrainConfig(
        mapper=MapperConfig.preset("tiny"), lr=3e-3, max_steps=20, precision="32-true",
        num_poses=128, val_num_poses=128, map_views=4, num_workers=0,
        val_every_steps=10, val_examples=4, log_every_steps=1,
    ),
}
