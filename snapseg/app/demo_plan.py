"""The demo's time plan: the work each stage does outside its training budget, counted on the city by the stages'
own selections and priced by what it takes on this machine, and each training stage's share of what is left.

A stage's fixed work is tile maps, localization queries and an overhead (start-up, validation rounds,
predictions, reports). The tiles and queries are counted by the stages' public functions
(:func:`finetune.pipeline.run_tiles`, :func:`localize.run.run_queries`) with the settings the demo runs them
with. Measured here, in about 15 s on 2 cores, by a fresh mapper of the pretraining config (:func:`time_work`):
a neural map (the mean over the first tile of a train, a val and a test segment of each tile's faster of two
builds), cold and warm (its frozen backbone units computed, or read from the frozen-prefix cache the stages
share); and localization's first query as the stage runs it (:func:`localize.run.time_query`: its tile's map
from the run's map views, the query's BEV and its solve). What those seconds cannot measure is a ratio to a map
timed here, not a time of another machine: :data:`STAGE_MAP_SHARE` and :data:`OVERHEAD_MAPS`.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from finetune.config import FinetuneConfig
from finetune.pipeline import run_tiles
from localize.config import LocalizeConfig
from localize.run import QuerySeconds, run_queries, time_query
from pretrain.config import PretrainConfig
from snapseg.data.dataset import DatasetReader
from snapseg.data.tile_inputs import ViewSelection, tile_inputs
from snapseg.model import NeuralMapper
from snapseg.model.frozen_cache import FrozenPrefixCache

from .demo_stages import Stage, finetune_settings, localize_settings, pretrain_config

# A map inside a stage, saved to the feature cache, takes this share of a timed one: the timed first tiles of the
# splits are seen by more captures than the average tile (1.2 s against 1.5 s on the project machine).
STAGE_MAP_SHARE = 0.8
# Start-up, validation rounds, predictions and reports, in cold map times (measured on the project machine, a
# 2-core AMD EPYC VM, idle, the cpu presets on the default city: 22, 9, 25 and 41 s where a map took 1.5 s). They
# are the same kernels as a map's, so they scale with it; a scratch run also overshoots its budget by its last
# end-to-end step.
OVERHEAD_MAPS = {"pretrain": 22.0 / 1.5, "localize": 9.0 / 1.5, "finetune": 25.0 / 1.5, "finetune-scratch": 41.0 / 1.5}


@dataclass(frozen=True)
class CityWork:
    """What the demo's stages map and localize on one city."""

    train_tiles: int  # labelled train tiles the heads learn from (the train fraction's share)
    val_tiles: int
    test_tiles: int
    query_tiles: int  # test tiles holding a localization query
    queries: int
    controls: int  # mapper controls localized beside the pretrained mapper (random, ImageNet-init)


def city_work(data: Path, finetune: FinetuneConfig, localize: LocalizeConfig, controls: int) -> CityWork:
    """Count the demo's work on the dataset at ``data`` (after rasterize), as the stages select it with the
    demo's ``finetune`` and ``localize`` settings."""
    reader = DatasetReader(data)
    tiles = run_tiles(reader, finetune)
    queries = run_queries(reader, localize)
    return CityWork(
        len(tiles["train"]),
        len(tiles["val"]),
        len(tiles["test"]),
        len({(q.segment, q.tile) for q in queries}),
        len(queries),
        controls,
    )


@dataclass(frozen=True)
class MapTimes:
    """Seconds of a neural map on this machine: ``cold``, its frozen backbone units computed (an image no stage
    has encoded yet), and ``warm``, read from the frozen-prefix cache (an image pretraining or localization
    already encoded with the same frozen units)."""

    cold: float
    warm: float


def time_maps(data: Path, cfg: PretrainConfig, mapper: NeuralMapper | None = None) -> MapTimes:
    """Map seconds on this machine (:class:`MapTimes`): over the first tile of a train, a val and a test segment
    (train tiles, seen by more captures, take longer), the mean of each tile's faster of two cold builds (single
    builds on a shared VM vary by half), each from an empty frozen-prefix cache, the second filling the cache its
    warm build then reads; by ``mapper`` (default: a fresh one of the pretraining config ``cfg``), after one
    warm-up build."""
    mapper = mapper or NeuralMapper.fresh(cfg.mapper, seed=0).eval()
    reader = DatasetReader(data)
    selection = ViewSelection(cfg.view_margin, cfg.min_view_overlap)
    segs = [reader.segment(i) for split in ("train", "val", "test") for i in reader.splits.get(split, [])[:1]]
    inputs = [tile_inputs(reader, g.id, g.tiles[0].id, selection, mapper.config.modalities) for g in segs]

    def build_s(x, cache: FrozenPrefixCache) -> float:
        mapper.use_frozen_cache(cache)
        t0 = time.perf_counter()
        with torch.no_grad():
            mapper.build_map(x.tile, x.views, x.aerial)
        return time.perf_counter() - t0

    build_s(inputs[0], FrozenPrefixCache())
    cold, warm = [], []
    for x in inputs:
        full = FrozenPrefixCache()
        cold.append(min(build_s(x, FrozenPrefixCache()), build_s(x, full)))  # the second fills ``full``
        warm.append(build_s(x, full))
    return MapTimes(sum(cold) / len(cold), sum(warm) / len(warm))


