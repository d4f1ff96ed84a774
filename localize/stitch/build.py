"""`snapseg map`: every tile map of a split's segments built with localization's view selection and stitched
(localize.stitch.grid) into one north-up grid with its map.json content (localize.stitch.files.map_meta)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm.auto import tqdm

from snapseg.data.outputs import DatasetFolder
from snapseg.infra.digests import module_digest
from snapseg.infra.errors import InputError

from ..evaluate import VARIANTS, EvalPlan, TileMaps, tile_maps
from .files import map_meta
from .grid import Stitched, Stitcher, WorldGrid


@dataclass
class MapConfig:
    """Settings of `snapseg map` (None: the pretraining run's value)."""

    split: str = "test"  # the split whose segments' tiles are mapped
    segments: list[str] = field(default_factory=list)  # only these segments of the split (empty: all of them)
    modality: str = "multi"  # map variant: multi (views + aerial), streetview or aerial
    cell: float | None = None  # grid cell, metres (None: the tiles' cell; tile maps are resampled onto it)
    map_views: int | None = None  # map views per tile (None: the run's, as localize)
    view_margin: float | None = None  # metres around a tile where map views may stand (None: the run's)
    max_gigabytes: float = 4.0  # refuse a grid whose float32 features would take more memory than this
    preview: bool = True  # write preview.png (PCA to RGB)
    accelerator: str = "auto"  # auto (a GPU when there is one), cpu, gpu or a torch device such as cuda:1

    def __post_init__(self):
        if self.modality not in VARIANTS:
            raise ValueError(f"modality must be one of {','.join(VARIANTS)}, not {self.modality!r}")
        if self.cell is not None and not (self.cell > 0 and math.isfinite(self.cell)):
            raise ValueError("cell must be a positive number of metres")
        if not self.max_gigabytes > 0:
            raise ValueError("max_gigabytes must be positive")


def mapper_digest(mapper) -> str:
    """sha256 over the mapper's weights (as finetune's feature cache keys them)."""
    return module_digest(mapper)


def map_tiles(reader, opts: MapConfig) -> list[tuple[str, str]]:
    """(segment, tile id) of every tile of the chosen segments of ``opts.split``; InputError when there is none."""
    if opts.split not in reader.splits:
        raise InputError(
            DatasetFolder(Path(reader.root)).index, f"no split {opts.split!r} (has {sorted(reader.splits)})"
        )
    ids = reader.splits[opts.split]
    unknown = [s for s in opts.segments if s not in ids]
    if unknown:
        raise InputError("--segments", f"not segments of the {opts.split!r} split: {', '.join(unknown)}")
    segs = [reader.segment(s) for s in (opts.segments or ids)]
    pairs = [(s.id, t.id) for s in segs for t in s.tiles]
    if not pairs:
        raise InputError(DatasetFolder(Path(reader.root)).index, f"the {opts.split!r} split has no tiles")
    return pairs


def map_grid(reader, pairs: list[tuple[str, str]], opts: MapConfig, channels: int) -> WorldGrid:
    """The grid covering the tiles at ``opts.cell`` (default: their common cell); InputError when its float32
    features would exceed ``opts.max_gigabytes``."""
    cells = {reader.segment(s).tile(t).tile.cell for s, t in pairs}
    if opts.cell is None and len(cells) > 1:
        raise InputError("--cell", f"the tiles have different cells {sorted(cells)}: choose the grid's with --cell")
    cell = opts.cell if opts.cell is not None else cells.pop()
    grid = WorldGrid.covering([reader.segment(s).tile(t).tile for s, t in pairs], cell)
    gb = channels * grid.rows * grid.cols * 4 / 2**30
    if gb > opts.max_gigabytes:
        raise InputError(
            "--segments",
            f"the grid over these tiles is {grid.rows} x {grid.cols} cells at {cell:g} m "
            f"({gb:.1f} GB of float32 features > max_gigabytes {opts.max_gigabytes:g}): "
            f"map fewer segments (--segments) or a coarser --cell",
        )
    return grid


def tile_entry(seg_id: str, tile_id: str, tm: TileMaps, modality: str) -> dict:
    """map.json's record of one stitched tile: its rectangle, map views, valid cells and build seconds."""
    nm, sec = tm.maps[modality]
    t = nm.tile
    return {
        "segment": seg_id,
        "tile": tile_id,
        "center": [t.cx, t.cy],
        "yaw": t.yaw,
        "length": t.length,
        "width": t.width,
        "cell": t.cell,
        "views": int(tm.inputs.view_poses.shape[0]),
        "valid_cells": int(nm.valid.sum()),
        "seconds": round(sec, 3),
    }


def build_stitched(
    reader,
    mapper,
    opts: MapConfig,
    map_views: int = 20,
    view_margin: float = 16.0,
    min_view_overlap: float = 0.0,
    progress: bool = False,
) -> Stitched:
    """Build every tile map of the chosen segments with localization's view selection
    (:func:`localize.evaluate.tile_maps`; ``map_views``, ``view_margin``, ``min_view_overlap`` as its EvalPlan,
    where ``opts`` leaves them None) and stitch them; ``meta`` is filled in."""
    pairs = map_tiles(reader, opts)
    c = mapper.config.feature_dim
    grid = map_grid(reader, pairs, opts, c)
    plan = EvalPlan(
        variants=[opts.modality],
        split=opts.split,
        map_views=opts.map_views if opts.map_views is not None else map_views,
        view_margin=opts.view_margin if opts.view_margin is not None else view_margin,
        min_view_overlap=min_view_overlap,
    )
    device = next(iter(mapper.parameters()), torch.zeros(0)).device
    stitcher, used = Stitcher(grid, c), []
    t0 = time.perf_counter()
    for seg_id, tile_id in tqdm(pairs, desc="map", unit="tile", disable=None if progress else True):
        tm = tile_maps(reader, mapper, plan, seg_id, tile_id, device)
        if opts.modality not in tm.maps:
            continue  # the segment lacks an input of the variant
        nm = tm.maps[opts.modality][0]
        stitcher.add(nm.features, nm.valid, nm.tile)
        used.append(tile_entry(seg_id, tile_id, tm, opts.modality))
    if not used:
        raise InputError(Path(reader.root), f"no tile of the chosen segments has the inputs of {opts.modality!r}")
    st = stitcher.result()
    info = {
        "digest": mapper_digest(mapper),
        "config": mapper.config.to_dict(),
        "map_views": plan.map_views,
        "view_margin": plan.view_margin,
        "min_view_overlap": plan.min_view_overlap,
    }
    st.meta = map_meta(
        grid, reader.georef, c, opts.modality, used, info, int(st.valid.sum()), getattr(reader, "name", ""), opts.split
    )
    st.meta["seconds"] = round(time.perf_counter() - t0, 2)
    return st
