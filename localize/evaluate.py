"""Single-image localization (and map-to-map alignment) against neural maps, and its evaluation loop.

Solvers, on the same matching maps:
- ``ransac``: similarity maps relu(q . M) scaled by exp(tau) -> ``num_poses`` RANSAC hypotheses sampled
  from the per-point softmax -> the best pose score E -> optional grid refinement (paper: +-4 m, +-5 deg
  at 0.2 m, 0.25 deg).
- ``voting``: exhaustive FFT voting over ``num_rotations`` x all translations (localize.voting) -> the
  same optional refinement.

Frames: a query's points are in its gravity frame; a map is in its tile frame; poses are ``tile_T_q``.
Modality variants of the map: ``multi`` (ground-level views + aerial), ``streetview`` (views only),
``aerial`` (aerial only). For map-to-map alignment, ``map_as_query`` turns a second map into a query
whose points are its cell centres in its own tile frame, so the same solvers give ``tile_T_tile2``.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from snapseg.data.dataset import DatasetReader, Query
from snapseg.data.tensors import ViewTensors, gt_pose, load_aerial, load_views
from snapseg.data.views import evenly_spaced, views_for_tile
from snapseg.geo.geometry import Pose2, Pose3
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

SOLVERS = ("ransac", "voting")  # neural-map solvers (SolverConfig, align)
BASELINES = ("sfm-sift",)  # solvers outside the neural-map path: localize.sfm_baseline (SfM+SIFT, pycolmap)
VARIANTS = {"multi": ("streetview", "aerial"), "streetview": ("streetview",), "aerial": ("aerial",)}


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


def align(
    query: QueryBEV, nmap: NeuralMap, config: SolverConfig, generator: torch.Generator | None = None
) -> Alignment:
    """Localize one query BEV in one neural map with ``config.solver``; returns tile_T_q."""
    t0 = time.perf_counter()
    with torch.no_grad():
        if not bool(query.valid.any()):
            raise ValueError("the query has no valid BEV points")
        observed = nmap.valid if config.mask_invalid_cells else None
        sim = similarity_maps(query.matching, nmap.matching, config.clip_negative_scores, observed)
        map_valid = nmap.valid if config.mask_out_of_map else None
        if config.solver == "ransac":
            logits = sim * math.exp(config.log_temperature)
            if observed is not None:
                logits = logits.masked_fill(~observed[None], -math.inf)
            cands = sample_poses_ransac(
                logits, query.points, query.valid, nmap.tile, config.num_poses, config.retries, generator
            )
            scores = score_poses(sim, query.points, query.valid, cands, nmap.tile, config.chunk, map_valid)
            best = int(scores.argmax())
            coarse, score = cands[best], float(scores[best])
        else:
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
            coarse = vote.pose
            score = float(score_poses(sim, query.points, query.valid, coarse, nmap.tile, map_valid=map_valid))
        pose = coarse
        if config.refine and config.coarse_to_fine:
            pose, score = refine_coarse_to_fine(
                sim,
                query.points,
                query.valid,
                nmap.tile,
                coarse,
                config.xy_range,
                config.xy_step,
                config.deg_range,
                config.deg_step,
                chunk=config.chunk,
                map_valid=map_valid,
            )
        elif config.refine:
            pose, vol = refine_on_grid(
                sim,
                query.points,
                query.valid,
                nmap.tile,
                coarse,
                config.xy_range,
                config.xy_step,
                config.deg_range,
                config.deg_step,
                config.chunk,
                map_valid,
            )
            score = float(vol.max())
    return Alignment(pose, score, coarse, time.perf_counter() - t0)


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


# --------------------------------------------------------------------------------------------
# synthetic matching pairs (tests and benchmarks)
# --------------------------------------------------------------------------------------------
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
    from snapseg.model import query_grid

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


# --------------------------------------------------------------------------------------------
# evaluation over a dataset
# --------------------------------------------------------------------------------------------
@dataclass(kw_only=True)
class QueryRecord:
    """One localized query. Errors of the final pose; poses in the tile frame (m, deg). Built by keywords."""

    query: str
    segment: str
    tile: str
    solver: str
    modality: str
    err_m: float
    err_deg: float
    closest_view_m: float  # distance from the query camera to the closest map-view camera
    closest_view_deg: float  # 3D angle between the optical axes of the query and that view
    platform: str
    gap_days: float  # |query time - median time of the map views| in days
    score: float
    seconds: float  # query BEV + solver (the map is built once per tile and variant: map_seconds)
    map_seconds: float
    pred_x: float
    pred_y: float
    pred_yaw_deg: float
    gt_x: float
    gt_y: float
    gt_yaw_deg: float
    # "trained" (the run's mapper), "random" (the frozen random-init control) or "imagenet" (the frozen mapper as
    # pretraining started it)
    mapper: str = "trained"
    sequence: int = 1  # sequence length asked for (--sequence; 1: single images)
    frames: int = 1  # frames the sequence query had (fewer than ``sequence`` where fewer precede the query)

    def to_row(self) -> dict:
        return asdict(self)

    @property
    def name(self) -> str:
        """Summary key: "<solver>-<modality>", prefixed "<mapper>-" for a control ("random-", "imagenet-") and
        suffixed "-seq<N>" for sequence queries of length N > 1."""
        seq = f"-seq{self.sequence}" if self.sequence > 1 else ""
        control = "" if self.mapper == "trained" else f"{self.mapper}-"
        return f"{control}{self.solver}-{self.modality}{seq}"


def closest_view(query_T_cam: Pose3, views_T_cam: Pose3) -> tuple[float, float]:
    """(distance m, angle deg) from a query camera (world_T_cam, batch ()) to the closest of the map
    view cameras (batch (V,)): the nearest camera centre, and the 3D angle between the two optical axes."""
    if views_T_cam.shape[0] == 0:
        return math.inf, 180.0
    d = (views_T_cam.t.double() - query_T_cam.t.double()).norm(dim=-1)
    i = int(d.argmin())
    cos = (views_T_cam.R[i, :, 2].double() @ query_T_cam.R[:, 2].double()).clamp(-1, 1)
    return float(d[i]), math.degrees(math.acos(float(cos)))


@dataclass
class EvalPlan:
    """What to evaluate: solver configs, modality variants, map view selection, split, query cap."""

    solvers: list[SolverConfig] = field(default_factory=lambda: [SolverConfig()])
    variants: list[str] = field(default_factory=lambda: ["multi"])
    split: str = "test"
    map_views: int = 20  # map views per tile (evenly spread over those near the tile)
    view_margin: float = 16.0  # metres around the tile where a map view's camera may stand
    min_view_overlap: float = 0.0  # share of a view's ground frustum inside the tile to map it (0: any)
    max_queries: int | None = None  # evenly spread subset of the split's queries
    sequence: int = 1  # frames per query: the query and those before it of its sequence (localize.sequences)


def select_queries(reader: DatasetReader, split: str, max_queries: int | None) -> list[Query]:
    ids = set(reader.splits.get(split, []))
    qs = [q for q in reader.queries() if q.segment in ids]
    if max_queries is not None and len(qs) > max_queries:
        qs = [qs[i] for i in np.linspace(0, len(qs) - 1, max_queries).round().astype(int)]
    return sorted(qs, key=lambda q: (q.segment, q.tile, q.id))


def chance_errors(
    records: list[QueryRecord], tiles: dict[tuple[str, str], Tile], draws: int = 1000, seed: int = 0
) -> dict[str, np.ndarray]:
    """The chance-level reference: for every distinct query of ``records``, ``draws`` poses drawn uniformly
    on its tile (position uniform over the rectangle, yaw uniform) -> per-draw arrays err_m, err_deg,
    closest_view_m, closest_view_deg, seconds (0), so that summaries over them are expected recalls/AUCs."""
    rng = np.random.default_rng(seed)
    first = {r.query: r for r in records}
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("err_m", "err_deg", "closest_view_m", "closest_view_deg")}
    for r in first.values():
        tile = tiles[(r.segment, r.tile)]
        x = rng.uniform(-tile.length / 2, tile.length / 2, draws)
        y = rng.uniform(-tile.width / 2, tile.width / 2, draws)
        yaw = rng.uniform(-180.0, 180.0, draws)
        cols["err_m"].append(np.hypot(x - r.gt_x, y - r.gt_y))
        cols["err_deg"].append(np.abs((yaw - r.gt_yaw_deg + 180.0) % 360.0 - 180.0))
        cols["closest_view_m"].append(np.full(draws, r.closest_view_m))
        cols["closest_view_deg"].append(np.full(draws, r.closest_view_deg))
    out = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    out["seconds"] = np.zeros_like(out["err_m"])
    return out


@dataclass
class TileMaps:
    """The neural maps of one tile, built once for all its queries: (map, build seconds) per modality variant
    the segment has the inputs of, and the poses (world_T_cam, batch (V,)) and times of their map views."""

    maps: dict[str, tuple[NeuralMap, float]]
    view_poses: Pose3
    view_times: np.ndarray


def _build_map(
    mapper, tile: Tile, views: ViewTensors | None, aerial, variant: str, device: torch.device
) -> tuple[NeuralMap, float] | None:
    """The map of one modality variant and its build seconds; None if the segment lacks one of its inputs."""
    need = VARIANTS[variant]
    if ("streetview" in need and views is None) or ("aerial" in need and aerial is None):
        return None
    t0 = time.perf_counter()
    with torch.no_grad():
        nm = mapper.build_map(
            tile, _to(views, device) if "streetview" in need else None, aerial if "aerial" in need else None
        )
    return nm, time.perf_counter() - t0


def tile_maps(
    reader: DatasetReader, mapper, plan: EvalPlan, segment_id: str, tile_id: str, device: torch.device, on_map=None
) -> TileMaps:
    """Load a tile's map views (``plan.map_views`` evenly spread over those near it) and aerial image once, and
    build the map of each of ``plan.variants`` (``on_map(segment_id, tile_id, variant, nmap)`` for each)."""
    seg = reader.segment(segment_id)
    tile = seg.tile(tile_id).tile
    picks = evenly_spaced(views_for_tile(seg, tile, plan.view_margin, plan.min_view_overlap), plan.map_views)
    views = load_views(reader, [seg.views[i] for i in picks], f"segment {seg.id}") if picks else None
    aerial = load_aerial(reader, seg.aerial[0]) if seg.aerial else None
    view_poses = Pose3.from_matrix(
        torch.as_tensor(np.stack([seg.views[i].world_T_cam for i in picks]))
        if picks
        else torch.zeros(0, 4, 4, dtype=torch.float64)
    )
    view_times = np.array([seg.views[i].time for i in picks], np.float64)
    maps: dict[str, tuple[NeuralMap, float]] = {}
    for v in plan.variants:
        built = _build_map(mapper, tile, views, aerial, v, device)
        if built is None:
            continue
        maps[v] = built
        if on_map is not None:
            on_map(segment_id, tile_id, v, built[0])
    return TileMaps(maps, view_poses, view_times)


def _query_truth(reader: DatasetReader, q: Query, maps: TileMaps) -> tuple[ViewTensors, Pose2, dict]:
    """A query's image tensors, its ground-truth tile_T_q and the record fields shared by all its variants and
    solvers (closest map view, time gap to the map views' median time, or the aerial image's without views)."""
    seg = reader.segment(q.segment)
    qv = load_views(reader, [q.view], f"query {q.id}")
    gt = gt_pose(seg.tile(q.tile).tile, qv)
    dist, ang = closest_view(qv.world_T_cam.to(torch.float64)[0], maps.view_poses)
    times = maps.view_times
    ref_time = float(np.median(times)) if times.size else (seg.aerial[0].time if seg.aerial else q.view.time)
    shared = dict(
        query=q.id,
        segment=q.segment,
        tile=q.tile,
        closest_view_m=dist,
        closest_view_deg=ang,
        platform=q.view.platform,
        gap_days=abs(q.view.time - ref_time) / 86400.0,
        gt_x=float(gt.t[0]),
        gt_y=float(gt.t[1]),
        gt_yaw_deg=math.degrees(float(gt.angle)),
    )
    return qv, gt, shared


def _query_bev(mapper, qv: ViewTensors, device: torch.device) -> tuple[QueryBEV, float]:
    """The query BEV and its build seconds."""
    t0 = time.perf_counter()
    with torch.no_grad():
        qb = mapper.build_query(_to(qv, device))
    return qb, time.perf_counter() - t0


def _solve(qb: QueryBEV, nm: NeuralMap, cfg: SolverConfig, query_index: int, gt: Pose2) -> dict:
    """Align a query BEV in a map with one solver (seeded by ``cfg.seed + query_index``) -> its record fields."""
    g = torch.Generator(device=nm.matching.device).manual_seed(cfg.seed + query_index)
    res = align(qb, nm, cfg, g)
    pose = res.pose.to("cpu")
    dt, dr = pose.error(gt)
    return dict(
        solver=cfg.solver,
        err_m=float(dt),
        err_deg=float(dr),
        score=res.score,
        solver_seconds=res.seconds,
        pred_x=float(pose.t[0]),
        pred_y=float(pose.t[1]),
        pred_yaw_deg=math.degrees(float(pose.angle)),
    )


def _sequence_bev(
    reader: DatasetReader,
    mapper,
    frames: list[Query],
    qv: ViewTensors,
    device: torch.device,
    cache: dict[str, tuple[QueryBEV, float]],
) -> tuple[QueryBEV, float]:
    """The fused query BEV of a sequence query (``frames``, the query last, its tensors ``qv``) in the last
    frame's gravity frame, and its seconds: every frame's BEV build (``cache``d by query id, but counted for
    every sequence it is part of) plus the fusion."""
    from .sequences import frames_world_T_cam, fuse_queries, relative_poses

    bevs, seconds = [], 0.0
    for f in frames:
        if f.id not in cache:
            fv = qv if f is frames[-1] else load_views(reader, [f.view], f"query {f.id}")
            cache[f.id] = _query_bev(mapper, fv, device)
        bevs.append(cache[f.id][0])
        seconds += cache[f.id][1]
    t0 = time.perf_counter()
    cfg = getattr(mapper, "config", None)
    with torch.no_grad():
        fused = fuse_queries(
            bevs,
            relative_poses(frames_world_T_cam(frames)),
            getattr(cfg, "query_cell", None),
            getattr(mapper, "match", None),
        )
    return fused, seconds + time.perf_counter() - t0


def _localize_query(
    reader: DatasetReader,
    mapper,
    plan: EvalPlan,
    q: Query,
    query_index: int,
    maps: TileMaps,
    device: torch.device,
    mapper_name: str,
    frames: list[Query] | None = None,
    cache: dict | None = None,
) -> Iterator[QueryRecord]:
    """The records of one query: its BEV (built once, if any variant has a map; with ``frames``, the fused BEV
    of that sequence, the query last) aligned in the map of every variant by every solver, in the order of
    ``plan.variants`` then ``plan.solvers``."""
    qv, gt, shared = _query_truth(reader, q, maps)
    seq = dict(sequence=plan.sequence, frames=len(frames) if frames else 1)
    bev = None
    for v in plan.variants:
        if v not in maps.maps:
            continue
        nm, map_sec = maps.maps[v]
        if bev is None:
            bev = (
                _query_bev(mapper, qv, device)
                if plan.sequence == 1
                else _sequence_bev(reader, mapper, frames, qv, device, cache if cache is not None else {})
            )
        qb, q_sec = bev
        for cfg in plan.solvers:
            solved = _solve(qb, nm, cfg, query_index, gt)
            seconds = q_sec + solved.pop("solver_seconds")
            yield QueryRecord(
                **shared, **solved, modality=v, seconds=seconds, map_seconds=map_sec, mapper=mapper_name, **seq
            )


def evaluate(
    reader: DatasetReader, mapper, plan: EvalPlan, progress=None, on_map=None, mapper_name: str = "trained"
) -> Iterator[QueryRecord]:
    """Localize every selected query of ``plan.split`` with every solver and modality variant.

    ``mapper`` satisfies the NeuralMapper contract (``build_map(tile, views, aerial)``,
    ``build_query(view)``, ``config.modalities``). Maps are built once per (tile, variant) (:func:`tile_maps`;
    the queries come sorted by tile), a query's BEV once per query. Queries whose segment lacks a variant's
    modality are skipped for that variant. ``progress`` is called once per query; ``on_map(segment_id,
    tile_id, variant, nmap)`` once per built map. Yields records as they are computed, tagged with
    ``mapper_name``. With ``plan.sequence`` N > 1 each query is the sequence of it and the N-1 queries
    before it of its capture sequence, segment and tile (:func:`localize.sequences.sequence_frames`, among all
    the dataset's queries, not only the selected ones), fused into one query BEV.
    """
    for v in plan.variants:
        if v not in VARIANTS:
            raise ValueError(f"unknown modality variant {v!r}; choose from {sorted(VARIANTS)}")
    if plan.sequence < 1:
        raise ValueError(f"plan.sequence must be >= 1, not {plan.sequence}")
    queries = select_queries(reader, plan.split, plan.max_queries)
    device = next(iter(mapper.parameters()), torch.zeros(0)).device
    seqs: dict[tuple[str, str, str], list[Query]] = {}  # (segment, tile, sequence) -> all its queries
    if plan.sequence > 1:
        from .sequences import sequence_frames

        for f in reader.queries():
            seqs.setdefault((f.segment, f.tile, f.view.sequence), []).append(f)
    by_tile = itertools.groupby(enumerate(queries), key=lambda iq: (iq[1].segment, iq[1].tile))
    for (segment_id, tile_id), group in by_tile:
        maps = tile_maps(reader, mapper, plan, segment_id, tile_id, device, on_map)
        cache: dict[str, tuple[QueryBEV, float]] = {}  # frame BEVs of this tile's sequence queries
        for qi, q in group:
            frames = None
            if plan.sequence > 1:
                frames = sequence_frames(seqs.get((q.segment, q.tile, q.view.sequence), []), q, plan.sequence)
            yield from _localize_query(reader, mapper, plan, q, qi, maps, device, mapper_name, frames, cache)
            if progress is not None:
                progress()


def _to(views: ViewTensors, device: torch.device) -> ViewTensors:
    if device.type == "cpu":
        return views
    return ViewTensors(views.images.to(device), views.cameras.to(device), views.world_T_cam.to(device), views.times)
