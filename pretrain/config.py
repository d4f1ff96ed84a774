"""PretrainConfig: every number of the contrastive pretraining, JSON-serialisable, with presets.

Presets: ``paper`` (SNAP's R50 recipe; needs a GPU), ``cpu`` (learns on 2 cores in minutes: a 5-minute
budget, at most 2000 steps), ``tiny`` (tests). Every departure of ``cpu`` from the paper's objective is an option below whose ``paper`` value
is the paper's (docs/pretrain.md lists them with what each does to the learning curve).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields

from snapseg.infra.errors import InputError
from snapseg.infra.settings import from_preset
from snapseg.model import MapperConfig

SCHEDULES = ("half-cosine", "cosine")
OFF_MAP = ("border", "neutral")


@dataclass
class PretrainConfig:
    mapper: MapperConfig = field(default_factory=lambda: MapperConfig.preset("paper"))
    # --- optimisation
    lr: float = 5e-5  # Adam
    lr_schedule: str = "half-cosine"  # "half-cosine" (paper: constant, then cosine to 0 over the 2nd half), "cosine"
    warmup_steps: int = 0  # linear warm-up from 0 (the paper: none)
    temperature_lr: float | None = None  # Adam lr of the log temperature (None: ``lr``)
    max_steps: int = 400_000  # optimizer steps
    # wall-time budget of training in minutes (None: none); the lr schedule ends with it (may change on resume)
    max_minutes: float | None = None
    batch_size: int = 1  # maps per device and step
    grad_clip: float = 1.0  # gradient-norm clipping
    precision: str = "bf16-mixed"  # Lightning precision ("32-true", "bf16-mixed", "16-mixed")
    seed: int = 0
    # --- objective
    num_poses: int = 10_000  # RANSAC pose samples (hard negatives) per training query
    val_num_poses: int = 10_000  # pose samples per validation query
    retries: int = 8  # minimal sets drawn per pose; the most rigid pair is kept
    init_log_temperature: float = 2.0  # learnable log inverse temperature, scores scale by exp()
    mask_out_of_map: bool = False  # score points outside the map / footprint as 0 instead of the border
    # what a query point reads in E when a pose puts it off the map: "border" (the paper: the clamped border
    # cell) or "neutral" (its mean similarity over the map: no evidence either way)
    off_map: str = "border"
    # unobserved map cells: never sampled, left out of the point loss, and in E each query point reads its
    # mean similarity over the observed cells there (no evidence either way). The official code scores them
    # 0 (their features are 0), which beats every learnt negative similarity when scores are not clipped.
    mask_invalid_cells: bool = True
    # relu(q . M) as the paper; off, plain dot products: a small model trained from scratch can push every
    # similarity below 0, where the ReLU passes no gradient and the loss sits at chance for good
    clip_negative_scores: bool = True
    # weight of a dense point-level loss added to the pose InfoNCE: -log softmax over map cells of each
    # query cell's similarity, read bilinearly at its GT location (the official code's early BEVMatcher
    # objective). 0 = the paper's objective; it gives short CPU runs a much denser learning signal.
    point_loss_weight: float = 0.0
    # weight of a dense map-to-map term (paper: 0): each tile's ground-level plane and aerial plane (other
    # captures, other viewpoints) are aligned cell by cell at the identity pose, -log softmax over the other
    # plane's cells of ``cross_modal_cells`` random cells, both ways
    cross_modal_weight: float = 0.0
    cross_modal_cells: int = 256
    # (metres, degrees): sampled poses within both of the GT are dropped from the negatives (paper: none)
    exclude_near_gt: tuple[float, float] | None = None
    # pose-range curriculum (paper: none): at step 0 RANSAC correspondences are drawn only within this
    # many metres of each query point's GT location; the radius grows linearly to the whole map at
    # ``curriculum_steps``
    curriculum_radius: float | None = None
    curriculum_steps: int = 0
    # --- data
    map_views: int = 20  # map views per map (random subset at train, evenly spaced at validation)
    view_margin: float = 16.0  # metres around the tile where a map view's camera may stand
    min_view_overlap: float = 0.0  # share of a view's ground frustum inside the tile to map it (0: any)
    queries_per_map: int = 1  # queries of the tile aligned with each map built (the paper: 1)
    view_queries: int = 0  # held-out map views of the map capture added as extra queries at train time
    train_cell: float | None = None  # cell size of training and validation maps (None: the tile's)
    # training maps of the last fine_cell_share of training on this finer grid, metres (None: never), nearer the
    # tile's cell that fine-tuning reads; validation stays at train_cell, so its losses compare across the run
    fine_cell: float | None = None
    fine_cell_share: float = 0.0  # that share of the steps or of the time budget, whichever is further along
    query_z_jitter: float = 2.0  # query height planes shift by U(-j, j) metres at train
    photometric_jitter: float = 0.0  # per-image colour/brightness/contrast/gamma jitter at train (+-share; paper: 0)
    num_workers: int = 4
    # folder of the frozen backbone units' outputs, one float16 entry per image (None: RUN/frozen-cache); any
    # number of runs may share one, and localize / finetune --frozen-cache read it
    frozen_cache: str | None = None
    # --- logging / validation
    val_every_steps: int = 5000
    val_examples: int = 8192  # at most this many validation maps per validation run
    train_eval_examples: int = 0  # train maps also scored as at validation (train/val gap), logged as trainval/*
    log_every_steps: int = 100
    # the --preset these settings started from (a label: the values above are what runs)
    preset_name: str | None = None

    def __post_init__(self):
        if isinstance(self.mapper, dict):
            self.mapper = MapperConfig(**self.mapper)
        if self.exclude_near_gt is not None:
            self.exclude_near_gt = tuple(float(v) for v in self.exclude_near_gt)
            if len(self.exclude_near_gt) != 2:
                raise ValueError("exclude_near_gt must be (metres, degrees)")
        if self.off_map not in OFF_MAP:
            raise ValueError(f"off_map must be one of {OFF_MAP}, got {self.off_map!r}")
        if self.lr_schedule not in SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {SCHEDULES}, got {self.lr_schedule!r}")
        if self.queries_per_map < 1 or self.view_queries < 0 or self.map_views < 1:
            raise ValueError("need queries_per_map >= 1, view_queries >= 0 and map_views >= 1")
        if self.train_cell is not None and self.train_cell < self.mapper.cell - 1e-9:
            raise ValueError("train_cell must be >= the mapper's cell")
        if self.fine_cell is not None and self.fine_cell < self.mapper.cell - 1e-9:
            raise ValueError("fine_cell must be >= the mapper's cell")
        if not 0 <= self.fine_cell_share <= 1:
            raise ValueError("fine_cell_share must be in [0, 1]")

    @classmethod
    def preset(cls, name: str, **overrides) -> PretrainConfig:
        return from_preset(PRESETS, name, "pretrain", **overrides)

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["exclude_near_gt"] is not None:
            d["exclude_near_gt"] = list(d["exclude_near_gt"])
        return d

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
        mapper=MapperConfig.preset("cpu"),
        lr=1e-3,
        lr_schedule="cosine",
        warmup_steps=20,
        max_steps=2000,
        max_minutes=5.0,
        temperature_lr=3e-2,
        precision="32-true",
        num_poses=1000,
        val_num_poses=2000,
        map_views=6,
        min_view_overlap=0.1,
        queries_per_map=8,
        view_queries=2,
        train_cell=0.8,
        num_workers=0,
        point_loss_weight=1.0,
        clip_negative_scores=False,
        exclude_near_gt=(0.5, 1.0),
        val_every_steps=100,
        val_examples=8,
        train_eval_examples=4,
        log_every_steps=10,
    ),
    "tiny": lambda: PretrainConfig(
        mapper=MapperConfig.preset("tiny"),
        lr=3e-3,
        max_steps=20,
        precision="32-true",
        num_poses=128,
        val_num_poses=128,
        map_views=4,
        num_workers=0,
        queries_per_map=2,
        val_every_steps=10,
        val_examples=4,
        log_every_steps=1,
    ),
}
