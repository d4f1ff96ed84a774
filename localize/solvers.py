"""Single-image localization (and map-to-map alignment) against neural maps: the neural-map solvers.

Solvers, on the same matching maps:
- ``ransac``: similarity maps relu(q . M) scaled by exp(tau) -> ``num_poses`` RANSAC hypotheses sampled
  from the per-point softmax -> the best pose score E -> optional grid refinement (paper: +-4 m, +-5 deg
  at 0.2 m, 0.25 deg).
- ``voting``: exhaustive FFT voting over ``num_rotations`` x all translations (localize.voting) -> the
  same optional refinement.

Frames: a query's points are in its gravity frame; a map is in its tile frame; poses are ``tile_T_q``.
For map-to-map alignment, ``map_as_query`` turns a second map into a query whose points are its cell centres
in its own tile frame, so the same solvers give ``tile_T_tile2``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch
from torch import Tensor

from snapseg.geo.geometry import Pose2
from snapseg.geo.tiles import Tile
from snapseg.model import NeuralMap, QueryBEV
from snapseg.model.pose_search import (
    refine_coarse_to_fine,
    refine_on_grid,
    sample_poses_ransac,
    score_poses,
    similarity_maps,
)

from .voting import exhaustive_voting

SOLVERS = ("ransac", "voting")  # neural-map solvers (SolverConfig, estimate_pose)


@dataclass
class SolverConfig:
    solver: str = "ransac"  # "ransac" or "voting"
    num_poses: int = 20_000  # RANSAC hypotheses (paper eval: 20k)
    retries: int = 8  # minimal sets per hypothesis; the most rigid pair is kept
    log_temperature: float = 2.0  # sampling logits = sim * exp(this) (paper init; use the trained value)
    clip_negative_scores: bool = True  # relu(q . M) as the paper; use the training run's setting
    mask_invalid_cells: bool = True  # unobserved cells are never sampled and score the similarity floor
    num_rotations: int = 360  # voting: yaw bins over 360 deg (1440 = the refinement's 0.25 deg)
    min_overlap: float = 0.3  # voting: valid map cells under a template, fraction of its valid cells
    refine: bool = True  # local grid refinement around the best pose
    coarse_to_fine: bool = False  # refine on a 4x coarser grid first, then locally (same final steps)
    xy_range: float = 4.0  # refinement half-range, metres
    xy_step: float = 0.2  # refinement translation step, metres
    deg_range: float = 5.0  # refinement half-range, degrees
    deg_step: float = 0.25  # refinement rotation step, degrees
    mask_out_of_map: bool = False  # score points off the map / on invalid cells as 0 (else border value)
    chunk: int = 2048  # poses scored at a time
    seed: int = 0  # RANSAC sampling seed (per query: seed + query index)

    def __post_init__(self):
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, not {self.solver!r}")
        if self.num_poses < 1 or self.retries < 1 or self.num_rotations < 1:
            raise ValueError("num_poses, retries and num_rotations must be >= 1")


@dataclass
class Alignment:
    """Estimated tile_T_q (batch ()), its score E, the pose before refinement, solver seconds."""

    pose: Pose2
    score: float
    coarse: Pose2
    seconds: float


def estimate_pose(
    query: QueryBEV, nmap: NeuralMap, config: SolverConfig, generator: torch.Generator | None = None
) -> Alignment:
    """Localize one query BEV in one neural map with ``config.solver``: the coarse pose (RANSAC or voting),
    then the optional refinement; returns tile_T_q."""
    t0 = time.perf_counter()
    with torch.no_grad():
        if not bool(query.valid.any()):
            raise ValueError("the query has no valid BEV points")
        observed = nmap.valid if config.mask_invalid_cells else None
        sim = similarity_maps(query.matching, nmap.matching, config.clip_negative_scores, observed)
        map_valid = nmap.valid if config.mask_out_of_map else None
        if config.solver == "ransac":
            coarse, score = ransac_pose(query, nmap, sim, observed, map_valid, config, generator)
        else:
            coarse, score = voting_pose(query, nmap, sim, map_valid, config)
        pose = coarse
        if config.refine:
            pose, score = refine_pose(query, nmap, sim, coarse, map_valid, config)
    return Alignment(pose, score, coarse, time.perf_counter() - t0)


def ransac_pose(
    query: QueryBEV,
    nmap: NeuralMap,
    sim: Tensor,
    observed: Tensor | None,
    map_valid: Tensor | None,
    config: SolverConfig,
    generator: torch.Generator | None,
) -> tuple[Pose2, float]:
    """The best of ``config.num_poses`` RANSAC hypotheses sampled from the similarity softmax, and its score."""
    logits = sim * math.exp(config.log_temperature)
    if observed is not None:
        logits = logits.masked_fill(~observed[None], -math.inf)
    cands = sample_poses_ransac(
        logits, query.points, query.valid, nmap.tile, config.num_poses, config.retries, generator
    )
    scores = score_poses(sim, query.points, query.valid, cands, nmap.tile, config.chunk, map_valid)
    best = int(scores.argmax())
    return cands[best], float(scores[best])


def voting_pose(
    query: QueryBEV, nmap: NeuralMap, sim: Tensor, map_valid: Tensor | None, config: SolverConfig
) -> tuple[Pose2, float]:
    """The exhaustive FFT voting maximum (localize.voting) and its pose score."""
    vote = exhaustive_voting(
        query.points,
        query.matching,
        query.valid,
        nmap.matching,
        nmap.valid,
        nmap.tile,
        config.num_rotations,
        config.min_overlap,
    )
    score = float(score_poses(sim, query.points, query.valid, vote.pose, nmap.tile, map_valid=map_valid))
    return vote.pose, score


def refine_pose(
    query: QueryBEV, nmap: NeuralMap, sim: Tensor, coarse: Pose2, map_valid: Tensor | None, config: SolverConfig
) -> tuple[Pose2, float]:
    """The local grid refinement around ``coarse`` (coarse-to-fine if ``config.coarse_to_fine``) and its score."""
    grid = (config.xy_range, config.xy_step, config.deg_range, config.deg_step)
    if config.coarse_to_fine:
        return refine_coarse_to_fine(
            sim, query.points, query.valid, nmap.tile, coarse, *grid, chunk=config.chunk, map_valid=map_valid
        )
    pose, vol = refine_on_grid(
        sim, query.points, query.valid, nmap.tile, coarse, *grid, chunk=config.chunk, map_valid=map_valid
    )
    return pose, float(vol.max())


def map_as_query(
    nmap: NeuralMap, stride: int = 2, max_points: int = 4096, generator: torch.Generator | None = None
) -> QueryBEV:
    """A neural map seen as a query for map-to-map alignment: every ``stride``-th cell (both axes), at
    most ``max_points`` of the valid ones (random subset), points = cell centres in ITS tile frame."""
    rows, cols = nmap.valid.shape
    sel = torch.zeros(rows, cols, dtype=torch.bool, device=nmap.valid.device)
    sel[stride // 2 :: stride, stride // 2 :: stride] = True
    idx = torch.nonzero((sel & nmap.valid).reshape(-1), as_tuple=True)[0]
    if idx.numel() > max_points:
        idx = idx[torch.randperm(idx.numel(), generator=generator)[:max_points].to(idx.device).sort().values]
    uv = torch.stack([(idx % cols).double() + 0.5, (idx // cols).double() + 0.5], -1)
    points = nmap.tile.grid_to_tile(uv).float()
    flat = lambda x: x.reshape(x.shape[0], -1)[:, idx].T  # noqa: E731
    return QueryBEV(points, flat(nmap.features), torch.ones(len(idx), dtype=torch.bool), flat(nmap.matching))


def map_to_map_gt(tile: Tile, tile2: Tile) -> Pose2:
    """Ground truth of map-to-map alignment: tile_T_tile2."""
    return (tile.world_T_tile(torch.float64).inverse() @ tile2.world_T_tile(torch.float64)).to(torch.float32)
