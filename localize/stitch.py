"""Large-area neural maps: tile maps stitched by cell-wise max into one north-up grid, and crops back to tiles.

The SNAP appendix builds large maps by "stitching" smaller neural maps via cell-wise max pooling, as the
aerial and ground-level maps are fused. Here every tile of the chosen segments gets its map
(``NeuralMapper.build_map`` with the map views localization picks: :func:`localize.evaluate.tile_maps`), each
(rotated) tile map is resampled onto a north-up grid in the dataset's local frame, and the grid takes the max
over the tiles valid at a cell.

**Grid** (:class:`WorldGrid`): top-left corner (x0, y0) in local metres, ``cell``, (rows, cols); row i covers
y in (y0 - (i+1) cell, y0 - i cell], column j covers x in [x0 + j cell, x0 + (j+1) cell) (the orthophoto
convention of snapseg.data.dataset.Aerial). The corner sits on a multiple of the cell, so tiles whose edges do are
on the grid.

**Resampling** (:func:`sample_cells`, both directions): a target cell reads the source map at its centre.
Validity is *nearest*: the source cell containing the centre (outside the source grid: invalid). Features are
*bilinear over the valid neighbours*: the four grid_sample(align_corners=False, border) corner weights, each
times its corner's validity, renormalised, so an invalid cell's zeros never bleed into a valid one (on a
fully valid map it is plain bilinear). A centre within 1e-6 cell of a source cell centre reads that cell
exactly, so axis-aligned tiles on the grid (yaw a multiple of 90 deg) stitch and crop without interpolation.

**Files** (:func:`save_stitched`): DIR/map.safetensors (``features`` float16 (C, rows, cols), 0 where
invalid; ``valid`` bool (rows, cols)), DIR/map.json (see :func:`map_meta`), DIR/preview.png (PCA to RGB of
the valid cells, north up).

**Localization** against a stitched map: :func:`crop_tile` resamples a tile-frame map from the grid (the
inverse resampling); :class:`StitchedMapper` wraps a mapper so that its ``build_map`` crops instead of
building, and the existing solvers run unchanged (``snapseg localize --stitched DIR``).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from snapseg.geo.georef import Georef
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError
from snapseg.model import NeuralMap

FORMAT, VERSION = "snapseg.stitched_map", 1
MAP_FILE, META_FILE, PREVIEW_FILE = "map.safetensors", "map.json", "preview.png"
MODALITY_VARIANTS = ("multi", "streetview", "aerial")  # localize.evaluate.VARIANTS (not imported: Lightning)
SNAP_TOL = 1e-6  # cells: a sampling position this close to a source cell centre reads that cell exactly


@dataclass(frozen=True)
class WorldGrid:
    """A north-up grid in the local frame (see the module docstring for the cell layout)."""

    x0: float  # local x of the left edge, metres
    y0: float  # local y of the top edge, metres
    cell: float
    rows: int
    cols: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.rows, self.cols

    @classmethod
    def covering(cls, tiles: list[Tile], cell: float) -> WorldGrid:
        """The smallest grid with its corner on a multiple of ``cell`` that holds every tile's rectangle."""
        if not tiles:
            raise ValueError("a stitched grid needs at least one tile")
        if not (cell > 0 and math.isfinite(cell)):
            raise ValueError("the grid cell must be positive")
        corners = np.concatenate(
            [
                t.tile_to_world(
                    np.array(
                        [
                            [-t.length / 2, -t.width / 2],
                            [t.length / 2, -t.width / 2],
                            [t.length / 2, t.width / 2],
                            [-t.length / 2, t.width / 2],
                        ],
                        np.float64,
                    )
                )
                for t in tiles
            ]
        )
        lo, hi = corners.min(0), corners.max(0)
        i0, j1 = math.floor(lo[0] / cell + 1e-9), math.ceil(hi[1] / cell - 1e-9)
        i1, j0 = math.ceil(hi[0] / cell - 1e-9), math.floor(lo[1] / cell + 1e-9)
        return cls(i0 * cell, j1 * cell, float(cell), max(1, j1 - j0), max(1, i1 - i0))

    def world_to_grid(self, xy: np.ndarray) -> np.ndarray:
        """Local xy (..., 2) -> continuous (u=col, v=row) grid coordinates, cell centres at half-integers."""
        xy = np.asarray(xy, np.float64)
        return np.stack([(xy[..., 0] - self.x0) / self.cell, (self.y0 - xy[..., 1]) / self.cell], -1)

    def cell_centers(self, rows: slice = slice(None), cols: slice = slice(None)) -> np.ndarray:
        """(r, c, 2) local xy (float64) of the cell centres of the window ``rows`` x ``cols``."""
        r = np.arange(self.rows, dtype=np.float64)[rows]
        c = np.arange(self.cols, dtype=np.float64)[cols]
        cc, rr = np.meshgrid(c, r)
        return np.stack([self.x0 + (cc + 0.5) * self.cell, self.y0 - (rr + 0.5) * self.cell], -1)

    def window(self, tile: Tile) -> tuple[slice, slice]:
        """Rows and columns of the cells whose centres may fall inside ``tile`` (its bounding box)."""
        g = WorldGrid.covering([tile], self.cell)
        r0, c0 = round((self.y0 - g.y0) / self.cell), round((g.x0 - self.x0) / self.cell)
        return (
            slice(max(0, r0), max(0, min(self.rows, r0 + g.rows))),
            slice(max(0, c0), max(0, min(self.cols, c0 + g.cols))),
        )

    def to_dict(self) -> dict:
        return {"x0": self.x0, "y0": self.y0, "cell": self.cell, "rows": self.rows, "cols": self.cols}


