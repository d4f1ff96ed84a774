"""One localization evaluation, as named steps: settings, the run's training settings, evaluation, the
random-init and chance controls, summaries, and the output folder (see localize.cli for its files).
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pretrain.config import PretrainConfig
from snapseg.infra.atomic import read_json
from snapseg.infra.errors import InputError
from snapseg.infra.progress import log

from .evaluate import BASELINES, SOLVERS, VARIANTS, EvalPlan, QueryRecord, SolverConfig
from .metrics import AUC_THRESHOLDS, slices, summarize, threshold_key


@dataclass
class LocalizeOptions:
    """Settings of `snapseg localize` (None: the pretraining run's value)."""

    # solvers: ransac, voting (neural maps), sfm-sift (the SfM+SIFT baseline, pycolmap: row sfm-sift-streetview)
    solvers: list[str] = field(default_factory=lambda: ["ransac"])
    modalities: list[str] = field(default_factory=lambda: ["multi", "streetview", "aerial"])  # map variants
    split: str = "test"  # dataset split whose queries are evaluated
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

    def __post_init__(self):
        if self.sequence < 1:
            raise ValueError(f"sequence must be >= 1, not {self.sequence}")
        for name, allowed in (("solvers", SOLVERS + BASELINES), ("modalities", tuple(VARIANTS))):
            items = list(dict.fromkeys(getattr(self, name)))
            bad = [v for v in items if v not in allowed]
            if bad or not items:
                raise ValueError(f"{name}: unknown value(s) {bad or items}; choose from {','.join(allowed)}")
            setattr(self, name, items)


@dataclass(frozen=True)
class RunSettings:
    """What localization takes from the pretraining run: its config (defaults when the mapper folder has
    no pretrain.json) and the trained sampling temperature (objective.json)."""

    config: PretrainConfig
    log_temperature: float
    log_temperature_source: str


def read_run(mapper: Path) -> RunSettings:
    run = mapper if mapper.is_dir() else mapper.parent
    cfg_path, obj_path = run / "pretrain.json", run / "objective.json"
    cfg = PretrainConfig.from_dict(_json_object(cfg_path), cfg_path) if cfg_path.is_file() else PretrainConfig()
    log_t, source = cfg.init_log_temperature, str(cfg_path) if cfg_path.is_file() else "default"
    if obj_path.is_file():
        obj = _json_object(obj_path)
        if "log_temperature" in obj:
            log_t, source = float(obj["log_temperature"]), str(obj_path)
    return RunSettings(cfg, log_t, source)


def _json_object(path: Path) -> dict:
    d = read_json(path)
    if not isinstance(d, dict):
        raise InputError(path, "expected a JSON object")
    return d


def solver_configs(opts: LocalizeOptions, run: RunSettings) -> list[SolverConfig]:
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


def eval_plan(opts: LocalizeOptions, run: RunSettings) -> EvalPlan:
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
    )


def torch_device(accelerator: str):
    import torch

    if accelerator == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device("cuda" if accelerator == "gpu" else accelerator)


@dataclass
class LocalizeResult:
    out: Path
    summaries: dict[str, dict]  # "<solver>-<modality>" (and "random-...", "chance") -> summary
    records: list[QueryRecord]


def _controls(mapper, run: RunSettings, opts: LocalizeOptions) -> list[tuple[str, object]]:
    """The frozen control mappers asked for: ("random", every weight fresh from ``opts.seed``) and ("imagenet",
    the pretraining start: the configured backbone weights, the rest fresh from the run's seed)."""
    from snapseg.model import NeuralMapper

    out = []
    if opts.random_control:
        out.append(("random", NeuralMapper.fresh(mapper.config, opts.seed, backbone_weights=False)))
    if opts.imagenet_control:
        if mapper.config.has_backbone_weights:
            out.append(("imagenet", NeuralMapper.fresh(mapper.config, run.config.seed)))
        else:
            log.warning("note: the mapper's backbones start from no weights: no imagenet control")
    return out


