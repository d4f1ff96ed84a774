"""The settings of `snapseg localize` (:class:`LocalizeConfig`, the CLI's flags) and their presets."""

from __future__ import annotations

from dataclasses import dataclass, field

from snapseg.infra.settings import from_preset

from .evaluate import BASELINES, VARIANTS
from .solvers import SOLVERS


@dataclass
class LocalizeConfig:
    """Settings of `snapseg localize` (None: the pretraining run's value)."""

    # solvers: ransac, voting (neural maps), sfm-sift (the SfM+SIFT baseline, pycolmap: row sfm-sift-streetview)
    solvers: list[str] = field(default_factory=lambda: ["ransac"])
    modalities: list[str] = field(default_factory=lambda: ["multi", "streetview", "aerial"])  # map variants
    # dataset split whose queries are evaluated (default: test; a dataset without test queries falls back to
    # val, then train, with a note)
    split: str | None = None
    num_poses: int = 20_000  # RANSAC hypotheses per query
    retries: int = 8  # minimal sets per hypothesis (most rigid kept)
    num_rotations: int = 360  # voting yaw bins over 360 deg
    refine: bool = True  # local grid refinement around the best pose
    # refine on a 4x coarser grid first, then locally (same final lattice, ~40x fewer poses)
    coarse_to_fine: bool = False
    refine_range: tuple[float, float] = (4.0, 5.0)  # refinement half-ranges (metres, degrees)
    refine_step: tuple[float, float] = (0.2, 0.25)  # refinement steps (metres, degrees)
    mask_out_of_map: bool = False  # score query points off the map or on invalid cells as 0 (else: border)
    log_temperature: float | None = None  # sampling log inverse temperature (None: the run's trained value)
    map_views: int | None = None  # map views per tile (None: the run's)
    # cell of the maps localized against, metres (None: each tile's own; e.g. 0.8, the cpu preset's train_cell)
    map_cell: float | None = None
    view_margin: float | None = None  # metres around a tile where map views may stand (None: the run's)
    max_queries: int | None = None  # evaluate an evenly spread subset of this many queries
    # also localize with a frozen mapper of the run's config and fresh weights (seed: seed), first solver and
    # first modality only: row random-<solver>-<modality>
    random_control: bool = False
    # also localize, the same way, with the frozen mapper as pretraining started it (its backbone weights, e.g.
    # ImageNet, the rest fresh from the run's seed): row imagenet-<solver>-<modality>
    imagenet_control: bool = False
    chance_draws: int = 1000  # poses drawn uniformly on the tile per query for the row 'chance' (0: none)
    figures: int = 3  # maps drawn with their queries (0: none)
    accelerator: str = "auto"  # auto (a GPU when there is one), cpu, gpu or a torch device such as cuda:1
    seed: int = 0  # RANSAC sampling seed
    # localize each query with the N-1 frames before it of its capture sequence (same segment and tile), their
    # query BEVs fused by max pooling in its gravity frame: rows <solver>-<modality>-seq<N> (1: single images)
    sequence: int = 1
    # a `snapseg map` folder: each tile's map is cropped from its stitched map instead of built (its modality
    # variant replaces --modalities; only the queries of the segments it was built from are evaluated)
    stitched: str | None = None
    # folder of the frozen backbone units' outputs, one float16 entry per image, shared with other runs (a
    # pretraining run's frozen-cache/, say); None: kept in memory for this run only
    frozen_cache: str | None = None
    # the --preset these settings started from (a label: the values above are what runs)
    preset_name: str | None = None

    def __post_init__(self):
        if self.sequence < 1:
            raise ValueError(f"sequence must be >= 1, not {self.sequence}")
        for name, allowed in (("solvers", SOLVERS + BASELINES), ("modalities", tuple(VARIANTS))):
            items = list(dict.fromkeys(getattr(self, name)))
            bad = [v for v in items if v not in allowed]
            if bad or not items:
                raise ValueError(f"{name}: unknown value(s) {bad or items}; choose from {','.join(allowed)}")
            setattr(self, name, items)

    @classmethod
    def preset(cls, name: str, **overrides) -> LocalizeConfig:
        """The settings of preset ``name`` (:data:`PRESETS`) with ``overrides``."""
        return from_preset(PRESETS, name, "localize", **overrides)


# cpu: the demo's settings, 0.36-0.45 s per query and map on 2 idle cores (docs/benchmarks.md): 5k hypotheses, refined on a 4x coarser grid first
# and then on the paper's 0.2 m / 0.25 deg lattice, voting at 10 deg bins (then the same refinement).
# paper: the official evaluation (20k hypotheses, 8 retries, full grid refinement), about 12 s per query.
PRESETS = {
    "cpu": lambda: LocalizeConfig(num_poses=5000, coarse_to_fine=True, num_rotations=36),
    "paper": lambda: LocalizeConfig(),
}
