"""The files of a stitched map (`snapseg map`): DIR/map.safetensors, DIR/map.json, DIR/preview.png.

``features`` float16 (C, rows, cols), 0 where invalid, and ``valid`` bool (rows, cols) in map.safetensors;
map.json is :func:`map_meta`; preview.png is the PCA to RGB of the valid cells, north up.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from snapseg.data.images import write_image
from snapseg.geo.georef import Georef
from snapseg.infra.atomic import read_json
from snapseg.infra.errors import InputError
from snapseg.model.map_colors import pca_rgb

from .grid import Stitched, WorldGrid

FORMAT, VERSION = "snapseg.stitched_map", 1
MAP_FILE, META_FILE, PREVIEW_FILE = "map.safetensors", "map.json", "preview.png"
SETTINGS_FILE = "map.yaml"  # written by `snapseg map` (localize.stitch.cli): the resolved MapConfig


def map_meta(
    grid: WorldGrid,
    georef: Georef,
    channels: int,
    modality: str,
    tiles: list[dict],
    mapper: dict,
    valid_cells: int,
    dataset: str = "",
    split: str | None = None,
) -> dict:
    """The map.json object. ``origin_local``: (x, y) of the grid's top-left corner in local metres;
    ``origin_crs``: the same point in the dataset's CRS (local + the dataset origin); ``crs``: the dataset's CRS
    (None: an unreferenced local frame)."""
    origin_crs = georef.to_crs(np.array([[grid.x0, grid.y0]], np.float64))[0]
    return {
        "format": FORMAT,
        "version": VERSION,
        "origin_local": [grid.x0, grid.y0],
        "origin_crs": [float(origin_crs[0]), float(origin_crs[1])],
        "crs": georef.crs,
        "dataset_origin": [float(v) for v in georef.origin],
        "cell": grid.cell,
        "shape": [grid.rows, grid.cols],
        "channels": channels,
        "layout": "north-up: row i covers y in (y0-(i+1)*cell, y0-i*cell], column j covers x in "
        "[x0+j*cell, x0+(j+1)*cell), (x0, y0) = origin_local",
        "resampling": {
            "features": "bilinear over the valid neighbours",
            "valid": "nearest cell",
            "stitching": "cell-wise max over the valid tiles",
        },
        "modality": modality,
        "dataset": dataset,
        "split": split,
        "valid_cells": int(valid_cells),
        "tiles": tiles,
        "mapper": mapper,
    }


def save_stitched(out: Path, st: Stitched, preview: bool = True) -> None:
    """Write map.safetensors, map.json (``st.meta``) and preview.png into the folder ``out`` (which exists)."""
    out = Path(out)
    save_file(
        {"features": st.features.to(torch.float16).contiguous(), "valid": st.valid.contiguous()},
        str(out / MAP_FILE),
        metadata={"format": FORMAT, "version": str(VERSION)},
    )
    (out / META_FILE).write_text(json.dumps(st.meta, indent=2, sort_keys=True) + "\n")
    if preview:
        rgb = pca_rgb([(st.features.numpy(), st.valid.numpy())], (2, 98))[0]
        write_image(out / PREVIEW_FILE, (rgb * 255).round().astype(np.uint8))


def load_stitched(folder: str | Path) -> Stitched:
    """Read a `snapseg map` folder (InputError naming the file on a problem); features come back float32."""
    folder = Path(folder)
    meta_path, map_path = folder / META_FILE, folder / MAP_FILE
    if not meta_path.is_file():
        raise InputError(meta_path, "no stitched map here (expected the map.json of `snapseg map`)")
    meta = read_json(meta_path)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise InputError(meta_path, f"not a stitched map (expected format {FORMAT!r})")
    if meta.get("version") != VERSION:
        raise InputError(meta_path, f"unknown version {meta.get('version')!r}; this snapseg reads version {VERSION}")
    try:
        (x0, y0), cell, (rows, cols) = meta["origin_local"], float(meta["cell"]), meta["shape"]
        grid = WorldGrid(float(x0), float(y0), cell, int(rows), int(cols))
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(meta_path, f"bad grid fields (origin_local, cell, shape): {e}") from None
    if not map_path.is_file():
        raise InputError(map_path, "stitched map file does not exist")
    try:
        arrays = load_file(str(map_path))
    except (SafetensorError, OSError) as e:
        raise InputError(map_path, f"unreadable safetensors file: {e}") from None
    f, v = arrays.get("features"), arrays.get("valid")
    if (
        f is None
        or v is None
        or f.ndim != 3
        or tuple(f.shape[1:]) != grid.shape
        or tuple(v.shape) != grid.shape
        or v.dtype != torch.bool
    ):
        raise InputError(
            map_path, f"expected features (C, {rows}, {cols}) and bool valid ({rows}, {cols}) as map.json says"
        )
    return Stitched(f.float(), v, grid, meta, folder)
