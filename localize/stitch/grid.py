"""Large-area neural maps: tile maps stitched by cell-wise max into one north-up grid, and crops back to tiles.

The SNAP appendix builds large maps by "stitching" smaller neural maps via cell-wise max pooling, as the
aerial and ground-level maps are fused. Here every tile of the chosen segments gets its map
(``NeuralMapper.build_map`` with the map views localization picks: :func:`localize.evaluate.tile_maps`, in
:func:`localize.stitch.build.build_stitched`), each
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

**Files** (:func:`localize.stitch.files.save_stitched`): DIR/map.safetensors (``features`` float16 (C, rows, cols), 0 where
invalid; ``valid`` bool (rows, cols)), DIR/map.json (see :func:`localize.stitch.files.map_meta`), DIR/preview.png (PCA to RGB of
the valid cells, north up).

**Localization** against a stitched map: :func:`crop_tile` resamples a tile-frame map from the grid (the
inverse resampling); :class:`localize.stitch.localize.StitchedMapper` wraps a mapper so that its ``build_map`` crops instead of
building, and the existing solvers run unchanged (``snapseg localize --stitched DIR``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from snapseg.geo.tiles import Tile
from snapseg.model import NeuralMap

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
