"""An independent reference of the localization pose score E, for tests of localize.solvers.estimate_pose.

E(T) = mean over valid query points n of the similarity map of n, read bilinearly (border clamp) at the
map grid position of T p_n. It is computed here from its definition with F.grid_sample and the Tile's
own grid transform, not with snapseg.model.pose_search.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from snapseg.geo.geometry import Pose2
from snapseg.model import NeuralMap, QueryBEV


def reference_similarity(
    query: QueryBEV, nmap: NeuralMap, clip_negative: bool = True, mask_invalid_cells: bool = True
) -> torch.Tensor:
    """(N, rows, cols): q_n . M[:, i, j] (ReLU-clipped if ``clip_negative``). With ``mask_invalid_cells``
    an unobserved cell reads, for each point, its mean similarity over the observed cells."""
    m = nmap.matching.float() * nmap.valid
    sim = torch.einsum("nc,chw->nhw", query.matching.float(), m)
    if clip_negative:
        sim = sim.clamp(min=0)
    if mask_invalid_cells:
        valid = nmap.valid
        mean = sim[:, valid].mean(1)
        sim = torch.where(valid[None], sim, mean[:, None, None])
    return sim


def reference_score(
    query: QueryBEV, nmap: NeuralMap, pose: Pose2, clip_negative: bool = True, mask_invalid_cells: bool = True
) -> float:
    """E(pose) for one pose (tile_T_q, batch ()), bilinear with border clamp, align_corners=False."""
    sim = reference_similarity(query, nmap, clip_negative, mask_invalid_cells)
    pts = query.points[query.valid].double()
    sim = sim[query.valid]
    uv = nmap.tile.tile_to_grid(pose.to(torch.float64).transform(pts)).float()  # (V, 2) = (col, row)
    rows, cols = nmap.valid.shape
    grid = torch.stack([uv[:, 0] / cols * 2 - 1, uv[:, 1] / rows * 2 - 1], -1)  # (V, 2)
    # one sample per point from its own map: the point index is the batch index
    vals = F.grid_sample(
        sim[:, None], grid[:, None, None, :], mode="bilinear", padding_mode="border", align_corners=False
    )
    return float(vals.reshape(-1).mean())
