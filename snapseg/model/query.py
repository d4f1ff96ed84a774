"""The query frustum grid: BEV cell centres in front of a camera, in its gravity frame."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def query_grid(depth: float, hfov_deg: float, cell: float) -> Tensor:
    """(N, 2) float32 gravity-frame xy (x right, y forward) of the cell centres of a grid with
    y in [0, depth) and x symmetric about the camera, kept where |atan2(x, y)| < hfov/2.

    Row-major over (y, x). With (16, 72, 0.2) this is SNAP's frustum of 4652 points.
    """
    if depth <= 0 or cell <= 0 or not 0 < hfov_deg < 180:
        raise ValueError("query_grid needs depth > 0, cell > 0 and 0 < hfov_deg < 180")
    half = math.radians(hfov_deg) / 2
    ny = round(depth / cell)
    nx = math.ceil(depth * math.tan(half) / cell)  # cells on each side of the camera
    y = (torch.arange(ny, dtype=torch.float64) + 0.5) * cell
    x = (torch.arange(-nx, nx, dtype=torch.float64) + 0.5) * cell
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    xy = torch.stack([xx, yy], -1).reshape(-1, 2)
    keep = torch.atan2(xy[:, 0], xy[:, 1]).abs() < half
    return xy[keep].float()
