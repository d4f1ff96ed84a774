"""The settings of the raster semantics (:class:`RasterConfig`, the `snapseg rasterize` flags)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RasterConfig:
    """Thresholds of the raster semantics (both >= 1)."""

    min_surface_points: int = 1  # a cell gets a surface label only with at least this many surface points
    object_min_points: int = 2  # an object class is present in a cell with at least this many points

    def __post_init__(self):
        for name in ("min_surface_points", "object_min_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
