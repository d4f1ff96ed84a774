"""The demo's fixed costs on this machine: the work each stage does outside its training budget, counted on the
city and priced by one neural map timed here.

A stage's fixed work is tile maps, localization solves and an overhead (start-up, validation rounds,
predictions, reports). The maps are counted from the city's splits; one map of a test tile, built by a fresh
mapper of the pretraining preset's config, prices a map on this machine, and the solves and overheads,
measured on the project machine, are scaled by the same ratio. Localization builds three modality variants per
tile for the pretrained mapper and one multi-modal map per control: measured, a streetview-only map costs 0.85
and an aerial-only one 0.15 of a multi-modal map.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from finetune.datamodule import select_fraction
from localize.evaluate import select_queries
from pretrain.config import PretrainConfig
from snapseg.data.dataset import DatasetReader
from snapseg.data.tile_inputs import ViewSelection, tile_inputs
from snapseg.model import NeuralMapper

# project machine (2-core AMD EPYC, idle), the cpu preset's mapper on the default city, code of 2026-12-20
REF_MAP_S = 1.6  # one multi-modal tile map at the tile's cell
REF_SOLVE_S = 0.45  # one RANSAC localization (5k poses, coarse-to-fine) of one query in one map
REF_OVERHEAD_S = {"pretrain": 45.0, "localize": 10.0, "finetune": 25.0}
LOCALIZE_VARIANT_MAPS = 1.0 + 0.85 + 0.15  # multi + streetview + aerial, in multi-modal maps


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
    tiles = {s: [f"{g.id}__{t.id}" for g in reader.segments(s) for t in g.tiles] for s in ("train", "val", "test")}
    queries = select_queries(reader, "test", max_queries)
    return CityWork(
        len(select_fraction(tiles["train"], train_fraction)),
        len(tiles["val"]),
        len(tiles["test"]),
        len({(q.segment, q.tile) for q in queries}),
        len(queries),
        controls,
    )


def time_one_map(data: Path, pretrain_preset: str, mapper_overrides: dict) -> float:
    """Seconds of one neural map of the first test tile, built (twice, the faster counts: the first pays for
    warm-up) by a fresh mapper of the pretraining preset's config with ``mapper_overrides``."""
    cfg = PretrainConfig.preset(pretrain_preset)
    mapper = NeuralMapper.fresh(replace(cfg.mapper, **mapper_overrides), seed=0).eval()
    reader = DatasetReader(data)
    seg = next(iter(reader.segments("test") or reader.segments("train")))
    selection = ViewSelection(cfg.view_margin, cfg.min_view_overlap)
    inputs = tile_inputs(reader, seg.id, seg.tiles[0].id, selection, mapper.config.modalities)
    best = float("inf")
    for _ in range(2):
        t0 = time.perf_counter()
        with torch.no_grad():
            mapper.build_map(inputs.tile, inputs.views, inputs.aerial)
        best = min(best, time.perf_counter() - t0)
    return best


def fixed_seconds(work: CityWork, map_s: float) -> dict[str, float]:
    """Expected seconds each training stage spends outside its training budget, with maps at ``map_s``."""
    k = map_s / REF_MAP_S
    head_maps = work.train_tiles + work.val_tiles + work.test_tiles
    localize_maps = work.query_tiles * (LOCALIZE_VARIANT_MAPS + work.controls)
    return {
        "pretrain": REF_OVERHEAD_S["pretrain"] * k,
        "localize": localize_maps * map_s + work.queries * (3 + work.controls) * REF_SOLVE_S * k
        + REF_OVERHEAD_S["localize"] * k,
        "finetune-pretrained": head_maps * map_s + REF_OVERHEAD_S["finetune"] * k,
        "finetune-random": head_maps * map_s + REF_OVERHEAD_S["finetune"] * k,
        "finetune-imagenet": head_maps * map_s + REF_OVERHEAD_S["finetune"] * k,
        # a scratch run maps its train tiles inside its training budget, val and test after it
        "finetune-scratch": (work.val_tiles + work.test_tiles) * map_s + REF_OVERHEAD_S["finetune"] * k,
    }
