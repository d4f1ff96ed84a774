"""Sequence queries: the query BEVs of consecutive frames fused into one query, localized as one rigid body.

A sequence query of length N is a query and the N-1 frames before it in time of the same capture sequence
(``View.sequence``) among the dataset's queries of the same segment and tile (fewer when fewer exist).
Each frame's query BEV lives in its own gravity frame; :func:`relative_poses` gives ``last_T_i`` =
gravity(last)^-1 @ gravity(frame i) (3-DoF: yaw and xy of the gravity frames), and :func:`fuse_queries`
resamples every frame onto one grid in the LAST frame's gravity frame and pools them cell-wise by max over
the frames that see the cell (validity = any), the fusion of the map's modalities. The solvers then
localize the fused query as one rigid body; its pose is the last frame's.

The fused grid is the last frame's query grid (its points first, in their order) extended by the cells of
the same lattice (cell centres at half-integer multiples of the cell) that only earlier frames see. The
extension is the point of a sequence: earlier frames add ground the last one does not see (behind and
beside it), which is what makes a sequence more distinctive than its last image. Each fused cell reads
each frame at the frame's own grid cell containing the cell centre (nearest neighbour, no blur: a feature
is moved, never mixed with its neighbours, at the cost of up to half a cell of resampling error for
rotated frames).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from snapseg.data.dataset import Query
from snapseg.geo.geometry import Pose2, Pose3, gravity_frame
from snapseg.model import QueryBEV


def sequence_frames(queries: Sequence[Query], query: Query, n: int) -> list[Query]:
    """The frames of ``query``'s sequence query of length ``n``: the ``n - 1`` queries of ``queries`` before it
    in time (ties broken by id) of the same segment, tile and view.sequence, then ``query`` itself; fewer
    when fewer exist. Ordered by time, the query last."""
    if n < 1:
        raise ValueError(f"a sequence has at least one frame, not {n}")
    key = (query.view.time, query.id)
    before = [
        f
        for f in queries
        if f.segment == query.segment
        and f.tile == query.tile
        and f.view.sequence == query.view.sequence
        and (f.view.time, f.id) < key
    ]
    before.sort(key=lambda f: (f.view.time, f.id))
    return (before[len(before) - (n - 1) :] if n > 1 else []) + [query]


def relative_poses(world_T_cam: Pose3) -> Pose2:
    """Frames' camera poses (batch (N,), OpenCV) -> ``last_T_i`` (batch (N,), float64): gravity frame of frame
    i in the gravity frame of the last frame, 3-DoF (yaw and xy; the last one is the identity)."""
    world_T_grav = gravity_frame(Pose3(world_T_cam.R.double(), world_T_cam.t.double())).to_pose2()
    last = world_T_grav[-1]
    rel = last.inverse() @ world_T_grav
    return Pose2(rel.angle.clone(), rel.t.clone())


def _lattice(points: Tensor, cell: float, what: str) -> Tensor:
    """(N, 2) xy on the cell lattice (centres at (k + 0.5) cell) -> (N, 2) int64 k; raises off the lattice."""
    k = points.double() / cell - 0.5
    r = k.round()
    if len(points) and float((k - r).abs().max()) > 1e-3:
        raise ValueError(f"{what}: query points are not on a lattice of cell {cell:g} m (centres at (k + 0.5) cell)")
    return r.long()


class _Lookup:
    """Lattice index (kx, ky) -> point index of one frame (-1 where the frame has no point)."""

    def __init__(self, k: Tensor):
        self.lo = k.min(0).values if len(k) else torch.zeros(2, dtype=torch.long)
        span = (k.max(0).values - self.lo + 1) if len(k) else torch.zeros(2, dtype=torch.long)
        self.w, self.h = int(span[0]), int(span[1])
        self.table = torch.full((self.w * self.h,), -1, dtype=torch.long)
        rel = k - self.lo
        self.table[rel[:, 1] * self.w + rel[:, 0]] = torch.arange(len(k))

    def __call__(self, k: Tensor) -> Tensor:
        rel = k - self.lo
        inside = (rel[:, 0] >= 0) & (rel[:, 0] < self.w) & (rel[:, 1] >= 0) & (rel[:, 1] < self.h)
        out = torch.full((len(k),), -1, dtype=torch.long)
        out[inside] = self.table[rel[inside, 1] * self.w + rel[inside, 0]]
        return out


def infer_cell(points: Tensor) -> float:
    """The lattice cell of query points (the smallest spacing of their distinct x coordinates)."""
    x = torch.unique(points[:, 0].double())
    if len(x) < 2:
        raise ValueError("cannot infer the query cell from fewer than two distinct x coordinates; pass cell")
    return float((x[1:] - x[:-1]).min())


def _pool(values: list[Tensor], valid: Tensor, fallback: Tensor) -> Tensor:
    """Max over frames (F, M, C) where valid (F, M); ``fallback`` (M, C) where no frame is valid."""
    stack = torch.stack(values)
    pooled = stack.masked_fill(~valid[..., None], -torch.inf).amax(0)
    return torch.where(valid.any(0)[:, None], pooled, fallback)


def extension_cells(bevs: Sequence[QueryBEV], rel: Pose2, k_last: Tensor, cell: float) -> Tensor:
    """Lattice cells (M, 2) int64 outside the last frame's grid ``k_last`` that an earlier frame sees validly
    (the cell containing each of its moved valid points, and their neighbours: no rotation holes), row-major
    (y, then x)."""
    near = torch.stack(torch.meshgrid(torch.arange(-1, 2), torch.arange(-1, 2), indexing="xy"), -1).reshape(-1, 2)
    cand = []
    for i, b in enumerate(bevs[:-1]):
        seen = b.points.cpu()[b.valid.cpu()].double()
        base = torch.floor(rel[i].transform(seen) / cell).long()  # the cell containing each moved point
        cand.append((base[:, None] + near[None]).reshape(-1, 2))  # and its neighbours: no rotation holes
    cand = torch.unique(torch.cat(cand), dim=0)
    own = _Lookup(k_last)(cand) >= 0
    cand = cand[~own]
    return cand[torch.as_tensor(np.lexsort((cand[:, 0].numpy(), cand[:, 1].numpy())), dtype=torch.long)]


def frame_reads(
    bevs: Sequence[QueryBEV], rel: Pose2, frame_k: list[Tensor], target: Tensor, cell: float
) -> tuple[list[Tensor], Tensor]:
    """Where each frame reads each target cell: per frame the point index (clamped to 0 where it has none),
    and (F, M) whether that point exists and is valid."""
    centres = (target.double() + 0.5) * cell  # in the last frame's gravity frame
    idx, ok = [], []
    for i, b in enumerate(bevs):
        k_i = torch.floor(rel[i].inverse().transform(centres) / cell).long()
        j = _Lookup(frame_k[i])(k_i)
        idx.append(j.clamp_min(0))
        ok.append((j >= 0) & b.valid.cpu()[j.clamp_min(0)])
    return idx, torch.stack(ok)


def fuse_queries(
    bevs: Sequence[QueryBEV],
    last_T_frame: Pose2,
    cell: float | None = None,
    match: Callable[[Tensor, Tensor], Tensor] | None = None,
    extend: bool = True,
) -> QueryBEV:
    """Fuse the query BEVs of a sequence (the last one is the reference) into one query in the LAST frame's
    gravity frame.

    ``bevs[i]``: points (N_i, 2) in frame i's gravity frame on a lattice of ``cell`` metres (inferred from the
    last frame's points if None); ``last_T_frame`` (batch (len(bevs),)): frame i's gravity frame in the last
    one's (:func:`relative_poses`). The fused points are the last frame's, in its order, then (``extend``) the
    lattice cells outside it that an earlier frame sees validly, row-major (y, then x). A fused cell's features
    are the max over the frames whose grid cell containing it is valid (where none is, a cell of the last
    frame's grid keeps the last frame's features); valid = any. Matching features are
    ``match(features, valid)`` (the mapper's head, as for maps) if given, else the matching features pooled
    the same way (not renormalised). N copies of one frame with identity poses give that frame's query.
    """
    if not bevs:
        raise ValueError("fuse_queries needs at least one query BEV")
    if last_T_frame.shape != (len(bevs),):
        raise ValueError(f"expected {len(bevs)} relative poses, got batch {tuple(last_T_frame.shape)}")
    last = bevs[-1]
    device = last.points.device
    cell = infer_cell(last.points.cpu()) if cell is None else float(cell)
    rel = Pose2(last_T_frame.angle.double().cpu(), last_T_frame.t.double().cpu())
    frame_k = [_lattice(b.points.cpu(), cell, f"frame {i}") for i, b in enumerate(bevs)]
    k_last = frame_k[-1]
    target = k_last
    if extend and len(bevs) > 1:
        target = torch.cat([k_last, extension_cells(bevs, rel, k_last, cell)])
    idx, ok = frame_reads(bevs, rel, frame_k, target, cell)
    valid = ok.any(0)
    keep = torch.ones(len(target), dtype=torch.bool)
    keep[len(k_last) :] = valid[len(k_last) :]  # extension cells: only where some frame sees them
    n_out = int(keep.sum())
    sel = torch.nonzero(keep, as_tuple=True)[0]
    ok, valid = ok[:, sel].to(device), valid[sel].to(device)
    idx = [j[sel].to(device) for j in idx]

    def fallback(x: Tensor) -> Tensor:
        out = x.new_zeros(n_out, x.shape[1])
        out[: len(k_last)] = x
        return out

    features = _pool([b.features[j] for b, j in zip(bevs, idx)], ok, fallback(last.features))
    if match is not None:
        matching = match(features, valid)
    else:
        matching = _pool([b.matching[j] for b, j in zip(bevs, idx)], ok, fallback(last.matching))
    points = torch.cat([last.points, (target[sel[len(k_last) :]].double() + 0.5).mul(cell).to(last.points)])
    return QueryBEV(points.to(device), features, valid, matching)


def frames_world_T_cam(frames: Sequence[Query]) -> Pose3:
    """The frames' world_T_cam (batch (N,), float64) from the dataset records."""
    return Pose3.from_matrix(torch.as_tensor(np.stack([f.view.world_T_cam for f in frames]), dtype=torch.float64))
