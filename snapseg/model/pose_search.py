"""Pose algorithms shared by pretraining and localization: similarity, scoring, RANSAC sampling, refinement.

Frames (see snapseg.geo.geometry and snapseg.geo.tiles):
- query points ``q_points`` (N, 2) are xy in the query gravity frame, metres;
- map cells live in the tile frame of ``tile`` (origin at the tile centre); continuous grid coordinates
  (u=col, v=row) = ``tile.tile_to_grid(xy)`` with cell centres at half-integers;
- a candidate pose ``tile_T_q`` (Pose2, batch (S,)) maps query xy to tile xy.

Similarity maps ``sim`` (N, rows, cols) hold one single-channel map per query point. Bilinear sampling
follows ``grid_sample(align_corners=False, padding_mode='border')``; scoring gathers the four corners of
each point's own map from a flattened ``sim`` (bilinear sampling is linear, so this equals sampling the
features and taking dot products, at a fraction of the cost).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from snapseg.geo.geometry import Pose2
from snapseg.geo.tiles import Tile


def similarity_maps(
    q_matching: Tensor, m_matching: Tensor, clip_negative: bool = True, map_valid: Tensor | None = None
) -> Tensor:
    """Per-query-point similarity maps ``relu(q_n . M[:, i, j])`` (plain dot products if not
    ``clip_negative``).

    q_matching (N, Cm) query matching features; m_matching (Cm, rows, cols) map matching features
    (both L2-normalised, 0 where invalid) -> (N, rows, cols) float32. With ``map_valid`` (rows, cols) bool,
    an unobserved cell reads, for each query point, that point's mean similarity over the observed cells
    (a constant: no gradient): no evidence either way, so a pose gains nothing and loses nothing by putting
    points there (0 would beat every learnt negative similarity; -1 would penalise the poses, the true one
    included, whose points see what the map did not).
    """
    m_matching = m_matching.float()
    if map_valid is not None:
        valid = map_valid.to(m_matching.device)
        m_matching = m_matching * valid  # invalid cells: similarity exactly 0 ...
    sim = torch.einsum("nc,chw->nhw", q_matching.float(), m_matching)
    if clip_negative:
        sim = torch.relu(sim)
    if map_valid is not None and not bool(valid.all()):
        with torch.no_grad():
            mean = sim.sum((1, 2)) / valid.sum().clamp(min=1)
        sim = sim + (~valid)[None] * mean[:, None, None]  # ... then the neutral value (an add: cheap backward)
    return sim


def _pixel_coords(poses: Pose2, pts: Tensor, tile: Tile) -> tuple[Tensor, Tensor]:
    """Pixel coordinates (x = u - 0.5, y = v - 0.5) of query points pts (V, 2) under poses (S,) -> (S, V) each.

    The tile's grid transform is folded into the pose so that each coordinate costs two fused ops.
    """
    c, s = torch.cos(poses.angle) / tile.cell, torch.sin(poses.angle) / tile.cell
    tx = (poses.t[:, 0] + tile.length / 2) / tile.cell - 0.5
    ty = (poses.t[:, 1] + tile.width / 2) / tile.cell - 0.5
    px, py = pts[None, :, 0], pts[None, :, 1]
    x = torch.addcmul(tx[:, None], c[:, None], px).addcmul_(-s[:, None], py)
    y = torch.addcmul(ty[:, None], s[:, None], px).addcmul_(c[:, None], py)
    return x, y


def _bilinear(flat: Tensor, base: Tensor | int, x: Tensor, y: Tensor, rows: int, cols: int) -> Tensor:
    """Border-clamped bilinear lookup (grid_sample align_corners=False, padding 'border') at pixel coords
    x, y (S, V) of maps stored row-major in ``flat`` at offsets ``base`` (V,) -> (S, V)."""
    xc, yc = x.clamp(0, cols - 1), y.clamp(0, rows - 1)
    x0, y0 = xc.floor(), yc.floor()
    wx, wy = xc.sub_(x0).to(flat.dtype), yc.sub_(y0).to(flat.dtype)
    x0, y0 = x0.long(), y0.long()
    dx = (x0 < cols - 1).long()
    dy = (y0 < rows - 1).long().mul_(cols)
    i = y0.mul_(cols).add_(x0).add_(base)
    j = i + dx
    top = torch.lerp(flat.take(i), flat.take(j), wx)
    bottom = torch.lerp(flat.take(i + dy), flat.take(j + dy), wx)  # take keeps its index for backward
    return torch.lerp(top, bottom, wy)


def footprint_valid(map_valid: Tensor, uv: Tensor) -> Tensor:
    """Whether every map cell with a non-zero bilinear weight at grid coordinates uv (..., 2) (u=col,
    v=row, cell centres at half-integers) is valid, and uv lies on the map -> (...) bool."""
    rows, cols = map_valid.shape
    x, y = uv[..., 0] - 0.5, uv[..., 1] - 0.5
    inside = (x >= -0.5) & (x < cols - 0.5) & (y >= -0.5) & (y < rows - 0.5)
    flat = map_valid.to(torch.float32).reshape(-1)
    return inside & (_bilinear(flat, 0, x.clone(), y.clone(), rows, cols) >= 1 - 1e-4)


def _score_chunk(
    sim_flat: Tensor,
    base: Tensor,
    weight: Tensor,
    x: Tensor,
    y: Tensor,
    rows: int,
    cols: int,
    valid_flat: Tensor | None,
    off_map: Tensor | None,
) -> Tensor:
    """Sum over points of weight[n] * bilinear(sim[n], (x, y)[s, n]) for one chunk of poses -> (S,).

    base (V,) offsets of each point's map in ``sim_flat``; valid_flat (rows*cols,) float map validity or None;
    off_map (V,) the values of points that fall off the map, or None (border clamp).
    """
    e = _bilinear(sim_flat, base, x, y, rows, cols)
    if valid_flat is None and off_map is None:
        return e @ weight
    inside = (x >= -0.5) & (x < cols - 0.5) & (y >= -0.5) & (y < rows - 0.5)
    if valid_flat is not None:
        footprint = _bilinear(valid_flat, 0, x, y, rows, cols) >= 1 - 1e-4  # corners with non-zero weight valid
        e = e * (inside & footprint)
    if off_map is not None:
        e = torch.where(inside, e, off_map)
    return e @ weight


def score_poses(
    sim: Tensor,
    q_points: Tensor,
    q_valid: Tensor,
    tile_T_q: Pose2,
    tile: Tile,
    chunk: int = 1024,
    map_valid: Tensor | None = None,
    off_map: Tensor | None = None,
) -> Tensor:
    """Featuremetric pose score E(T) = mean over valid query points n of bilinear(sim[n], grid(T p_n)).

    sim (N, rows, cols) per-point similarity maps (any scaling, e.g. times exp(tau)); q_points (N, 2)
    query gravity-frame xy (m); q_valid (N,) bool; tile_T_q Pose2 of batch (S,) (or ()) mapping query xy
    to tile xy -> (S,) scores (or () for an unbatched pose). Bilinear with border clamp (points outside
    the map read the clamped border, as the paper), unless ``off_map`` (N,) gives each point's value off
    the map (e.g. its mean similarity: no evidence either way). With ``map_valid`` (rows, cols) bool, a
    point instead contributes 0 unless it lies inside the map and every map cell of its bilinear footprint
    (non-zero weight) is valid; the mean still divides by the number of valid query points, so poses that
    push points off the map are penalised. Differentiable w.r.t. ``sim``; chunked over poses (``chunk``
    poses at a time bound the (chunk, N) int64 index tensors).
    """
    n, rows, cols = sim.shape
    single = tile_T_q.angle.dim() == 0
    poses = tile_T_q[None] if single else tile_T_q
    poses = poses.to(device=sim.device, dtype=torch.float32)
    idx = torch.nonzero(q_valid.to(sim.device), as_tuple=True)[0]
    pts = q_points.to(device=sim.device, dtype=torch.float32)[idx]  # (V, 2)
    base = idx * (rows * cols)
    weight = torch.full((idx.numel(),), 1.0 / max(1, idx.numel()), dtype=sim.dtype, device=sim.device)
    sim_flat = sim.reshape(-1)
    valid_flat = None
    if map_valid is not None:
        valid_flat = map_valid.to(device=sim.device, dtype=sim.dtype).reshape(-1)
    if off_map is not None:
        off_map = off_map.to(device=sim.device, dtype=sim.dtype)[idx]
    out = []
    for s in range(0, poses.shape[0], chunk):
        x, y = _pixel_coords(poses[s : s + chunk], pts, tile)  # (S_c, V) each
        out.append(_score_chunk(sim_flat, base, weight, x, y, rows, cols, valid_flat, off_map))
    scores = torch.cat(out) if out else sim.new_zeros(0)
    return scores[0] if single else scores


def kabsch_2d(q: Tensor, m: Tensor) -> Pose2:
    """Closed-form least-squares 2D rigid alignment ``m ~ R q + t``.

    q (..., K, 2) points in the query frame, m (..., K, 2) matching points in the tile frame ->
    tile_T_q Pose2 of batch (...): theta = atan2(sum(q_c x m_c), sum(q_c . m_c)), t = mu_m - R mu_q.
    Degenerate sets (coincident points) give theta = 0, never NaN.
    """
    mu_q, mu_m = q.mean(-2), m.mean(-2)
    qc, mc = q - mu_q[..., None, :], m - mu_m[..., None, :]
    cross = (qc[..., 0] * mc[..., 1] - qc[..., 1] * mc[..., 0]).sum(-1)
    dot = (qc * mc).sum((-2, -1))
    angle = torch.atan2(cross, dot)
    c, s = torch.cos(angle), torch.sin(angle)
    rot_mu_q = torch.stack([c * mu_q[..., 0] - s * mu_q[..., 1], s * mu_q[..., 0] + c * mu_q[..., 1]], -1)
    return Pose2(angle, mu_m - rot_mu_q)


def sample_correspondences(
    logits: Tensor, q_valid: Tensor, num: int, generator: torch.Generator | None = None
) -> tuple[Tensor, Tensor]:
    """Draw ``num`` iid (query point, map cell) pairs from p(n, cell) = 1/|V| * softmax_cells(logits[n]).

    Two-stage exact sampling: n uniform over the usable query points V (valid, with at least one finite
    logit; cells at -inf are never drawn), then the cell from row n's softmax. logits (N, rows, cols) ->
    (n (num,), cell (num,)) int64, cell flat over rows*cols. Draws of the same row share one
    ``torch.multinomial`` call, so the categorical never exceeds rows*cols categories.
    """
    n_pts, rows, cols = logits.shape
    usable = q_valid.to(logits.device) & (logits.reshape(n_pts, -1).amax(1) > -math.inf)
    valid_idx = torch.nonzero(usable, as_tuple=True)[0]
    if valid_idx.numel() == 0:
        raise ValueError("cannot sample correspondences: the query has no valid points")
    dev = logits.device
    pick = torch.randint(valid_idx.numel(), (num,), generator=generator, device=dev)
    counts = torch.bincount(pick, minlength=valid_idx.numel())
    rows_used = torch.nonzero(counts, as_tuple=True)[0]
    probs = torch.softmax(logits[valid_idx[rows_used]].reshape(rows_used.numel(), -1).float(), -1)
    cells = torch.multinomial(probs, int(counts.max()), replacement=True, generator=generator)  # (U, max)
    slot = torch.full_like(counts, -1)
    slot[rows_used] = torch.arange(rows_used.numel(), device=dev)
    order = torch.argsort(pick, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(pick)
    rank[order] = torch.arange(num, device=dev) - starts[pick[order]]
    return valid_idx[pick], cells[slot[pick], rank]


def sample_poses_ransac(
    sim: Tensor,
    q_points: Tensor,
    q_valid: Tensor,
    tile: Tile,
    num_poses: int,
    retries: int = 8,
    generator: torch.Generator | None = None,
) -> Pose2:
    """RANSAC-style pose hypotheses from 2-point minimal sets drawn from the similarity softmax.

    sim (N, rows, cols) logits (already temperature-scaled; cells at -inf are never drawn); q_points
    (N, 2) query gravity-frame xy (m); q_valid (N,) bool. Draws num_poses x retries x 2 correspondences (``sample_correspondences``); map
    points are the tile-frame centres of the drawn cells. Of the ``retries`` pairs of each pose it keeps
    the most distance-preserving one (ratio max(dq/dm, dm/dq) closest to 1; pairs that repeat a point
    or a cell count as worst) and solves it with
    ``kabsch_2d`` -> tile_T_q Pose2 of batch (num_poses,), float32. No gradient.
    """
    with torch.no_grad():
        n_pts, rows, cols = sim.shape
        n, cell = sample_correspondences(sim, q_valid, num_poses * retries * 2, generator)
        q = q_points.to(device=sim.device, dtype=torch.float32)[n]
        uv = torch.stack([(cell % cols).float() + 0.5, (cell // cols).float() + 0.5], -1)
        m = tile.grid_to_tile(uv)
        q, m = q.view(num_poses, retries, 2, 2), m.view(num_poses, retries, 2, 2)
        dq = (q[:, :, 0] - q[:, :, 1]).norm(dim=-1)
        dm = (m[:, :, 0] - m[:, :, 1]).norm(dim=-1)
        ratio = torch.maximum(dq / dm.clamp(min=1e-5), dm / dq.clamp(min=1e-5))
        # a pair with a repeated point or cell is degenerate (the official ratio would call it perfect)
        ratio = ratio.masked_fill(torch.minimum(dq, dm) < 1e-5, float("inf"))
        best = ratio.argmin(1)
        ar = torch.arange(num_poses, device=sim.device)
        return kabsch_2d(q[ar, best], m[ar, best])


def info_nce(scores: Tensor) -> Tensor:
    """InfoNCE over pose candidates: scores (..., S+1) with the GT at index 0 -> (...) -log_softmax[0]."""
    return -torch.log_softmax(scores, -1)[..., 0]


def _offsets(half_range: float, step: float) -> Tensor:
    n = int(round(half_range / step))
    return torch.arange(-n, n + 1, dtype=torch.float64) * step


def grid_offsets(
    xy_range: float = 4.0,
    xy_step: float = 0.2,
    deg_range: float = 5.0,
    deg_step: float = 0.25,
    center: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Pose2:
    """Regular offset poses, batch (A, X, Y): angle (radians) in [-deg_range, deg_range] deg, x and y in
    [-xy_range, xy_range] m, endpoints included (paper: 41 x 41 x 41), around ``center`` = (angle rad, x, y)."""
    a = torch.deg2rad(_offsets(deg_range, deg_step)) + center[0]
    x = _offsets(xy_range, xy_step)
    A, X, Y = torch.meshgrid(a, x + center[1], x + center[2], indexing="ij")
    return Pose2(A.float(), torch.stack([X, Y], -1).float())


def _refine(
    sim: Tensor,
    q_points: Tensor,
    q_valid: Tensor,
    tile: Tile,
    init: Pose2,
    offsets: Pose2,
    chunk: int,
    map_valid: Tensor | None,
) -> tuple[int, Pose2, Tensor]:
    """Score init @ offset for every offset (batch (A, X, Y)) -> (flat argmax, candidates (A*X*Y,), scores)."""
    flat = Pose2(offsets.angle.reshape(-1).to(sim.device), offsets.t.reshape(-1, 2).to(sim.device))
    init = init.to(device=sim.device, dtype=torch.float32)
    cands = Pose2(init.angle.expand(flat.shape), init.t.expand(*flat.shape, 2)) @ flat
    scores = score_poses(sim, q_points, q_valid, cands, tile, chunk=chunk, map_valid=map_valid)
    return int(scores.argmax()), cands, scores.view(offsets.shape)


def refine_on_grid(
    sim: Tensor,
    q_points: Tensor,
    q_valid: Tensor,
    tile: Tile,
    init: Pose2,
    xy_range: float = 4.0,
    xy_step: float = 0.2,
    deg_range: float = 5.0,
    deg_step: float = 0.25,
    chunk: int = 4096,
    map_valid: Tensor | None = None,
) -> tuple[Pose2, Tensor]:
    """Local exhaustive refinement around ``init`` (tile_T_q, batch ()).

    Candidates are ``init @ offset`` for the offsets of ``grid_offsets`` (applied on the right: in the
    query frame, i.e. rotation about the query camera). Each is scored with ``score_poses``. Returns the
    best pose (batch ()) and the (A, X, Y) score volume (rotation, x, y offsets). No gradient.
    """
    with torch.no_grad():
        off = grid_offsets(xy_range, xy_step, deg_range, deg_step)
        best, cands, vol = _refine(sim, q_points, q_valid, tile, init, off, chunk, map_valid)
        return cands[best], vol


def refine_coarse_to_fine(
    sim: Tensor,
    q_points: Tensor,
    q_valid: Tensor,
    tile: Tile,
    init: Pose2,
    xy_range: float = 4.0,
    xy_step: float = 0.2,
    deg_range: float = 5.0,
    deg_step: float = 0.25,
    factor: int = 4,
    chunk: int = 4096,
    map_valid: Tensor | None = None,
) -> tuple[Pose2, float]:
    """Two-level version of ``refine_on_grid`` on the same offset lattice at a fraction of the poses:
    the full range at ``factor`` x the steps, then +-one coarse step at the fine steps around the coarse
    optimum (paper ranges: 11^3 + 7^3 = 1,674 poses instead of 41^3 = 68,921). Offsets on the right of
    ``init``. Returns the best pose (batch ()) and its score. It can miss the optimum of the full grid
    when the score has several peaks closer than a coarse step. No gradient.
    """
    with torch.no_grad():
        off = grid_offsets(xy_range, xy_step * factor, deg_range, deg_step * factor)
        best, _, _ = _refine(sim, q_points, q_valid, tile, init, off, chunk, map_valid)
        center = (float(off.angle.reshape(-1)[best]), *(float(v) for v in off.t.reshape(-1, 2)[best]))
        off = grid_offsets(xy_step * (factor - 1), xy_step, deg_step * (factor - 1), deg_step, center)
        best, cands, vol = _refine(sim, q_points, q_valid, tile, init, off, chunk, map_valid)
        return cands[best], float(vol.reshape(-1)[best])
