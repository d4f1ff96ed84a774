"""The raster NPZ of one tile (``rasters/<segment>/<tile>.npz``, docs/format.md): its arrays, the one
writer and the one reader.

Arrays (the order they are written in):

    surface          (rows, cols) uint8        surface class id 0-4 (SURFACE_CLASSES order), 255 = none
    objects          (rows, cols, 5) bool      object class k (OBJECT_CLASSES order) present
    counts           (rows, cols, 10) uint32   points of each snapseg class (CLASSES order)
    observed         (rows, cols) bool         at least one point of any label (ignored ones too)
    surface_classes  (5,) unicode              the surface class names, checked on load
    object_classes   (5,) unicode              the object class names, checked on load
    tile             (6,) float64              [cx, cy, yaw, L, W, cell]
    z_range          (2,) float64              [z_min, z_max] of the points kept, NaN = unbounded (optional)
    min_points       (2,) int64                [min_surface_points, object_min_points] (optional)

(rows, cols) is the tile's grid. Written deflated with ``Z_RLE`` (:mod:`snapseg.infra.npz`), atomically;
read with ``allow_pickle=False``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snapseg.data.classes import CLASSES, NO_SURFACE, NUM_OBJECT, NUM_SURFACE, OBJECT_CLASSES, SURFACE_CLASSES
from snapseg.geo.tiles import Tile
from snapseg.infra.atomic import write_bytes
from snapseg.infra.errors import InputError
from snapseg.infra.npz import npz_bytes

RASTER_KEYS = ("surface", "objects", "counts", "observed", "surface_classes", "object_classes", "tile")
DEFAULT_MIN_POINTS = (1, 2)  # thresholds of a raster file without ``min_points``


@dataclass
class RasterFile:
    """The content of one raster NPZ (shapes and dtypes in the module doc)."""

    surface: np.ndarray  # (rows, cols) uint8, 255 = no surface label
    objects: np.ndarray  # (rows, cols, 5) bool
    counts: np.ndarray  # (rows, cols, 10) uint32
    observed: np.ndarray  # (rows, cols) bool
    tile: Tile  # the tile of the grid, z-range included
    min_points: tuple[int, int] = DEFAULT_MIN_POINTS  # (min_surface_points, object_min_points)


def raster_arrays(
    surface: np.ndarray,
    objects: np.ndarray,
    counts: np.ndarray,
    observed: np.ndarray,
    tile: Tile,
    min_points: tuple[int, int],
) -> dict[str, np.ndarray]:
    """The named arrays of a raster NPZ, in file order (no copies where dtypes are right)."""
    z_range = [np.nan if tile.z_min is None else tile.z_min, np.nan if tile.z_max is None else tile.z_max]
    return dict(
        surface=np.asarray(surface, np.uint8),
        objects=np.asarray(objects, bool),
        counts=np.asarray(counts, np.uint32),
        observed=np.asarray(observed, bool),
        surface_classes=np.array(SURFACE_CLASSES),
        object_classes=np.array(OBJECT_CLASSES),
        tile=tile.to_array(),
        z_range=np.array(z_range, np.float64),
        min_points=np.array(list(min_points), np.int64),
    )


def write_raster(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write the arrays of :func:`raster_arrays` as a raster NPZ atomically (deflated with ``Z_RLE``, ~18 KB
    and ~1 ms for an 80 x 320 tile; loadable by np.load without pickle)."""
    write_bytes(path, npz_bytes(arrays))
    return Path(path)


def load_raster(path: str | Path, expected: Tile | None = None) -> RasterFile:
    """Read and check a raster NPZ; InputError names the file and the problem. ``expected``: the dataset's
    record of the tile, which the file's tile must match (else the raster is stale)."""
    path = Path(path)
    arrays = _read_arrays(path)
    tile = _file_tile(path, arrays)
    _check_arrays(path, arrays, tile)
    if expected is not None and not np.allclose(tile.to_array(), expected.to_array(), atol=1e-6):
        raise InputError(path, "raster tile differs from the dataset's tile record (stale raster?)")
    mp = arrays.get("min_points", np.array(DEFAULT_MIN_POINTS))
    return RasterFile(
        arrays["surface"],
        arrays["objects"].astype(bool, copy=False),
        arrays["counts"],
        arrays["observed"].astype(bool, copy=False),
        tile,
        (int(mp[0]), int(mp[1])),
    )


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise InputError(path, "raster does not exist (run `snapseg rasterize` first)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile, zlib and format errors of a damaged file
        raise InputError(path, f"not a readable raster NPZ ({type(e).__name__}: {e})") from None
    missing = [k for k in RASTER_KEYS if k not in arrays]
    if missing:
        raise InputError(path, f"raster NPZ lacks arrays {missing}")
    for key, names in (("surface_classes", SURFACE_CLASSES), ("object_classes", OBJECT_CLASSES)):
        if tuple(str(s) for s in arrays[key]) != names:
            raise InputError(path, f"raster {key} {list(arrays[key])} differ from the taxonomy {list(names)}")
    return arrays


def _file_tile(path: Path, arrays: dict[str, np.ndarray]) -> Tile:
    z = arrays.get("z_range", np.array([np.nan, np.nan]))
    try:
        values = [float(v) for v in np.asarray(arrays["tile"], np.float64).reshape(-1)]
        z_range = [None if math.isnan(v) else float(v) for v in np.asarray(z, np.float64).reshape(-1)]
        return Tile(*values[:6], *z_range[:2])
    except (ValueError, TypeError) as e:
        raise InputError(path, f"bad tile array: {e}") from None


def _check_arrays(path: Path, arrays: dict[str, np.ndarray], tile: Tile) -> None:
    surface, objects, counts, observed = (arrays[k] for k in ("surface", "objects", "counts", "observed"))
    if surface.ndim != 2 or surface.dtype != np.uint8:
        raise InputError(path, f"surface must be (rows, cols) uint8, got {surface.shape} {surface.dtype}")
    if surface.shape != tile.shape:
        raise InputError(path, f"surface shape {surface.shape} does not match the tile {tile.shape}")
    rows, cols = surface.shape
    if (
        objects.shape != (rows, cols, NUM_OBJECT)
        or observed.shape != (rows, cols)
        or counts.shape != (rows, cols, len(CLASSES))
    ):
        raise InputError(
            path,
            f"objects {objects.shape} / counts {counts.shape} / observed {observed.shape} do not match "
            f"surface {surface.shape}",
        )
    if ((surface != NO_SURFACE) & (surface >= NUM_SURFACE)).any():
        raise InputError(path, f"surface holds ids outside 0-{NUM_SURFACE - 1} and {NO_SURFACE}")
