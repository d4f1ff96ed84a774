"""The demo's fixed costs on this machine: the work each stage does outside its training budget, counted on the
city and priced by neural maps timed here.

A stage's fixed work is tile maps, localization solves and an overhead (start-up, validation rounds,
predictions, reports). The maps are counted from the city's splits. The mean time of the map of a train, a
val and a test tile, built by a fresh mapper of the pretraining preset's config, cold and warm (its frozen
backbone units computed, or read from the frozen-prefix cache that the stages share), prices a map on this machine;
the solves and overheads, measured on the project machine, are scaled by its ratio to the same mean there.
Localization builds three modality variants per tile for the pretrained mapper and one multi-modal map per
control, each from fewer views.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch

from finetune.datamodule import select_fraction
from finetune.features import tile_key
from localize.evaluate import select_queries
from pretrain.config import PretrainConfig
from snapseg.data.dataset import DatasetReader
from snapseg.data.tile_inputs import ViewSelection, tile_inputs
from snapseg.model import NeuralMapper
from snapseg.model.frozen_cache import FrozenPrefixCache

# measured on the project machine (2-core AMD EPYC VM, idle), the cpu presets on the default city, 2026-12-20
REF_MAP_S = 1.5  # :func:`time_maps` (bench/bench_lifting.py --data: median 1.51 s, range 1.40-1.54 s)
STAGE_MAP_SHARE = 0.8  # a map inside a stage, saved to the feature cache: 1.2 s there, the timed tiles are heavier
REF_SOLVE_S = 0.39  # one RANSAC localization (5k poses, coarse-to-fine) of one query in one map
# start-up, validation, predictions, reports; a scratch run also overshoots its budget by its last end-to-end step
REF_OVERHEAD_S = {"pretrain": 22.0, "localize": 9.0, "finetune": 25.0, "finetune-scratch": 41.0}
# a localization map is built from the run's map_views (6 at the cpu preset): 0.7 of a map from all ~10 views
LOCALIZE_MAP_SHARE = 0.7


@dataclass(frozen=True)
class CityWork:
    """What the demo's stages map and localize on one city."""

    train_tiles: int  # labelled train tiles the heads learn from (the train fraction's share)
    val_tiles: int
    test_tiles: int
    query_tiles: int  # test tiles holding a localization query
    queries: int
    controls: int  # mapper controls localized beside the pretrained mapper (random, ImageNet-init)


def city_work(data: Path, train_fraction: float, max_queries: int | None, controls: int) -> CityWork:
    """Count the demo's work on the dataset at ``data`` (after synth)."""
    reader = DatasetReader(data)
    tiles = {s: [tile_key(g.id, t.id) for g in reader.segments(s) for t in g.tiles] for s in ("train", "val", "test")}
    queries = select_queries(reader, "test", max_queries)
    return CityWork(
        len(select_fraction(tiles["train"], train_fraction)),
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


def time_maps(data: Path, cfg: PretrainConfig) -> MapTimes:
    """Map seconds on this machine (:class:`MapTimes`): over the first tile of a train, a val and a test segment
    (train tiles, seen by more captures, take longer), the mean of each tile's faster of two builds (single
    builds on a shared VM vary by half), by a fresh mapper of the pretraining config ``cfg``, after one warm-up
    build; cold builds each start from an empty frozen-prefix cache, warm ones from a full one."""
    mapper = NeuralMapper.fresh(cfg.mapper, seed=0).eval()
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
    cold = [min(build_s(x, FrozenPrefixCache()), build_s(x, FrozenPrefixCache())) for x in inputs]
    full = FrozenPrefixCache()
    warm = [min(build_s(x, full), build_s(x, full)) for x in inputs]
    return MapTimes(sum(cold) / len(cold), sum(warm) / len(warm))


def fixed_seconds(work: CityWork, maps: MapTimes) -> dict[str, float]:
    """Expected seconds each training stage spends outside its training budget, with maps at ``maps``: cold
    where no stage encoded the images with the same frozen units before (localization's maps, the random-init
    control), warm where pretraining or localization did (the heads on the pretrained and ImageNet-init mappers,
    and the scratch mapper, whose frozen units are the ImageNet start's)."""
    k = maps.cold / REF_MAP_S
    cold, warm = STAGE_MAP_SHARE * maps.cold, STAGE_MAP_SHARE * maps.warm
    head_maps = work.train_tiles + work.val_tiles + work.test_tiles
    # one map per query tile and mapper: the streetview and aerial variants are fused from the multi map's planes;
    # the ImageNet-init control (a second control) reads the pretrained mapper's frozen outputs
    localize_maps = (
        work.query_tiles * LOCALIZE_MAP_SHARE * (cold * (1 + min(work.controls, 1)) + warm * (work.controls > 1))
    )
    return {
        "pretrain": REF_OVERHEAD_S["pretrain"] * k,
        "localize": localize_maps
        + work.queries * (3 + work.controls) * REF_SOLVE_S * k
        + REF_OVERHEAD_S["localize"] * k,
        "finetune-pretrained": head_maps * warm + REF_OVERHEAD_S["finetune"] * k,
        "finetune-random": head_maps * cold + REF_OVERHEAD_S["finetune"] * k,
        "finetune-imagenet": head_maps * warm + REF_OVERHEAD_S["finetune"] * k,
        # a scratch run maps its train tiles inside its training budget, val and test after it
        "finetune-scratch": (work.val_tiles + work.test_tiles) * warm + REF_OVERHEAD_S["finetune-scratch"] * k,
    }
