"""Dataset records -> typed tensors: images, cameras and poses of views, aerial tiles.

Images are float32 in [0, 1], channels first (3, H, W), RGB.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from snapseg.geo.cameras import Camera
from snapseg.geo.geometry import Pose2, Pose3, gravity_frame
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError

from .dataset import Aerial, DatasetReader, View
from .images import read_image


def image_tensor(rgb: np.ndarray) -> Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255)


@dataclass
class ViewTensors:
    """V views: images (V, 3, H, W), cameras (V,), world_T_cam (V,), times (V,) seconds."""

    images: Tensor
    cameras: Camera
    world_T_cam: Pose3
    times: Tensor

    def __len__(self) -> int:
        return self.images.shape[0]


def load_views(reader: DatasetReader, views: list[View], where: str = "") -> ViewTensors:
    """Load and stack views (all of one camera model and image size)."""
    if not views:
        raise InputError(where or reader.root, "no views to load")
    imgs = []
    for v in views:
        rgb = read_image(reader.path(v.image))
        if rgb.shape[:2] != (v.camera.height, v.camera.width):
            raise InputError(
                reader.path(v.image),
                f"image is {rgb.shape[1]}x{rgb.shape[0]} but its camera says {v.camera.width}x{v.camera.height}",
            )
        imgs.append(image_tensor(rgb))
    if len({i.shape for i in imgs}) != 1:
        raise InputError(where or reader.root, "views of one batch must share the image size")
    if len({v.camera.model for v in views}) != 1:
        raise InputError(
            where or reader.root,
            "views of one batch must share the camera model, got " + ", ".join(sorted({v.camera.model for v in views})),
        )
    return ViewTensors(
        torch.stack(imgs),
        Camera.stack([v.camera.to_camera() for v in views]),
        Pose3.from_matrix(torch.as_tensor(np.stack([v.world_T_cam for v in views]), dtype=torch.float32)),
        torch.tensor([v.time for v in views], dtype=torch.float64),
    )


@dataclass
class AerialTensor:
    """A north-up orthophoto (3, H, W) with its top-left world corner and ground sample distance."""

    image: Tensor
    origin: tuple[float, float]
    gsd: float


def load_aerial(reader: DatasetReader, aerial: Aerial) -> AerialTensor:
    return AerialTensor(image_tensor(read_image(reader.path(aerial.image))), aerial.origin, aerial.gsd)


def gt_pose(tile: Tile, query: ViewTensors) -> Pose2:
    """Ground-truth tile_T_q of a single query view."""
    world_T_cam = query.world_T_cam.to(torch.float64)[0]
    return (tile.world_T_tile(torch.float64).inverse() @ gravity_frame(world_T_cam).to_pose2()).to(torch.float32)
