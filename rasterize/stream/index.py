"""The spatial index of the many-tile path: which tiles a point may fall in.

A uniform grid of cells a quarter of a tile's short side (:class:`TileGrid`) lists, per grid cell, the
tiles whose padded footprint rectangle (:func:`footprint_boxes`) overlaps it (:func:`covered_cells`); a
chunk's points are looked up in the grid, paired with the tiles of their cell and grouped by tile (radix
sort), and each tile then runs the exact cell test of :func:`rasterize.core.bin_points` on its candidates
(about 1.5x the points it keeps).

Frames: tiles and points in one world frame (the points' CRS); xyz (N, 3) float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from snapseg.geo.tiles import Tile


def footprint_boxes(tiles: list[Tile]) -> np.ndarray:
    """(T, 4) [xmin, ymin, xmax, ymax] world boxes of the tiles' footprints, padded by one cell (so that
    every point the exact cell test keeps lies inside, whatever its rounding)."""
    boxes = np.empty((len(tiles), 4), np.float64)
    for i, t in enumerate(tiles):
        hl, hw = t.length / 2, t.width / 2
        c, s = abs(math.cos(t.yaw)), abs(math.sin(t.yaw))
        ex, ey = c * hl + s * hw + t.cell, s * hl + c * hw + t.cell
        boxes[i] = t.cx - ex, t.cy - ey, t.cx + ex, t.cy + ey
    return boxes


@dataclass(frozen=True)
class TileGrid:
    """Uniform grid of ``size`` m cells from (x0, y0), nx * ny cells, framed by one empty cell on every side
    (where points off the grid land): padded cell k = (gy + 1) * (nx + 2) + gx + 1 lists the tiles
    ``members[offsets[k]:offsets[k] + counts[k]]`` whose padded footprint rectangle (the tile grown by one
    of its cells on every side) overlaps grid cell (gx, gy) (CSR layout). ``size`` is a quarter of the tiles'
    (median) short side, so the cells listed for a tile cover little more than the tile itself (for tiles
    more than 8x longer than wide, 1/32 of the long side)."""

    x0: float
    y0: float
    size: float
    nx: int
    ny: int
    offsets: np.ndarray  # ((nx + 2) * (ny + 2),) int64: first member of each padded cell
    counts: np.ndarray  # ((nx + 2) * (ny + 2),) int32: number of members of each padded cell
    members: np.ndarray  # (M,) int32 tile indices
    num_tiles: int = 0

    @classmethod
    def build(cls, tiles: list[Tile], max_cells: int = 1 << 22, per_side: int = 4) -> TileGrid:
        boxes = footprint_boxes(tiles)
        x0, y0 = boxes[:, 0].min(), boxes[:, 1].min()
        span_x, span_y = boxes[:, 2].max() - x0, boxes[:, 3].max() - y0
        sides = np.array([(min(t.length, t.width), max(t.length, t.width)) for t in tiles])
        # a quarter of the short side; for thin tiles at least 1/32 of the long one (bounded covering work)
        size = max(float(np.median(sides[:, 0])) / per_side, float(np.median(sides[:, 1])) / (8 * per_side))
        size = max(size, math.sqrt(span_x * span_y / max_cells), 1e-3)  # cap the table at ~max_cells
        nx, ny = int(span_x // size) + 1, int(span_y // size) + 1
        # blocks of tiles of ~2M box cells together: bounded temporaries for any number and shape of tiles
        gx, gy = np.floor((boxes[:, [0, 2]] - x0) / size), np.floor((boxes[:, [1, 3]] - y0) / size)
        box_cells = (gx[:, 1] - gx[:, 0] + 1) * (gy[:, 1] - gy[:, 0] + 1)
        block = (np.cumsum(box_cells) // (1 << 21)).astype(np.int64)
        cuts = [0, *(np.flatnonzero(np.diff(block)) + 1).tolist(), len(tiles)]
        keys, owners = [], []
        for a, b in zip(cuts[:-1], cuts[1:]):
            k, o = covered_cells(tiles[a:b], boxes[a:b], x0, y0, size, nx, ny)
            keys.append(k)
            owners.append(o + a)
        keys, owners = np.concatenate(keys), np.concatenate(owners).astype(np.int32)
        order = np.argsort(keys, kind="stable")
        counts = np.bincount(keys, minlength=(nx + 2) * (ny + 2))
        offsets = np.cumsum(counts) - counts
        return cls(float(x0), float(y0), size, nx, ny, offsets, counts.astype(np.int32), owners[order], len(tiles))

    def _axis(self, v: np.ndarray, v0: float, n: int) -> np.ndarray:
        """Padded grid column (or row) of coordinates v: 1 + floor((v - v0) / size) in [1, n], 0 or n + 1
        off the grid (NaN: 0). The product with 1 / size may put a point within rounding of a grid line in
        the neighbouring cell, which touches it too: the candidates stay a superset."""
        u = v - v0
        u *= 1.0 / self.size
        np.fmax(u, -1.0, out=u)  # fmax/fmin drop NaN: a NaN coordinate lands in the empty frame
        np.fmin(u, float(n), out=u)
        u += 1.0
        return u.astype(np.int32 if (self.nx + 2) * (self.ny + 2) < 1 << 31 else np.int64)  # truncation = floor

    def candidates(self, xyz: np.ndarray) -> dict[int, np.ndarray]:
        """Tile index -> ascending indices of the points of ``xyz`` (N, 3) in the grid cells listed for the
        tile: a superset of the points the tile keeps (the exact cell test decides)."""
        key = self._axis(xyz[:, 1], self.y0, self.ny)
        key *= self.nx + 2
        key += self._axis(xyz[:, 0], self.x0, self.nx)
        cnt = self.counts[key]
        idx = np.flatnonzero(cnt)
        if not len(idx):
            return {}
        key, cnt = key[idx], cnt[idx]
        lo = self.offsets[key]
        if cnt.max() == 1:  # each point in one tile's cells: no expansion
            point, tile = idx, self.members[lo]
        else:  # (point, tile) pairs: point i repeated once per tile listed in its grid cell
            point = np.repeat(idx, cnt)
            start = np.cumsum(cnt) - cnt
            pos = np.arange(len(point), dtype=np.int64) - np.repeat(start - lo, cnt)
            tile = self.members[pos]
        per = np.bincount(tile, minlength=self.num_tiles)
        present = np.flatnonzero(per)
        if len(present) == 1:
            return {int(present[0]): point}
        # group the pairs by tile: a stable radix sort of the chunk-local tile numbers keeps point order
        local = np.zeros(len(per), np.int32)
        local[present] = np.arange(len(present), dtype=np.int32)
        local = local[tile]
        order = np.argsort(local.astype(np.uint16) if len(present) <= 1 << 16 else local, kind="stable")
        point = point[order]
        ends = np.cumsum(per[present]).tolist()
        starts = [0] + ends[:-1]
        return {t: point[a:b] for t, a, b in zip(present.tolist(), starts, ends)}


def covered_cells(
    tiles: list[Tile], boxes: np.ndarray, x0: float, y0: float, size: float, nx: int, ny: int
) -> tuple[np.ndarray, np.ndarray]:
    """(grid cell keys, tile numbers 0..len(tiles)-1) of the grid cells that overlap each tile's padded
    rectangle: the cells of its box that pass the separating-axis test on the tile's own axes."""
    gx0 = np.clip(np.floor((boxes[:, 0] - x0) / size), 0, nx - 1).astype(np.int64)
    gy0 = np.clip(np.floor((boxes[:, 1] - y0) / size), 0, ny - 1).astype(np.int64)
    gx1 = np.clip(np.floor((boxes[:, 2] - x0) / size), 0, nx - 1).astype(np.int64)
    gy1 = np.clip(np.floor((boxes[:, 3] - y0) / size), 0, ny - 1).astype(np.int64)
    wide = gx1 - gx0 + 1
    n = wide * (gy1 - gy0 + 1)
    owner = np.repeat(np.arange(len(tiles)), n)
    local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    gx = gx0[owner] + local % wide[owner]
    gy = gy0[owner] + local // wide[owner]
    prm = np.array(
        [(t.cx, t.cy, math.cos(t.yaw), math.sin(t.yaw), t.length / 2 + t.cell, t.width / 2 + t.cell) for t in tiles],
        np.float64,
    )[owner]
    dx = x0 + (gx + 0.5) * size - prm[:, 0]
    dy = y0 + (gy + 0.5) * size - prm[:, 1]
    c, s = prm[:, 2], prm[:, 3]
    reach = size / 2 * (np.abs(c) + np.abs(s)) * (1 + 1e-9) + 1e-6  # half the square's extent along a tile axis
    hit = (np.abs(c * dx + s * dy) <= prm[:, 4] + reach) & (np.abs(-s * dx + c * dy) <= prm[:, 5] + reach)
    return ((gy + 1) * (nx + 2) + gx + 1)[hit], owner[hit]  # keys of the padded table