def sample_cells(features: Tensor, valid: Tensor, uv: np.ndarray | Tensor) -> tuple[Tensor, Tensor]:
    """Read a (C, h, w) map with (h, w) validity at continuous grid coordinates uv (..., 2) (u=col, v=row,
    cell centres at half-integers) -> features (C, ...) (0 where invalid) and validity (...): nearest-cell
    validity, bilinear features over the valid neighbours (see the module docstring)."""
    c, h, w = features.shape
    dev = features.device
    uv = torch.as_tensor(uv, dtype=torch.float64, device=dev)
    shape = uv.shape[:-1]
    uv = uv.reshape(-1, 2)
    centre = torch.floor(uv) + 0.5
    uv = torch.where((uv - centre).abs() < SNAP_TOL, centre, uv)
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    col, row = torch.floor(u).clamp(0, w - 1).long(), torch.floor(v).clamp(0, h - 1).long()
    ok = inside & valid[row, col]
    x, y = u - 0.5, v - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    ax, ay = (x - x0).float(), (y - y0).float()
    x0, y0 = x0.long(), y0.long()
    flat = features.reshape(c, h * w).float()
    vflat = valid.reshape(h * w)
    num = torch.zeros(c, uv.shape[0], dtype=torch.float32, device=dev)
    den = torch.zeros(uv.shape[0], dtype=torch.float32, device=dev)
    for dy, wy in ((0, 1 - ay), (1, ay)):
        yi = (y0 + dy).clamp(0, h - 1)
        for dx, wx in ((0, 1 - ax), (1, ax)):
            xi = (x0 + dx).clamp(0, w - 1)
            idx = yi * w + xi
            wt = wy * wx * vflat[idx]
            num += wt * flat[:, idx]
            den += wt
    out = torch.where(ok, num / den.clamp_min(1e-12), torch.zeros_like(num))
    return out.reshape(c, *shape), ok.reshape(shape)


def tile_uv(tile: Tile, xy: np.ndarray) -> np.ndarray:
    """Local xy (..., 2) -> the tile's continuous grid coordinates (u=col, v=row)."""
    return tile.tile_to_grid(tile.world_to_tile(np.asarray(xy, np.float64)))


@dataclass
class Stitched:
    """A stitched map: features (C, rows, cols) float32 (0 where invalid), valid (rows, cols), its grid, and the
    map.json content (meta; empty until saved or loaded)."""

    features: Tensor
    valid: Tensor
    grid: WorldGrid
    meta: dict = field(default_factory=dict)
    folder: Path | None = None  # where it was loaded from


