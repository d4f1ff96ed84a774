"""One localization evaluation, as named steps: settings, the run's training settings, evaluation, the
random-init and chance controls, summaries (localize.summaries), and the output folder (localize.report; see
localize.cli for its files).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from tqdm.auto import tqdm

from pretrain.config import PretrainConfig
from snapseg.data.dataset import DatasetReader, Query
from snapseg.data.outputs import DatasetFolder, LocalizeRun, PretrainRun
from snapseg.infra.atomic import read_json
from snapseg.infra.errors import InputError
from snapseg.infra.progress import log
from snapseg.infra.settings import dump
from snapseg.model import NeuralMapper
from snapseg.model.frozen_cache import FrozenPrefixCache

from .config import LocalizeConfig
from .evaluate import BASELINES, VARIANTS, EvalPlan, evaluate, query_bev, query_truth, select_queries, solve, tile_maps
from .records import QueryRecord
from .report import write_outputs
from .sfm.baseline import evaluate_sfm
from .sfm.colmap import SfmConfig
from .solvers import SOLVERS, SolverConfig
from .stitch.localize import stitched_localization
from .summaries import chance_summary, group_records, mb_per_tile, neural_map_bytes, variant_summary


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
    if opts.stitched is not None:  # tile maps cropped from a stitched map (localize.stitch.localize)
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


def run_queries(reader: DatasetReader, opts: LocalizeConfig) -> list[Query]:
    """The queries :func:`localize` with ``opts`` evaluates (a stitched map's segments aside): an evenly spread
    ``opts.max_queries`` of its split's (:func:`choose_split`), sorted by tile."""
    return select_queries(reader, choose_split(reader, opts.split), opts.max_queries)


@dataclass(frozen=True)
class QuerySeconds:
    """Seconds :func:`localize` spends on one query, measured by :func:`time_query`."""

    map: float  # its tile's map, built once for the variants from their inputs (the run's map views, aerial)
    query: float  # the query's BEV and one solve by the first solver in the first variant's map


def time_query(
    reader: DatasetReader, mapper, run_config: PretrainConfig, opts: LocalizeConfig, tries: int = 2
) -> QuerySeconds:
    """:class:`QuerySeconds` of the first query :func:`localize` with ``opts`` evaluates, with ``mapper`` and the
    settings of a pretraining run of ``run_config``, for pricing a run before it starts (the work does not depend on
    the weights: a fresh mapper prices a trained one): its tile's map, built once, and the faster of ``tries``
    builds of its BEV and solves. Every build starts from an empty frozen-prefix cache (``mapper``'s is replaced),
    as localization meets images that no stage encoded; no neural-map solver: zeros."""
    run = RunSettings(run_config, run_config.init_log_temperature, "the plan")
    plan = eval_plan(replace(opts, split=choose_split(reader, opts.split)), run)
    queries = select_queries(reader, plan.split, 1)
    if not plan.solvers or not queries:
        return QuerySeconds(0.0, 0.0)
    q, device = queries[0], next(iter(mapper.parameters()), torch.zeros(0)).device  # where the mapper is
    mapper.use_frozen_cache(FrozenPrefixCache())
    maps = tile_maps(reader, mapper, plan, q.segment, q.tile, device, queries=[q])
    if not maps.maps:  # the segment lacks the inputs of every variant
        return QuerySeconds(0.0, 0.0)
    nm, map_s = maps.maps.get(opts.modalities[0], next(iter(maps.maps.values())))
    qv, gt, _ = query_truth(q, maps.inputs)
    query_s = math.inf
    for _ in range(tries):
        mapper.use_frozen_cache(FrozenPrefixCache())
        qb, bev_s = query_bev(mapper, qv, device)
        query_s = min(query_s, bev_s + solve(qb, nm, plan.solvers[0], 0, gt)["solver_seconds"])
    return QuerySeconds(map_s, query_s)