def localize(data: Path, mapper_path: Path, out: Path, opts: LocalizeOptions, progress: bool = True) -> LocalizeResult:
    """Evaluate the split's queries and write ``out`` as a whole (replaced atomically)."""
    from tqdm.auto import tqdm

    from snapseg.data.dataset import DatasetReader
    from snapseg.model import NeuralMapper

    from .evaluate import evaluate, select_queries
    from .sfm_baseline import neural_map_bytes

    reader = DatasetReader(data)
    if opts.split not in reader.splits:
        raise InputError(Path(data) / "dataset.json", f"no split {opts.split!r} (has {sorted(reader.splits)})")
    device = torch_device(opts.accelerator)
    mapper = NeuralMapper.load(mapper_path).to(device).eval()
    if opts.stitched is not None:  # tile maps cropped from a stitched map (localize.stitch)
        from .stitch import stitched_localization

        mapper, opts = stitched_localization(mapper, reader, opts)
    have = set(mapper.config.modalities)
    for v in opts.modalities:
        if not set(VARIANTS[v]) <= have:
            raise InputError(
                mapper_path,
                f"modality variant {v!r} needs {list(VARIANTS[v])} but the mapper was trained with {sorted(have)}",
            )
    run = read_run(Path(mapper_path))
    plan = eval_plan(opts, run)
    source = "--log-temperature" if opts.log_temperature is not None else run.log_temperature_source
    if plan.solvers:
        log.info(f"sampling log temperature {plan.solvers[0].log_temperature:.3f} ({source})")
    n = len(select_queries(reader, plan.split, plan.max_queries))
    if n == 0:
        raise InputError(Path(data) / "queries.jsonl", f"no query of a {opts.split!r}-split segment")
    kept: dict[tuple[str, str], object] = {}

    storage: dict[tuple[str, str, str], int] = {}  # (segment, tile, variant or baseline solver) -> map bytes

    def keep_map(seg: str, tile: str, variant: str, nmap) -> None:
        storage[(seg, tile, variant)] = neural_map_bytes(nmap)
        if variant == opts.modalities[0] and len(kept) < opts.figures:
            kept[(seg, tile)] = nmap

    records: list[QueryRecord] = []
    if plan.solvers:  # the neural-map solvers
        with tqdm(total=n, desc="localize", unit="query", disable=None if progress else True) as bar:
            records.extend(evaluate(reader, mapper, plan, progress=bar.update, on_map=keep_map))
    if any(s in BASELINES for s in opts.solvers):  # SfM+SIFT: the same queries and map views, its own maps
        from .sfm_baseline import SfmConfig, evaluate_sfm

        def keep_sfm(seg: str, tile: str, solver: str, smap) -> None:
            storage[(seg, tile, solver)] = smap.storage_bytes()

        with tqdm(total=n, desc="localize (sfm-sift)", unit="query", disable=None if progress else True) as bar:
            records.extend(evaluate_sfm(reader, plan, SfmConfig(seed=opts.seed), progress=bar.update, on_map=keep_sfm))
    if not records:
        raise InputError(data, "no query could be evaluated (missing modalities for every variant)")
    # the same solver on frozen controls: a freshly initialised mapper (what training added) and the mapper as
    # pretraining started it, ImageNet backbone and the rest fresh from the run's seed (what SNAP added to it)
    for name, control in _controls(mapper, run, opts) if plan.solvers else []:
        untrained = replace(plan.solvers[0], log_temperature=run.config.init_log_temperature)
        with tqdm(total=n, desc=f"localize ({name} control)", unit="query", disable=None if progress else True) as bar:
            records.extend(
                evaluate(
                    reader,
                    control.to(device).eval(),
                    replace(plan, solvers=[untrained], variants=opts.modalities[:1]),
                    progress=bar.update,
                    mapper_name=name,
                )
            )
    by_name = group_records(records)
    summaries = {k: variant_summary(v) for k, v in by_name.items()}
    for k, v in by_name.items():
        summaries[k]["mb_per_tile"] = mb_per_tile(v, storage)
    if opts.chance_draws > 0:
        summaries["chance"] = chance_summary(reader, next(iter(by_name.values())), opts.chance_draws, opts.seed)
    first = (
        f"{plan.solvers[0].solver}-{opts.modalities[0]}" + (f"-seq{opts.sequence}" if opts.sequence > 1 else "")
        if plan.solvers
        else ""
    )
    from snapseg.infra.settings import dump

    write_outputs(out, reader, records, by_name, summaries, kept, first, opts.figures > 0, dump(opts))
    return LocalizeResult(Path(out), summaries, records)


def group_records(records: list[QueryRecord]) -> dict[str, list[QueryRecord]]:
    by_name: dict[str, list[QueryRecord]] = {}
    for r in records:
        by_name.setdefault(r.name, []).append(r)
    return by_name