class Stitcher:
    """Cell-wise max of tile maps on ``grid``, one tile at a time (only the grid is held): ``add`` resamples a
    tile map onto the grid, ``result`` gives the stitched map (0 and invalid where no tile is valid)."""

    def __init__(self, grid: WorldGrid, channels: int):
        self.grid = grid
        self.acc = torch.full((channels, grid.rows, grid.cols), -math.inf, dtype=torch.float32)
        self.valid = torch.zeros(grid.rows, grid.cols, dtype=torch.bool)

    def add(self, features: Tensor, valid: Tensor, tile: Tile) -> None:
        if features.shape[0] != self.acc.shape[0]:
            raise ValueError(f"a tile map has {features.shape[0]} channels, the stitched map {self.acc.shape[0]}")
        rs, cs = self.grid.window(tile)
        if rs.start >= rs.stop or cs.start >= cs.stop:
            return
        f, v = sample_cells(features.detach().float().cpu(), valid.cpu(), tile_uv(tile, self.grid.cell_centers(rs, cs)))
        sub = self.acc[:, rs, cs]
        self.acc[:, rs, cs] = torch.where(v[None], torch.maximum(sub, f), sub)
        self.valid[rs, cs] |= v

    def result(self) -> Stitched:
        return Stitched(self.acc.masked_fill(~self.valid[None], 0.0), self.valid.clone(), self.grid)


def stitch(maps: list[NeuralMap], grid: WorldGrid | None = None) -> Stitched:
    """Resample every tile map onto ``grid`` (default: the grid covering them at the first tile's cell) and take
    the cell-wise max over the tiles valid at each cell; 0 and invalid where none is."""
    if not maps:
        raise ValueError("nothing to stitch")
    grid = grid or WorldGrid.covering([m.tile for m in maps], maps[0].tile.cell)
    s = Stitcher(grid, maps[0].features.shape[0])
    for m in maps:
        s.add(m.features, m.valid, m.tile)
    return s.result()


def crop_tile(st: Stitched, tile: Tile) -> tuple[Tensor, Tensor]:
    """The tile-frame map of ``tile`` read from the stitched grid (the inverse resampling): features
    (C, rows, cols) and validity (rows, cols); cells off the grid are invalid."""
    uv = st.grid.world_to_grid(tile.cell_centers("world", np.float64))
    return sample_cells(st.features, st.valid, uv)


# --------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------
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
    from safetensors.torch import save_file

    out = Path(out)
    save_file(
        {"features": st.features.to(torch.float16).contiguous(), "valid": st.valid.contiguous()},
        str(out / MAP_FILE),
        metadata={"format": FORMAT, "version": str(VERSION)},
    )
    (out / META_FILE).write_text(json.dumps(st.meta, indent=2, sort_keys=True) + "\n")
    if preview:
        from snapseg.data.images import write_image

        from .figures import pca_rgb

        rgb = pca_rgb(st.features.numpy(), st.valid.numpy())
        write_image(out / PREVIEW_FILE, (rgb * 255).round().astype(np.uint8))


