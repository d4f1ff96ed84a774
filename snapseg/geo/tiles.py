"""Map tiles: oriented rectangles of the world binned into a (rows, cols) grid.

A tile has centre (cx, cy), yaw (radians, counter-clockwise from world +x), length L along its own
+x, width W along its own +y, and a cell size. Tile frame: origin at the centre, +x along the
length. Cell (row i, col j) covers tile x in [-L/2 + j*cell, -L/2 + (j+1)*cell) and tile y in
[-W/2 + i*cell, -W/2 + (i+1)*cell). Rasters and neural maps of a tile are (rows, cols) arrays with
rows = W/cell and cols = L/cell (paper default 64 x 16 m at 0.2 m: 80 x 320).

"Grid coordinates" (u, v) = ((x_t + L/2)/cell, (y_t + W/2)/cell) are continuous (col, row) with
cell centres at half-integers; they feed bilinear sampling with align_corners=False.

Every function accepts numpy arrays (computed in float64 when given float64) or torch tensors.
"""

from __future__ import annotations

import math
import sys
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

    from .geometry import Pose2


def _xp(a):
    """torch for a tensor, else numpy. torch is not imported here: a tensor means it already is, and numpy-only
    users (the rasterizer and its worker processes) save its 1 s and 230 MB of import."""
    torch = sys.modules.get("torch")
    return torch if torch is not None and isinstance(a, torch.Tensor) else np


@dataclass(frozen=True)
class Tile:
    cx: float
    cy: float
    yaw: float
    length: float = 64.0
    width: float = 16.0
    cell: float = 0.2
    z_min: float | None = None
    z_max: float | None = None

    def __post_init__(self):
        vals = (self.cx, self.cy, self.yaw, self.length, self.width, self.cell)
        if not all(math.isfinite(float(v)) for v in vals):
            raise ValueError("tile values must be finite")
        if self.length <= 0 or self.width <= 0 or self.cell <= 0:
            raise ValueError("tile length, width and cell must be positive")
        for name, extent in (("length", self.length), ("width", self.width)):
            n = extent / self.cell
            if abs(n - round(n)) > 1e-6:
                raise ValueError(f"tile {name} {extent} is not a whole number of {self.cell} m cells")
        if self.z_min is not None and self.z_max is not None and self.z_min >= self.z_max:
            raise ValueError("tile z_min must be below z_max")

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) = (W/cell, L/cell)."""
        return round(self.width / self.cell), round(self.length / self.cell)

    def to_array(self) -> np.ndarray:
        """float64 [cx, cy, yaw, L, W, cell] (the layout stored in raster files)."""
        return np.array([self.cx, self.cy, self.yaw, self.length, self.width, self.cell], np.float64)

    @classmethod
    def from_array(cls, a) -> Tile:
        a = [float(v) for v in np.asarray(a, np.float64).reshape(-1)]
        return cls(*a[:6])

    def to_dict(self) -> dict:
        return asdict(self)

    def world_T_tile(self, dtype: torch.dtype | None = None) -> Pose2:
        """The tile's pose in the world (``dtype`` default float64)."""
        import torch

        from .geometry import Pose2  # lazy: geometry imports torch (see the docstring of _xp)

        return Pose2.from_xy_angle(self.cx, self.cy, self.yaw, dtype=dtype or torch.float64)

    # --- frames -----------------------------------------------------------------------------
    def world_to_tile(self, xy):
        """World xy (..., 2) -> tile-frame xy (..., 2)."""
        xp = _xp(xy)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = xy[..., 0] - self.cx, xy[..., 1] - self.cy
        return xp.stack([c * dx + s * dy, -s * dx + c * dy], -1)

    def tile_to_world(self, xy_t):
        """Tile-frame xy (..., 2) -> world xy (..., 2)."""
        xp = _xp(xy_t)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        x, y = xy_t[..., 0], xy_t[..., 1]
        return xp.stack([c * x - s * y + self.cx, s * x + c * y + self.cy], -1)

    def tile_to_grid(self, xy_t):
        """Tile-frame xy (..., 2) -> continuous grid coordinates (u=col, v=row) (..., 2)."""
        xp = _xp(xy_t)
        return xp.stack([(xy_t[..., 0] + self.length / 2) / self.cell, (xy_t[..., 1] + self.width / 2) / self.cell], -1)

    def grid_to_tile(self, uv):
        """Continuous grid coordinates (u=col, v=row) (..., 2) -> tile-frame xy (..., 2)."""
        xp = _xp(uv)
        return xp.stack([uv[..., 0] * self.cell - self.length / 2, uv[..., 1] * self.cell - self.width / 2], -1)

    def world_to_cell(self, xy):
        """World xy (..., 2) -> (row, col, inside): integer cell indices and the in-tile mask."""
        xp = _xp(xy)
        uv = self.tile_to_grid(self.world_to_tile(xy))
        col, row = xp.floor(uv[..., 0]), xp.floor(uv[..., 1])
        rows, cols = self.shape
        inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
        if xp is np:
            return row.astype(np.int64), col.astype(np.int64), inside
        return row.long(), col.long(), inside

    def cell_centers(self, frame: str = "tile", dtype=np.float64):
        """(rows, cols, 2) xy of every cell centre in the ``tile`` or ``world`` frame (numpy)."""
        rows, cols = self.shape
        u, v = np.meshgrid(np.arange(cols) + 0.5, np.arange(rows) + 0.5)
        xy = self.grid_to_tile(np.stack([u, v], -1).astype(np.float64))
        if frame == "world":
            xy = self.tile_to_world(xy)
        elif frame != "tile":
            raise ValueError(f"frame must be 'tile' or 'world', not {frame!r}")
        return xy.astype(dtype)
