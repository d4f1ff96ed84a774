"""Synthetic matching pairs for tests and benchmarks: a query BEV and a neural map of one random texture."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from snapseg.geo.geometry import Pose2
from snapseg.geo.tiles import Tile
from snapseg.model import NeuralMap, QueryBEV, query_grid


@dataclass
class MatchingPair:
    """A query BEV and a neural map made from one random smooth texture, with the true tile_T_q."""

    query: QueryBEV
    nmap: NeuralMap
    tile_T_q: Pose2


def synthetic_pair(
    tile: Tile,
    tile_T_q: Pose2,
    dim: int = 16,
    smooth: float = 1.0,
    noise: float = 0.0,
    query_points: Tensor | None = None,
    map_invalid: float = 0.0,
    generator: torch.Generator | None = None,
) -> MatchingPair:
    """Matching maps of a random texture (features correlated over about ``smooth`` metres), L2-normalised.

    The texture covers the tile plus a 20 m margin, so query points may see beyond the map. Query points
    (default: SNAP's 16 m, 72 deg frustum at 0.2 m) read the texture at ``tile_T_q`` applied to them,
    plus Gaussian ``noise`` before normalisation; a ``map_invalid`` fraction of map cells is invalid.
    """
    rows, cols = tile.shape
    pad = math.ceil(20.0 / tile.cell)
    coarse = max(tile.cell, smooth)
    low = (math.ceil((rows + 2 * pad) * tile.cell / coarse) + 1, math.ceil((cols + 2 * pad) * tile.cell / coarse) + 1)
    tex = torch.randn(1, dim, *low, generator=generator)
    tex = F.interpolate(tex, size=(rows + 2 * pad, cols + 2 * pad), mode="bicubic", align_corners=False)[0]
    m_valid = torch.rand(rows, cols, generator=generator) >= map_invalid
    m_feat = tex[:, pad : pad + rows, pad : pad + cols] * m_valid
    pts = query_grid(16.0, 72.0, tile.cell) if query_points is None else query_points.float()
    uv = tile.tile_to_grid(tile_T_q.to(torch.float32).transform(pts)) + pad
    big = torch.tensor([cols + 2 * pad, rows + 2 * pad], dtype=torch.float32)
    grid = (uv / big * 2 - 1)[None, :, None]
    q_feat = F.grid_sample(tex[None], grid, mode="bilinear", padding_mode="border", align_corners=False)[0, :, :, 0].T
    q_feat = q_feat + noise * torch.randn(q_feat.shape, generator=generator)
    q_match = F.normalize(q_feat, dim=-1)
    q_valid = torch.ones(len(pts), dtype=torch.bool)
    m_match = F.normalize(m_feat, dim=0) * m_valid
    return MatchingPair(
        QueryBEV(pts, q_feat, q_valid, q_match), NeuralMap(m_feat, m_valid, m_match, tile), tile_T_q.to(torch.float32)
    )