def load_stitched(folder: str | Path) -> Stitched:
    """Read a `snapseg map` folder (InputError naming the file on a problem); features come back float32."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from snapseg.infra.atomic import read_json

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


# --------------------------------------------------------------------------------------------
# building from a dataset, and localizing against the result
# --------------------------------------------------------------------------------------------
@dataclass
class MapOptions:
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
        if self.modality not in MODALITY_VARIANTS:
            raise ValueError(f"modality must be one of {','.join(MODALITY_VARIANTS)}, not {self.modality!r}")
        if self.cell is not None and not (self.cell > 0 and math.isfinite(self.cell)):
            raise ValueError("cell must be a positive number of metres")
        if not self.max_gigabytes > 0:
            raise ValueError("max_gigabytes must be positive")


def mapper_digest(mapper) -> str:
    """sha256 over the mapper's weights (as finetune's feature cache keys them)."""
    from snapseg.infra.digests import module_digest

    return module_digest(mapper)


def build_stitched(
    reader,
    mapper,
    opts: MapOptions,
    map_views: int = 20,
    view_margin: float = 16.0,
    min_view_overlap: float = 0.0,
    progress: bool = False,
) -> Stitched:
    """Build every tile map of the chosen segments with localization's view selection
    (:func:`localize.evaluate.tile_maps`; ``map_views``, ``view_margin``, ``min_view_overlap`` as its EvalPlan,
    where ``opts`` leaves them None) and stitch them; ``meta`` is filled in."""
    from tqdm.auto import tqdm

    from .evaluate import EvalPlan, tile_maps

    if opts.split not in reader.splits:
        raise InputError(Path(reader.root) / "dataset.json", f"no split {opts.split!r} (has {sorted(reader.splits)})")
    ids = reader.splits[opts.split]
    unknown = [s for s in opts.segments if s not in ids]
    if unknown:
        raise InputError("--segments", f"not segments of the {opts.split!r} split: {', '.join(unknown)}")
    segs = [reader.segment(s) for s in (opts.segments or ids)]
    pairs = [(s.id, t.id) for s in segs for t in s.tiles]
    if not pairs:
        raise InputError(Path(reader.root) / "dataset.json", f"the {opts.split!r} split has no tiles")
    cells = {reader.segment(s).tile(t).tile.cell for s, t in pairs}
    if opts.cell is None and len(cells) > 1:
        raise InputError("--cell", f"the tiles have different cells {sorted(cells)}: choose the grid's with --cell")
    cell = opts.cell if opts.cell is not None else cells.pop()
    grid = WorldGrid.covering([reader.segment(s).tile(t).tile for s, t in pairs], cell)
    c = mapper.config.feature_dim
    gb = c * grid.rows * grid.cols * 4 / 2**30
    if gb > opts.max_gigabytes:
        raise InputError(
            "--segments",
            f"the grid over these tiles is {grid.rows} x {grid.cols} cells at {cell:g} m "
            f"({gb:.1f} GB of float32 features > max_gigabytes {opts.max_gigabytes:g}): "
            f"map fewer segments (--segments) or a coarser --cell",
        )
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
        nm, sec = tm.maps[opts.modality]
        stitcher.add(nm.features, nm.valid, nm.tile)
        t = nm.tile
        used.append(
            {
                "segment": seg_id,
                "tile": tile_id,
                "center": [t.cx, t.cy],
                "yaw": t.yaw,
                "length": t.length,
                "width": t.width,
                "cell": t.cell,
                "views": int(tm.view_poses.shape[0]),
                "valid_cells": int(nm.valid.sum()),
                "seconds": round(sec, 3),
            }
        )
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


class StitchedMapper:
    """A mapper whose ``build_map`` crops the tile's map from a stitched map (matching features by the
    mapper's head on the cropped features) instead of building it; everything else is the mapper's.
    Only the stitched map's modality variant can be asked for: the inputs ``build_map`` gets must match it."""

    def __init__(self, mapper, stitched: Stitched, check_digest: bool = True):
        self.mapper, self.stitched = mapper, stitched
        mod = stitched.meta.get("modality", "multi")
        from .evaluate import VARIANTS

        self.modality = mod
        self.needs = set(VARIANTS.get(mod, ()))
        if check_digest and "mapper" in stitched.meta:
            want, have = stitched.meta["mapper"].get("digest"), mapper_digest(mapper)
            if want != have:
                where = stitched.folder / META_FILE if stitched.folder is not None else META_FILE
                raise InputError(where, "the stitched map was built by another mapper (its mapper digest differs)")

    def __getattr__(self, name):  # config, parameters, build_query, ...
        if name in ("mapper", "stitched"):
            raise AttributeError(name)
        return getattr(self.mapper, name)

    def build_map(self, tile: Tile, views, aerial, train: bool = False) -> NeuralMap:
        given = ({"streetview"} if views is not None and len(views) > 0 else set()) | (
            {"aerial"} if aerial is not None else set()
        )
        if given != self.needs:
            raise ValueError(f"the stitched map is the {self.modality!r} variant; asked for inputs {sorted(given)}")
        dev = self.mapper.matching_head.weight.device if hasattr(self.mapper, "matching_head") else torch.device("cpu")
        f, v = crop_tile(self.stitched, tile)
        f, v = f.to(dev), v.to(dev)
        with torch.no_grad():
            m = self.mapper.match(f.permute(1, 2, 0), v).permute(2, 0, 1)
        return NeuralMap(f, v, m, tile)


def stitched_localization(mapper, reader, opts):
    """`snapseg localize --stitched DIR`: (the mapper wrapped so that tile maps are cropped from DIR's stitched
    map, the options with modalities = the map's variant). The reader's split keeps only the segments the map
    was built from, so every evaluated query's tile lies on the map."""
    from dataclasses import replace

    from snapseg.infra.progress import log

    st = load_stitched(opts.stitched)
    wrapped = StitchedMapper(mapper, st)
    if list(opts.modalities) != [wrapped.modality]:
        log.info(
            f"note: --stitched: the map is the {wrapped.modality!r} variant, which replaces --modalities "
            f"{','.join(opts.modalities)}"
        )
        opts = replace(opts, modalities=[wrapped.modality])
    segs = {t["segment"] for t in st.meta.get("tiles", [])}
    if opts.split in reader.splits:
        reader.queries()  # parsed (and checked against every segment) before the split is narrowed
        reader.splits[opts.split] = [s for s in reader.splits[opts.split] if s in segs]
    return wrapped, opts
