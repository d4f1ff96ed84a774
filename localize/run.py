"""One localization evaluation, as named steps: settings, the run's training settings, evaluation, the
random-init and chance controls, summaries (localize.summaries), and the output folder (localize.report; see
localize.cli for its files).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from tqdm.auto import tqdm

from pretrain.config import PretrainConfig
from snapseg.data.dataset import DatasetReader
from snapseg.data.outputs import DatasetFolder, LocalizeRun, PretrainRun
from snapseg.infra.atomic import read_json
from snapseg.infra.errors import InputError
from snapseg.infra.progress import log
from snapseg.infra.settings import dump, from_preset
from snapseg.model import NeuralMapper
from snapseg.model.frozen_cache import FrozenPrefixCache

from .evaluate import BASELINES, VARIANTS, EvalPlan, evaluate, select_queries
from .records import QueryRecord
from .report import write_outputs
from .sfm_baseline import evaluate_sfm
from .sfm_colmap import SfmConfig
from .solvers import SOLVERS, SolverConfig
from .stitch_localize import stitched_localization
from .summaries import chance_summary, group_records, mb_per_tile, neural_map_bytes, variant_summary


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


@dataclass(frozen=True)
class RunSettings:
    """What localization takes from the pretraining run: its config (defaults when the mapper folder has
    no pretrain.json) and the trained sampling temperature (objective.json)."""

    config: PretrainConfig
    log_temperature: float
    log_temperature_source: str


def read_run(mapper: Path) -> RunSettings:
    run = PretrainRun(mapper if mapper.is_dir() else mapper.parent)
    cfg_path, obj_path = run.settings, run.objective
    cfg = PretrainConfig.from_dict(json_object(cfg_path), cfg_path) if cfg_path.is_file() else PretrainConfig()
    log_t, source = cfg.init_log_temperature, str(cfg_path) if cfg_path.is_file() else "default"
    if obj_path.is_file():
        obj = json_object(obj_path)
        if "log_temperature" in obj:
            log_t, source = float(obj["log_temperature"]), str(obj_path)
    return RunSettings(cfg, log_t, source)


def json_object(path: Path) -> dict:
    d = read_json(path)
    if not isinstance(d, dict):
        raise InputError(path, "expected a JSON object")
    return d


def solver_configs(opts: LocalizeConfig, run: RunSettings) -> list[SolverConfig]:
    log_t = opts.log_temperature if opts.log_temperature is not None else run.log_temperature
    try:
        return [
            SolverConfig(
                s,
                num_poses=opts.num_poses,
                retries=opts.retries,
                log_temperature=log_t,
                num_rotations=opts.num_rotations,
                refine=opts.refine,
                coarse_to_fine=opts.coarse_to_fine,
                xy_range=opts.refine_range[0],
                deg_range=opts.refine_range[1],
                xy_step=opts.refine_step[0],
                deg_step=opts.refine_step[1],
                mask_out_of_map=opts.mask_out_of_map,
                seed=opts.seed,
                clip_negative_scores=run.config.clip_negative_scores,
                mask_invalid_cells=run.config.mask_invalid_cells,
            )
            for s in opts.solvers
            if s in SOLVERS
        ]
    except ValueError as e:
        raise InputError(None, str(e)) from None


def eval_plan(opts: LocalizeConfig, run: RunSettings) -> EvalPlan:
    c = run.config
    return EvalPlan(
        solver_configs(opts, run),
        opts.modalities,
        opts.split,
        opts.map_views if opts.map_views is not None else c.map_views,
        opts.view_margin if opts.view_margin is not None else c.view_margin,
        c.min_view_overlap,
        opts.max_queries,
        opts.sequence,
        opts.map_cell,
    )


def torch_device(accelerator: str) -> torch.device:
    if accelerator == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device("cuda" if accelerator == "gpu" else accelerator)


@dataclass
class LocalizeResult:
    run: LocalizeRun  # the output folder's contract
    summaries: dict[str, dict]  # "<solver>-<modality>" (and "random-...", "chance") -> summary
    records: list[QueryRecord]

    @property
    def root(self) -> Path:
        return self.run.root


def controls(mapper, run: RunSettings, opts: LocalizeConfig) -> list[tuple[str, object]]:
    """The frozen control mappers asked for: ("random", every weight fresh from ``opts.seed``) and ("imagenet",
    the pretraining start: the configured backbone weights, the rest fresh from the run's seed)."""
    out = []
    if opts.random_control:
        out.append(("random", NeuralMapper.fresh(mapper.config, opts.seed, backbone_weights=False)))
    if opts.imagenet_control:
        if mapper.config.has_backbone_weights:
            out.append(("imagenet", NeuralMapper.fresh(mapper.config, run.config.seed)))
        else:
            log.warning("note: the mapper's backbones start from no weights: no imagenet control")
    return out


FALLBACK_SPLITS = ("test", "val", "train")  # the default split, then the ones used in its place


def choose_split(reader: DatasetReader, split: str | None) -> str:
    """The split whose queries are localized: ``split`` when asked for (InputError when the dataset lacks it),
    else the first of :data:`FALLBACK_SPLITS` with a query, with one note line when it is not test."""
    index = DatasetFolder(Path(reader.root)).index
    if split is not None:
        if split not in reader.splits:
            raise InputError(index, f"no split {split!r} (has {sorted(reader.splits)})")
        return split
    for s in FALLBACK_SPLITS:
        if select_queries(reader, s, None):
            if s != FALLBACK_SPLITS[0]:
                why = "no 'test' split" if "test" not in reader.splits else "no query in the 'test' split"
                log.info(f"note: {why} in {reader.root}: localizing the {s!r} split's queries")
            return s
    raise InputError(Path(reader.root) / "queries.jsonl", f"no query in any split ({', '.join(FALLBACK_SPLITS)})")


def check_modalities(mapper, opts: LocalizeConfig, mapper_path: Path) -> None:
    have = set(mapper.config.modalities)
    for v in opts.modalities:
        if not set(VARIANTS[v]) <= have:
            raise InputError(
                mapper_path,
                f"modality variant {v!r} needs {list(VARIANTS[v])} but the mapper was trained with {sorted(have)}",
            )


class MapRecorder:
    """``on_map`` of the evaluations: every map's storage bytes, keyed (segment, tile, variant or baseline
    solver), and the first ``figures`` maps of the first modality variant, kept for the figures."""

    def __init__(self, opts: LocalizeConfig):
        self.first_variant, self.figures = opts.modalities[0], opts.figures
        self.storage: dict[tuple[str, str, str], int] = {}
        self.kept: dict[tuple[str, str], object] = {}

    def neural(self, seg: str, tile: str, variant: str, nmap) -> None:
        self.storage[(seg, tile, variant)] = neural_map_bytes(nmap)
        if variant == self.first_variant and len(self.kept) < self.figures:
            self.kept[(seg, tile)] = nmap

    def sfm(self, seg: str, tile: str, solver: str, smap) -> None:
        self.storage[(seg, tile, solver)] = smap.storage_bytes()


def query_bar(n: int, desc: str, progress: bool):
    return tqdm(total=n, desc=desc, unit="query", disable=None if progress else True)


def solver_records(
    reader, mapper, plan: EvalPlan, opts: LocalizeConfig, n: int, maps: MapRecorder, progress: bool
) -> list[QueryRecord]:
    """The records of the neural-map solvers, then of the SfM+SIFT baseline (the same queries and map views,
    its own maps)."""
    records: list[QueryRecord] = []
    if plan.solvers:
        with query_bar(n, "localize", progress) as bar:
            records.extend(evaluate(reader, mapper, plan, progress=bar.update, on_map=maps.neural))
    if any(s in BASELINES for s in opts.solvers):
        with query_bar(n, "localize (sfm-sift)", progress) as bar:
            records.extend(evaluate_sfm(reader, plan, SfmConfig(seed=opts.seed), progress=bar.update, on_map=maps.sfm))
    return records


def control_records(
    reader,
    mapper,
    run: RunSettings,
    plan: EvalPlan,
    opts: LocalizeConfig,
    n: int,
    device,
    progress: bool,
    cache: FrozenPrefixCache | None = None,
) -> list[QueryRecord]:
    """The same solver on frozen controls: a freshly initialised mapper (what training added) and the mapper as
    pretraining started it, ImageNet backbone and the rest fresh from the run's seed (what SNAP added to it)."""
    records: list[QueryRecord] = []
    for name, control in controls(mapper, run, opts) if plan.solvers else []:
        untrained = replace(plan.solvers[0], log_temperature=run.config.init_log_temperature)
        control.use_frozen_cache(cache)
        with query_bar(n, f"localize ({name} control)", progress) as bar:
            records.extend(
                evaluate(
                    reader,
                    control.to(device).eval(),
                    replace(plan, solvers=[untrained], variants=opts.modalities[:1]),
                    progress=bar.update,
                    mapper_name=name,
                )
            )
    return records


def all_summaries(
    reader, by_name: dict[str, list[QueryRecord]], storage: dict, opts: LocalizeConfig
) -> dict[str, dict]:
    """Summary per key with its map storage, and the chance reference (``opts.chance_draws`` > 0)."""
    summaries = {k: variant_summary(v) for k, v in by_name.items()}
    for k, v in by_name.items():
        summaries[k]["mb_per_tile"] = mb_per_tile(v, storage)
    if opts.chance_draws > 0:
        summaries["chance"] = chance_summary(reader, next(iter(by_name.values())), opts.chance_draws, opts.seed)
    return summaries


def first_key(plan: EvalPlan, opts: LocalizeConfig) -> str:
    """The summary key of the first solver and modality (the maps' figures show its poses)."""
    if not plan.solvers:
        return ""
    return f"{plan.solvers[0].solver}-{opts.modalities[0]}" + (f"-seq{opts.sequence}" if opts.sequence > 1 else "")


def localize(data: Path, mapper_path: Path, out: Path, opts: LocalizeConfig, progress: bool = True) -> LocalizeResult:
    """Evaluate the split's queries and write ``out`` as a whole (replaced atomically)."""
    reader = DatasetReader(data)
    opts = replace(opts, split=choose_split(reader, opts.split))
    device = torch_device(opts.accelerator)
    mapper = NeuralMapper.load(mapper_path).to(device).eval()
    cache = FrozenPrefixCache(opts.frozen_cache)  # the ImageNet-init control shares the frozen units' outputs
    mapper.use_frozen_cache(cache)
    if opts.stitched is not None:  # tile maps cropped from a stitched map (localize.stitch_localize)
        mapper, opts = stitched_localization(mapper, reader, opts)
    check_modalities(mapper, opts, mapper_path)
    run = read_run(Path(mapper_path))
    plan = eval_plan(opts, run)
    source = "--log-temperature" if opts.log_temperature is not None else run.log_temperature_source
    if plan.solvers:
        log.info(f"sampling log temperature {plan.solvers[0].log_temperature:.3f} ({source})")
    n = len(select_queries(reader, plan.split, plan.max_queries))
    if n == 0:
        raise InputError(Path(data) / "queries.jsonl", f"no query of a {opts.split!r}-split segment")
    maps = MapRecorder(opts)
    records = solver_records(reader, mapper, plan, opts, n, maps, progress)
    if not records:
        raise InputError(data, "no query could be evaluated (missing modalities for every variant)")
    records += control_records(reader, mapper, run, plan, opts, n, device, progress, cache)
    by_name = group_records(records)
    summaries = all_summaries(reader, by_name, maps.storage, opts)
    figures = opts.figures > 0
    written = write_outputs(
        out, reader, records, by_name, summaries, maps.kept, first_key(plan, opts), figures, dump(opts)
    )
    return LocalizeResult(written, summaries, records)
