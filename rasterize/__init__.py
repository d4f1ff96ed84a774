"""Labelled LiDAR / SfM points -> ground-truth surface and object rasters of map tiles.

Python API::

    from . import rasterize, read_points, RasterResult
    xyz, labels = read_points("scan.las")                      # (N, 3) float64, (N,) integer
    result = rasterize(xyz, labels, Tile(cx, cy, yaw), "asprs")  # RasterResult
    result.save("tile.npz")

See docs/rasterize.md for the exact semantics, the file format and the CLI.
"""

from snapseg.data.pointio import read_points

from .config import RasterConfig
from .core import RasterizeWarning, RasterResult, bin_points, cell_keys, rasterize

__all__ = ["RasterConfig", "RasterResult", "RasterizeWarning", "bin_points", "cell_keys", "rasterize", "read_points"]
