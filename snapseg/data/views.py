"""Which of a segment's views map a tile: cameras near the tile whose ground frustum overlaps it.

A car's side cameras look left and right, and a tile lies on one side of the street, so about half of
the views that stand near a tile face away from it. Selecting by the overlap of each view's ground
frustum with the tile keeps the views that see it.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

from snapseg.geo.tiles import Tile

from .dataset import CameraSpec, Segment, View

FRUSTUM_DEPTH = 16.0  # metres of ground in front of a camera that count as its footprint


def horizontal_fov(view: View) -> tuple[float, float]:
    """(left, right) horizontal angles (radians, right positive) of the image's left and right edges at
    the principal row, through the camera model (distortion included)."""
    c = view.camera
    return _horizontal_fov(c.model, c.width, c.height, c.fx, c.fy, c.cx, c.cy, tuple(c.dist), c.max_fov_deg)


@functools.lru_cache(maxsize=256)  # a rig has a few cameras; undistorting the edges costs ~15 ms each time
def _horizontal_fov(*intrinsics) -> tuple[float, float]:
    cam = CameraSpec(*intrinsics[:7], list(intrinsics[7]), intrinsics[8]).to_camera(torch.float64)
    cy, width = intrinsics[6], intrinsics[1]
    rays = cam.unproject(torch.tensor([[0.0, cy], [float(width), cy]], dtype=torch.float64))
    return math.atan(float(rays[0, 0])), math.atan(float(rays[1, 0]))


def ground_footprint(view: View, depth: float = FRUSTUM_DEPTH, radial: int = 16, angular: int = 17) -> np.ndarray:
    """(radial * angular, 2) world xy sampling the view's horizontal frustum from 1 m to ``depth`` m
    around the optical axis projected on the ground (the camera's heading)."""
    T = np.asarray(view.world_T_cam, np.float64)
    fwd = T[:2, 2]
    if np.linalg.norm(fwd) < 1e-9:  # looking straight down or up: no horizontal heading
        return np.repeat(T[None, :2, 3], radial * angular, 0)
    heading = math.atan2(fwd[1], fwd[0])
    left, right = horizontal_fov(view)
    r = np.linspace(1.0, depth, radial)
    a = heading - np.linspace(left, right, angular)  # image x to the right = clockwise seen from above
    R, A = np.meshgrid(r, a)
    return T[:2, 3] + np.stack([R * np.cos(A), R * np.sin(A)], -1).reshape(-1, 2)


def frustum_overlap(views: list[View], tile: Tile, depth: float = FRUSTUM_DEPTH) -> np.ndarray:
    """(V,) share of each view's ground frustum (``ground_footprint``) that falls inside the tile."""
    return np.array([float(tile.world_to_cell(ground_footprint(v, depth))[2].mean()) for v in views], np.float64)


def views_for_tile(seg: Segment, tile: Tile, margin: float, min_overlap: float = 0.0) -> list[int]:
    """Indices of the segment's views whose camera stands within ``margin`` metres of the tile rectangle
    and, when ``min_overlap`` > 0, whose ground frustum has at least that share inside the tile."""
    if not seg.views:
        return []
    xy = np.array([v.world_T_cam[:2, 3] for v in seg.views], np.float64).reshape(-1, 2)
    t = tile.world_to_tile(xy)
    ok = (np.abs(t[:, 0]) <= tile.length / 2 + margin) & (np.abs(t[:, 1]) <= tile.width / 2 + margin)
    if min_overlap > 0:
        ok &= frustum_overlap(seg.views, tile) >= min_overlap
    return np.nonzero(ok)[0].tolist()


def evenly_spaced(items: list[int], k: int) -> list[int]:
    """At most ``k`` of ``items``, evenly spread (all of them if there are no more than k)."""
    if len(items) <= k:
        return list(items)
    return [items[i] for i in np.linspace(0, len(items) - 1, k).round().astype(int)]
