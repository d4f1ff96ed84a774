"""Aerial branch: the north-up orthophoto around a tile, encoded at stride 1, resampled to the tile grid."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from snapseg.data.tensors import AerialTensor
from snapseg.geo.tiles import Tile

from .config import MapperConfig
from .image_encoder import AerialEncoder


def sample_north_up(raster: Tensor, origin: tuple[float, float], gsd: float, xy: Tensor) -> tuple[Tensor, Tensor]:
    """Bilinear lookup of a north-up raster (C, H, W) whose top-left corner is world ``origin`` and
    pixel size ``gsd``, at world points xy (..., 2) -> values (C, ...) (border clamp) and validity
    (...) = inside the raster. Pixel (col, row) covers x in [x0 + col*gsd, ...), y in (y0 - (row+1)*gsd, ...]."""
    _, h, w = raster.shape
    u = (xy[..., 0] - origin[0]) / gsd
    v = (origin[1] - xy[..., 1]) / gsd
    grid = torch.stack([u / w * 2 - 1, v / h * 2 - 1], -1).reshape(1, 1, -1, 2).to(raster.dtype)
    out = F.grid_sample(raster[None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    valid = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return out[0, :, 0].reshape(raster.shape[0], *xy.shape[:-1]), valid


class AerialBranch(nn.Module):
    """tile + orthophoto -> features (C, rows, cols) (0 where invalid) and validity (rows, cols).

    The encoder always sees the orthophoto at the mapper's cell size (config.cell), whatever the tile's
    cell, so its receptive field in metres is fixed; its features are then resampled at the tile's cells.
    """

    def __init__(self, config: MapperConfig, margin: float = 4.0):
        super().__init__()
        self.encoder = AerialEncoder(config.aerial_spec, config.feature_dim, config.checkpoint_backbones)
        self.margin = margin  # metres of context encoded around the tile's bounding box
        self.cell = config.cell
        self.zoom = self.encoder.stride  # the crop is sampled at cell / stride: the features land at the cell size

    def forward(self, tile: Tile, aerial: AerialTensor) -> tuple[Tensor, Tensor]:
        image = aerial.image
        dev = image.device
        cell = self.cell
        zoom = self.zoom
        hl, hw = tile.length / 2 + self.margin, tile.width / 2 + self.margin
        corners = tile.tile_to_world(np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]], np.float64))
        x0, y0 = aerial.origin
        # a north-up crop at the mapper's cell size, snapped to the orthophoto's pixel grid
        xmin = x0 + math.floor((corners[:, 0].min() - x0) / cell) * cell
        ymax = y0 - math.floor((y0 - corners[:, 1].max()) / cell) * cell
        ncols = math.ceil((corners[:, 0].max() - xmin) / cell) * zoom
        nrows = math.ceil((ymax - corners[:, 1].min()) / cell) * zoom
        px = torch.tensor(xmin + (np.arange(ncols) + 0.5) * (cell / zoom), dtype=torch.float64)
        py = torch.tensor(ymax - (np.arange(nrows) + 0.5) * (cell / zoom), dtype=torch.float64)
        grid = torch.stack(torch.meshgrid(px, py, indexing="xy"), -1).to(dev)  # (nrows, ncols, 2)
        crop, crop_valid = sample_north_up(image, aerial.origin, aerial.gsd, grid)
        crop = crop * crop_valid
        feats = self.encoder(crop[None])[0]
        centers = torch.as_tensor(tile.cell_centers("world"), device=dev)
        out, _ = sample_north_up(feats.float(), (xmin, ymax), cell, centers)
        _, valid = sample_north_up(image[:1], aerial.origin, aerial.gsd, centers)
        return out * valid, valid
