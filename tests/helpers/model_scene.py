"""A tiny hand-made scene for the mapper tests: random images seen by cameras around a small tile."""

from __future__ import annotations

import math

import numpy as np
import torch

from snapseg.data.tensors import AerialTensor, ViewTensors
from snapseg.geo.cameras import Camera
from snapseg.geo.geometry import Pose3
from snapseg.geo.tiles import Tile


def look_pose(pos, yaw: float, pitch: float = 0.0) -> np.ndarray:
    """4x4 world_T_cam of an OpenCV camera at ``pos`` looking along heading ``yaw`` (from +x), tilted
    down by ``pitch``."""
    fwd = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), -math.sin(pitch)])
    down0 = np.array([0.0, 0.0, -1.0])
    right = np.cross(down0, fwd)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, fwd], 1)
    T[:3, 3] = pos
    return T


def make_views(poses: list[np.ndarray], w: int = 64, h: int = 48, seed: int = 0) -> ViewTensors:
    g = torch.Generator().manual_seed(seed)
    cam = Camera.create("pinhole", w, h, 0.6 * w, 0.6 * w, w / 2, h / 2)
    return ViewTensors(
        torch.rand(len(poses), 3, h, w, generator=g),
        Camera.stack([cam] * len(poses)),
        Pose3.from_matrix(torch.as_tensor(np.stack(poses), dtype=torch.float32)),
        torch.zeros(len(poses), dtype=torch.float64),
    )


def scene(seed: int = 0) -> tuple[Tile, ViewTensors]:
    """A 8 x 4 m tile at 0.5 m (8 x 16 cells) and 3 views on one side looking across it."""
    tile = Tile(10.0, 5.0, 0.3, length=8.0, width=4.0, cell=0.5)
    poses = []
    for i, x in enumerate((-3.0, 0.0, 3.0)):
        c = tile.tile_to_world(np.array([x, -5.0]))
        poses.append(look_pose([c[0], c[1], 1.6 + 0.1 * i], 0.3 + math.pi / 2 + 0.2 * (i - 1), pitch=0.2))
    return tile, make_views(poses, seed=seed)


def aerial_for(tile: Tile, gsd: float = 0.25, seed: int = 0) -> AerialTensor:
    """A random north-up orthophoto covering the tile with a few metres of margin."""
    g = torch.Generator().manual_seed(seed)
    x0, y0 = tile.cx - 10.0, tile.cy + 10.0
    n = round(20.0 / gsd)
    return AerialTensor(torch.rand(3, n, n, generator=g), (x0, y0), gsd)