def mb_per_tile(records: list[QueryRecord], storage: dict[tuple[str, str, str], int]) -> float | None:
    """Mean map storage in MB (1e6 bytes) over the distinct tiles of ``records``; ``storage`` is keyed by
    (segment, tile, modality variant) for neural maps (localize.sfm_baseline.neural_map_bytes: fp16 matching
    map + 1-bit validity; the random-init control's maps have the same size) and by (segment, tile, solver)
    for a baseline (SfmMap.storage_bytes). None when no map of them was recorded."""
    keys = {(r.segment, r.tile, r.solver if r.solver in BASELINES else r.modality) for r in records}
    sizes = [storage[k] for k in keys if k in storage]
    return round(float(np.mean(sizes)) / 1e6, 6) if sizes else None


def variant_summary(records: list[QueryRecord]) -> dict:
    a = lambda k: np.array([getattr(r, k) for r in records], np.float64)  # noqa: E731
    out = summarize(a("err_m"), a("err_deg"), a("closest_view_m"), a("closest_view_deg"), a("seconds"))
    out["slices"] = slices(
        a("err_m"),
        a("err_deg"),
        [r.platform for r in records],
        a("gap_days"),
        a("closest_view_m"),
        a("closest_view_deg"),
    )
    return out


def chance_summary(reader, records: list[QueryRecord], draws: int, seed: int) -> dict:
    """Expected recall and AUC of poses drawn uniformly on each query's tile."""
    from .evaluate import chance_errors

    tiles = {(r.segment, r.tile): reader.segment(r.segment).tile(r.tile).tile for r in records}
    c = chance_errors(records, tiles, draws, seed)
    out = summarize(c["err_m"], c["err_deg"], c["closest_view_m"], c["closest_view_deg"], c["seconds"])
    out["queries"] = len({r.query for r in records})
    return out


def records_csv(records: list[QueryRecord]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(QueryRecord.__dataclass_fields__), lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.to_row().items()})
    return buf.getvalue()


def poses_crs_csv(records: list[QueryRecord], reader) -> str:
    """Predicted and GT poses of every record in the dataset's CRS (tile frame -> local -> CRS)."""
    g = reader.georef
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(
        [
            "query",
            "solver",
            "modality",
            "mapper",
            "easting",
            "northing",
            "heading_deg",
            "gt_easting",
            "gt_northing",
            "gt_heading_deg",
        ]
    )
    for r in records:
        tile = reader.segment(r.segment).tile(r.tile).tile
        row = [r.query, r.solver, r.modality, r.mapper]
        for x, y, yaw_deg in ((r.pred_x, r.pred_y, r.pred_yaw_deg), (r.gt_x, r.gt_y, r.gt_yaw_deg)):
            e, n = g.to_crs(tile.tile_to_world(np.array([[x, y]], np.float64)))[0]
            heading = (90.0 - (yaw_deg + math.degrees(tile.yaw))) % 360.0  # CCW from east -> CW from north
            row += [f"{e:.3f}", f"{n:.3f}", f"{heading:.3f}"]
        w.writerow(row)
    return buf.getvalue()


def write_outputs(
    out: Path,
    reader,
    records: list[QueryRecord],
    by_name: dict[str, list[QueryRecord]],
    summaries: dict,
    maps: dict,
    first: str,
    figures: bool,
    settings_yaml: str,
) -> None:
    """The output folder, built whole and swapped in (see localize.cli for its files)."""
    from snapseg.infra.atomic import atomic_dir

    from . import figures as figs

    dump = lambda d: json.dumps(d, indent=2, sort_keys=True) + "\n"  # noqa: E731
    with atomic_dir(out) as tmp:
        (tmp / "localize.yaml").write_text(settings_yaml)
        (tmp / "errors.csv").write_text(records_csv(records))
        (tmp / "summary.json").write_text(dump(summaries))
        if reader.georef.crs is not None:
            (tmp / "poses_crs.csv").write_text(poses_crs_csv(records, reader))
        for k, recs in by_name.items():
            (tmp / k).mkdir()
            (tmp / k / "errors.csv").write_text(records_csv(recs))
            (tmp / k / "summary.json").write_text(dump(summaries[k]))
        if not figures:
            return
        (tmp / "figures").mkdir()
        errs = {k: (np.array([r.err_m for r in v]), np.array([r.err_deg for r in v])) for k, v in by_name.items()}
        for m, d in AUC_THRESHOLDS:
            figs.recall_figure(errs, m, d).savefig(tmp / "figures" / f"recall_{threshold_key(m, d)}.png", dpi=120)
        for (seg, tile), nmap in maps.items():
            recs = [r for r in by_name.get(first, []) if r.segment == seg and r.tile == tile][:8]
            figs.map_figure(nmap, recs, f"{seg}/{tile}: {first}, GT green, predicted red").savefig(
                tmp / "figures" / f"map_{seg}_{tile}.png", dpi=110
            )