def time_work(data: Path, cfg: PretrainConfig, localize: LocalizeConfig) -> tuple[MapTimes, QuerySeconds]:
    """The measurements of the plan, by one fresh mapper of the pretraining config ``cfg`` (the work of a map or
    a query does not depend on the weights): :func:`time_maps`, then localization's first query with the demo's
    ``localize`` settings (:func:`localize.run.time_query`, after the maps' warm-up)."""
    mapper = NeuralMapper.fresh(cfg.mapper, seed=0).eval()
    maps = time_maps(data, cfg, mapper)
    return maps, time_query(DatasetReader(data), mapper, cfg, localize)


def fixed_seconds(work: CityWork, maps: MapTimes, query: QuerySeconds) -> dict[str, float]:
    """Expected seconds each training stage spends outside its training budget, with maps at ``maps`` (cold where no
    stage encoded the images with the same frozen units before: the random-init control's; warm where pretraining
    or localization did: the heads on the pretrained and ImageNet-init mappers, and the scratch mapper, whose frozen
    units are the ImageNet start's) and localization's maps and queries at ``query``."""
    cold, warm = STAGE_MAP_SHARE * maps.cold, STAGE_MAP_SHARE * maps.warm
    overhead = {k: v * maps.cold for k, v in OVERHEAD_MAPS.items()}
    head_maps = work.train_tiles + work.val_tiles + work.test_tiles
    # one map per query tile and mapper (the streetview and aerial variants are fused from the multi map's planes):
    # the pretrained mapper's and the random control's cold; the ImageNet-init control (a second control) reads the
    # pretrained mapper's frozen outputs, as a warm map does
    per_tile = 1 + min(work.controls, 1) + (work.controls > 1) * maps.warm / maps.cold
    # a query is solved in the three variants' maps of the pretrained mapper and in each control's multi map
    solves = work.queries * (3 + work.controls) * query.query
    return {
        "pretrain": overhead["pretrain"],
        "localize": work.query_tiles * query.map * per_tile + solves + overhead["localize"],
        "finetune-pretrained": head_maps * warm + overhead["finetune"],
        "finetune-random": head_maps * cold + overhead["finetune"],
        "finetune-imagenet": head_maps * warm + overhead["finetune"],
        # a scratch run maps its train tiles inside its training budget, val and test after it
        "finetune-scratch": (work.val_tiles + work.test_tiles) * warm + overhead["finetune-scratch"],
    }


def fixed_total(stages: list[Stage], i: int = 0) -> float:
    """Seconds ``stages[i:]`` spend outside their training budgets; a stage held to another's wall time
    (``at_least_as_long_as``) also trains that stage's fixed cost."""
    fixed = {s.name: s.fixed_s for s in stages}
    return sum(s.fixed_s + fixed.get(s.at_least_as_long_as or "", 0.0) for s in stages[i:])


def stage_minutes(stages: list[Stage], i: int, left_s: float, times: dict[str, float]) -> float:
    """Training minutes of ``stages[i]``: its share of the ``left_s`` seconds left once the fixed costs of
    ``stages[i:]`` are set aside (so a stage that ran over its plan shrinks the later ones), at least 0.5,
    and at least the wall time of the stage it is compared with (``at_least_as_long_as``, from ``times``).
    A stage held to another's wall time trains that stage's fixed cost longer, so it counts as fixed too."""
    rest = stages[i:]
    trainable = left_s - fixed_total(stages, i)
    st = rest[0]
    minutes = max(0.5, trainable * st.share / max(sum(s.share for s in rest), 1e-9) / 60)
    if st.at_least_as_long_as:
        minutes = max(minutes, times.get(st.at_least_as_long_as, 0.0) / 60)
    return minutes


def price_fixed_work(args: argparse.Namespace, out: Path, planned: list[Stage], left_s: float) -> dict:
    """Set the ``fixed_s`` of the ``planned`` stages from the city's counts and the work timed on this machine,
    drop the ImageNet-init stage when the backbones start from no weights, print the plan in one line (and one
    more when the budget cannot hold it) and return it for summary.json."""
    cfg = pretrain_config(args.pretrain_preset, args.backbone)
    weights = cfg.mapper.has_backbone_weights
    if not weights:
        planned[:] = [s for s in planned if s.name != "finetune-imagenet"]
    loc = localize_settings(args, out)
    work = city_work(out / "data", finetune_settings(args, out), loc, controls=1 + weights)
    maps, query = time_work(out / "data", cfg, loc)
    fixed = fixed_seconds(work, maps, query)
    for st in planned:
        st.fixed_s = fixed.get(st.name, st.fixed_s)
    total = fixed_total(planned)
    train_s = left_s - total
    print(
        f"plan: {total / 60:.1f} min of fixed work on this machine (a neural map {maps.cold:.2f} s, "
        f"{maps.warm:.2f} s from the frozen-prefix cache; {work.queries} localization queries, "
        f"{query.query:.2f} s each in a map of {query.map:.2f} s), {max(train_s, 0) / 60:.1f} min left for training",
        flush=True,
    )
    floors = 60 * sum(0.5 for s in planned if s.share)  # every training stage at its 0.5-minute floor
    if train_s < floors:
        need = (args.budget_minutes * 60 - left_s + total + floors) / 60
        print(
            f"plan: the {args.budget_minutes:g}-minute budget is too small for this city here: "
            f"expect about {need:.0f} min (`--minutes {need:.0f}` plans for it; --max-queries fewer queries)",
            flush=True,
        )
    return {
        "map_seconds": round(maps.cold, 3),
        "cached_map_seconds": round(maps.warm, 3),
        "localize_map_seconds": round(query.map, 3),
        "query_seconds": round(query.query, 3),
        "work": asdict(work),
        "fixed_seconds": {k: round(v, 1) for k, v in fixed.items()},
    }
