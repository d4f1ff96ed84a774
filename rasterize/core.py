"""Binning labelled points into the surface / object rasters of one tile.

A world point (x, y, z) lands in the tile's cell (row, col) by exactly the formula of
:meth:`snapseg.geo.tiles.Tile.world_to_cell`, evaluated here in float64 with the same operations in the
same order (so both agree bit for bit, also on cell boundaries)::

    x_t = cos(yaw)(x - cx) + sin(yaw)(y - cy)      col = floor((x_t + L/2) / cell)
    y_t = -sin(yaw)(x - cx) + cos(yaw)(y - cy)     row = floor((y_t + W/2) / cell)

Points outside 0 <= col < cols, 0 <= row < rows, outside the tile's z-range (inclusive,
z_min <= z <= z_max, where the tile has one) or with a non-finite coordinate are dropped.
Non-finite points are dropped rather than rejected because real sweeps and SfM exports mark
invalid returns that way; they carry no position, so they cannot belong to any cell, and one bad
return must not make a whole file unusable. Their number is kept in :attr:`RasterResult.num_nonfinite`.

All points of a tile are binned by one ``np.bincount`` over ``cell * 11 + slot`` where slot 0 holds
ignored labels (-1) and slot 1 + c holds snapseg class c.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snapseg.data.classes import CLASSES, IGNORED, NO_SURFACE, NUM_SURFACE, ClassMap, get_class_map
from snapseg.data.rasters import load_raster, raster_arrays, write_raster
from snapseg.geo.tiles import Tile

from .config import RasterConfig

SLOTS = len(CLASSES) + 1  # slot 0 = ignored label, slot 1 + c = class c


class RasterizeWarning(UserWarning):
    """A tile was rasterized but something about its input deserves attention (empty, dropped points)."""


@dataclass
class RasterResult:
    """Ground-truth rasters of one tile (rows, cols) = tile.shape.

    surface:  (rows, cols) uint8, surface class id 0-4 (SURFACE_CLASSES order), 255 = none
    objects:  (rows, cols, 5) bool, object class k (OBJECT_CLASSES order) present
    counts:   (rows, cols, 10) uint32, points of each snapseg class (CLASSES order)
    observed: (rows, cols) bool, at least one point of any label (ignored ones too) in the cell
    """

    surface: np.ndarray
    objects: np.ndarray
    counts: np.ndarray
    observed: np.ndarray
    tile: Tile
    params: RasterConfig = RasterConfig()
    num_points: int = 0  # points handed in
    num_in_tile: int = 0  # points binned (inside the tile and z-range, finite)
    num_nonfinite: int = 0  # points dropped for a NaN/inf coordinate

    def arrays(self) -> dict[str, np.ndarray]:
        """The named arrays of the raster NPZ (:func:`snapseg.data.rasters.raster_arrays`, docs/format.md)."""
        p = self.params
        return raster_arrays(
            self.surface,
            self.objects,
            self.counts,
            self.observed,
            self.tile,
            (p.min_surface_points, p.object_min_points),
        )

    def save(self, path: str | Path) -> Path:
        """Write the raster NPZ atomically (:func:`snapseg.data.rasters.write_raster`)."""
        return write_raster(path, self.arrays())

    @classmethod
    def load(cls, path: str | Path) -> RasterResult:
        """Read a raster NPZ written by :meth:`save` (:func:`snapseg.data.rasters.load_raster`: InputError
        naming the file if it is not one)."""
        f = load_raster(path)
        return cls(
            f.surface,
            f.objects,
            f.counts,
            f.observed,
            f.tile,
            RasterConfig(*f.min_points),
            num_in_tile=int(f.counts.sum()),
        )


def cell_keys(xyz: np.ndarray, tile: Tile) -> tuple[np.ndarray, np.ndarray]:
    """Flat cell index row * cols + col of every point, and the keep mask.

    xyz: (N, 3) world coordinates (converted to float64). Returns (key (N,) intp, keep (N,) bool);
    key is rows * cols (one past the last cell) where keep is False.
    """
    key, keep, _ = _cell_keys(xyz, tile)
    return key, keep


def _cell_keys(xyz: np.ndarray, tile: Tile) -> tuple[np.ndarray, np.ndarray, int]:
    """(key, keep, number of points with a non-finite coordinate); see :func:`cell_keys`."""
    xyz = np.asarray(xyz, np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must have shape (N, 3), got {xyz.shape}")
    rows, cols = tile.shape
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    c, s = math.cos(tile.yaw), math.sin(tile.yaw)
    with np.errstate(invalid="ignore"):  # inf * 0 and inf - inf give NaN, which the tests below drop
        dx = x - tile.cx
        dy = y - tile.cy
        # u = (c*dx + s*dy + L/2) / cell and v = (-s*dx + c*dy + W/2) / cell, same operation order as Tile
        u = np.multiply(c, dx)
        tmp = np.multiply(s, dy)
        u += tmp
        u += tile.length / 2
        u /= tile.cell
        v = np.multiply(-s, dx, out=dx)
        np.multiply(c, dy, out=tmp)
        v += tmp
        v += tile.width / 2
        v /= tile.cell
    del tmp
    # floor(u) in [0, cols) <=> u in [0, cols); NaN/inf in x or y make u or v NaN/inf and fail these
    keep = u >= 0
    test = np.less(u, cols)
    keep &= test
    keep &= np.greater_equal(v, 0, out=test)
    keep &= np.less(v, rows, out=test)
    if tile.z_min is not None:
        keep &= np.greater_equal(z, tile.z_min, out=test)
    if tile.z_max is not None:
        keep &= np.less_equal(z, tile.z_max, out=test)
    # a non-finite x or y always makes u or v non-finite, so only those candidates need the exact test
    finite = np.isfinite(u, out=test)
    finite &= np.isfinite(v)
    finite &= np.isfinite(z)
    keep &= finite
    suspects = np.flatnonzero(~finite)
    nonfinite = count_nonfinite(xyz[suspects]) if len(suspects) else 0
    np.floor(u, out=u)
    np.floor(v, out=v)
    v *= cols
    v += u
    del u
    np.copyto(v, rows * cols, where=~keep)
    return v.astype(np.intp), keep, nonfinite


def count_nonfinite(xyz: np.ndarray) -> int:
    """Number of points (rows of (N, 3)) with a NaN or infinite coordinate."""
    xyz = np.asarray(xyz)
    with np.errstate(invalid="ignore"):
        zero = xyz[:, 0] * 0.0  # 0 for finite values, NaN for NaN/inf (no overflow, unlike a sum)
        zero += xyz[:, 1] * 0.0
        zero += xyz[:, 2] * 0.0
    return int(len(zero) - np.count_nonzero(zero == 0))


def bin_points(xyz: np.ndarray, ids: np.ndarray, tile: Tile, params: RasterConfig = RasterConfig()) -> RasterResult:
    """Bin points with snapseg class ids into the rasters of ``tile``.

    xyz: (N, 3) world coordinates; ids: (N,) integer snapseg ids 0-9, -1 (IGNORED) for labels outside
    the taxonomy (they mark cells observed but count for no class).
    """
    ids = np.asarray(ids)
    if not np.issubdtype(ids.dtype, np.integer):
        raise TypeError(f"class ids must be integers, got dtype {ids.dtype}")
    n = len(ids)
    if np.asarray(xyz).shape[:1] != (n,):
        raise ValueError(f"xyz has {np.asarray(xyz).shape[0]} points but ids has {n}")
    if n and (ids.min() < IGNORED or ids.max() >= len(CLASSES)):
        raise ValueError(f"class ids must be in [-1, {len(CLASSES) - 1}], got [{ids.min()}, {ids.max()}]")
    hist, num_in, nonfinite = cell_histogram(xyz, ids, tile)
    return finalize(hist, tile, params, n, num_in, nonfinite)


def cell_histogram(xyz: np.ndarray, ids: np.ndarray, tile: Tile) -> tuple[np.ndarray, int, int]:
    """One bincount of the points over the tile's cells and label slots (ids unchecked, see bin_points).

    Returns (hist (rows * cols * 11,) int64 indexed ``cell * 11 + slot`` with slot 0 = ignored and
    1 + c = class c, number of points kept, number with a non-finite coordinate). Histograms of
    disjoint point sets add up to the histogram of their union.
    """
    rows, cols = tile.shape
    key, keep, nonfinite = slot_keys(xyz, ids, tile)
    hist = np.bincount(key, minlength=(rows * cols + 1) * SLOTS)[: rows * cols * SLOTS]
    return hist, int(np.count_nonzero(keep)), nonfinite


def slot_keys(xyz: np.ndarray, ids: np.ndarray, tile: Tile) -> tuple[np.ndarray, np.ndarray, int]:
    """Per point its flat histogram index ``cell * 11 + slot`` (slot 0 = ignored, 1 + c = class c; points
    outside the tile index past the last cell), the keep mask (N,) and the number of non-finite points."""
    key, keep, nonfinite = _cell_keys(xyz, tile)
    key *= SLOTS
    key += ids  # ids + 1 is the slot
    key += 1
    return key, keep, nonfinite


def finalize(
    hist: np.ndarray,
    tile: Tile,
    params: RasterConfig = RasterConfig(),
    num_points: int = 0,
    num_in_tile: int | None = None,
    num_nonfinite: int = 0,
) -> RasterResult:
    """Rasters of a tile from its (summed) histogram ``hist`` (rows * cols * 11,) of :func:`cell_histogram`
    (any integer dtype): counts, observed, surface argmax and object thresholds. ``num_in_tile``
    defaults to the histogram's total."""
    rows, cols = tile.shape
    hist = hist.reshape(rows * cols, SLOTS)
    counts = hist[:, 1:].astype(np.uint32)
    # slot-major copy (11, cells): the reductions over a cell's slots run as whole-array operations along
    # the cells (numpy reduces a 5- or 11-long row axis ~10x slower, one row at a time)
    slot = np.ascontiguousarray(hist.T)
    observed = np.logical_or.reduce(slot, axis=0)
    surf = slot[1 : 1 + NUM_SURFACE]
    best = surf[0].copy()
    surface = np.zeros(rows * cols, np.uint8)
    for k in range(1, NUM_SURFACE):  # argmax over the surface classes; ties go to the earlier class
        np.copyto(surface, np.uint8(k), where=surf[k] > best)
        np.maximum(best, surf[k], out=best)
    total = np.add.reduce(surf, axis=0, dtype=np.int64)
    np.copyto(surface, np.uint8(NO_SURFACE), where=total < params.min_surface_points)
    objects = counts[:, NUM_SURFACE:] >= params.object_min_points
    surface, observed = surface.reshape(rows, cols), observed.reshape(rows, cols)
    counts, objects = counts.reshape(rows, cols, -1), objects.reshape(rows, cols, -1)
    num_in = int(hist.sum(dtype=np.int64)) if num_in_tile is None else num_in_tile
    return RasterResult(surface, objects, counts, observed, tile, params, num_points, num_in, num_nonfinite)


def rasterize(
    xyz: np.ndarray,
    labels: np.ndarray,
    tile: Tile,
    class_map: ClassMap | str = "snapseg",
    *,
    min_surface_points: int = 1,
    object_min_points: int = 2,
) -> RasterResult:
    """Points (N, 3) world xyz + source labels (N,) integer + tile + class map -> RasterResult.

    ``class_map``: a :class:`ClassMap` or a registered name / JSON path (see snapseg.data.classes). Warns
    (:class:`RasterizeWarning`) when points with non-finite coordinates were dropped or the tile is empty.
    """
    cmap = class_map if isinstance(class_map, ClassMap) else get_class_map(class_map)
    result = bin_points(xyz, cmap.apply(labels), tile, RasterConfig(min_surface_points, object_min_points))
    for message in result_warnings(result):
        warnings.warn(message, RasterizeWarning, stacklevel=2)
    return result


def result_warnings(result: RasterResult) -> list[str]:
    """One-line descriptions of what deserves a warning about a raster result."""
    out = []
    if result.num_nonfinite:
        out.append(f"dropped {result.num_nonfinite} of {result.num_points} points with non-finite coordinates")
    if result.num_in_tile == 0:
        out.append("no point falls inside the tile: the raster is empty (all 255, nothing observed)")
    return out
