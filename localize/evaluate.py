"""The evaluation loop: every selected query of a split localized in its tile's maps by every solver.

Modality variants of the map: ``multi`` (ground-level views + aerial), ``streetview`` (views only),
``aerial`` (aerial only). A tile's inputs are gathered once (:func:`snapseg.data.tile_inputs.tile_inputs`:
its map views, its queries' views, its aerial image), its map once from all of them, each variant's map
fused from that map's planes (:func:`variant_maps`), a query's BEV once per query; the solvers are
localize.solvers', the records localize.records'.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from snapseg.data.dataset import DatasetReader, Query
from snapseg.data.tensors import ViewTensors, gt_pose
from snapseg.data.tile_inputs import TileInputs, ViewSelection, tile_inputs
from snapseg.geo.geometry import Pose2
from snapseg.infra.errors import InputError
from snapseg.model import NeuralMap, QueryBEV

from .records import QueryRecord, closest_view
from .sequences import frames_world_T_cam, fuse_queries, relative_poses, sequence_frames
from .solvers import SolverConfig, estimate_pose

BASELINES = ("sfm-sift",)  # solvers outside the neural-map path: localize.sfm.baseline (SfM+SIFT, pycolmap)
VARIANTS = {"multi": ("streetview", "aerial"), "streetview": ("streetview",), "aerial": ("aerial",)}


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
    map_cell: float | None = None  # cell of the maps, metres (None: each tile's own)


def select_queries(reader: DatasetReader, split: str, max_queries: int | None) -> list[Query]:
    ids = set(reader.splits.get(split, []))
    qs = [q for q in reader.queries() if q.segment in ids]
    if max_queries is not None and len(qs) > max_queries:
        qs = [qs[i] for i in np.linspace(0, len(qs) - 1, max_queries).round().astype(int)]
    return sorted(qs, key=lambda q: (q.segment, q.tile, q.id))


def view_selection(plan: EvalPlan) -> ViewSelection:
    """The map views of a tile: ``plan.map_views`` evenly spread over those near it."""
    return ViewSelection(plan.view_margin, plan.min_view_overlap, plan.map_views)


def variant_inputs(variants: Sequence[str]) -> tuple[str, ...]:
    """The inputs (modalities) the maps of ``variants`` are built from, in snapseg's order."""
    need = {m for v in variants for m in VARIANTS[v]}
    return tuple(m for m in ("streetview", "aerial") if m in need)


@dataclass
class TileMaps:
    """The neural maps of one tile, built once for all its queries: (map, build seconds) per modality variant
    the segment has the inputs of, and the tile's inputs (map views with their poses and times, the queries'
    views, the aerial image)."""

    maps: dict[str, tuple[NeuralMap, float]]
    inputs: TileInputs


def variant_maps(
    mapper, inputs: TileInputs, variants: Sequence[str], device: torch.device
) -> dict[str, tuple[NeuralMap, float]]:
    """(map, build seconds) of each of ``variants`` whose inputs the segment has. One map is built from every
    input the variants need; each variant's map is fused from its planes (:meth:`NeuralMapper.map_of`, the same
    map as a build from its inputs alone), so the encoders run once per tile. The seconds are the build's."""
    have = {"streetview": inputs.has_views, "aerial": inputs.has_aerial}
    todo = [v for v in variants if all(have[m] for m in VARIANTS[v])]
    need = {m for v in todo for m in VARIANTS[v]}
    if not todo:
        return {}
    t0 = time.perf_counter()
    with torch.no_grad():
        full = mapper.build_map(
            inputs.tile,
            views_to(inputs.views, device) if "streetview" in need else None,
            inputs.aerial if "aerial" in need else None,
        )
        seconds = time.perf_counter() - t0
        return {v: (full if set(VARIANTS[v]) == need else mapper.map_of(full, VARIANTS[v]), seconds) for v in todo}


def tile_maps(
    reader: DatasetReader,
    mapper,
    plan: EvalPlan,
    segment_id: str,
    tile_id: str,
    device: torch.device,
    on_map=None,
    queries: Sequence[Query] = (),
) -> TileMaps:
    """Gather a tile's inputs once (``plan.map_views`` evenly spread over the views near it, the aerial image, the
    views of ``queries``) and build the map of each of ``plan.variants`` (:func:`variant_maps`; ``on_map(segment_id,
    tile_id, variant, nmap)`` for each)."""
    inputs = tile_inputs(
        reader, segment_id, tile_id, view_selection(plan), variant_inputs(plan.variants), queries=queries
    )
    if plan.map_cell is not None:
        try:
            inputs = replace(inputs, tile=replace(inputs.tile, cell=plan.map_cell))
        except ValueError as e:
            raise InputError("--map-cell", f"{plan.map_cell} m for tile {segment_id}/{tile_id}: {e}") from None
    maps = variant_maps(mapper, inputs, plan.variants, device)
    if on_map is not None:
        for v, (nm, _) in maps.items():
            on_map(segment_id, tile_id, v, nm)
    return TileMaps(maps, inputs)


def query_truth(q: Query, inputs: TileInputs) -> tuple[ViewTensors, Pose2, dict]:
    """A query's image tensors (``inputs.query_views``), its ground-truth tile_T_q and the record fields shared
    by all its variants and solvers (closest map view, time gap to the map views' median time, or the aerial
    image's without views)."""
    qv = inputs.query_views[q.id]
    gt = gt_pose(inputs.tile, qv)
    dist, ang = closest_view(qv.world_T_cam.to(torch.float64)[0], inputs.view_poses)
    times = inputs.view_times
    if times.size:
        ref_time = float(np.median(times))
    else:
        ref_time = inputs.aerial_time if inputs.aerial_time is not None else q.view.time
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


def query_bev(mapper, qv: ViewTensors, device: torch.device) -> tuple[QueryBEV, float]:
    """The query BEV and its build seconds."""
    t0 = time.perf_counter()
    with torch.no_grad():
        qb = mapper.build_query(views_to(qv, device))
    return qb, time.perf_counter() - t0


def solve(qb: QueryBEV, nm: NeuralMap, cfg: SolverConfig, query_index: int, gt: Pose2) -> dict:
    """Align a query BEV in a map with one solver (seeded by ``cfg.seed + query_index``) -> its record fields."""
    g = torch.Generator(device=nm.matching.device).manual_seed(cfg.seed + query_index)
    res = estimate_pose(qb, nm, cfg, g)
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


def sequence_bev(
    mapper,
    frames: list[Query],
    inputs: TileInputs,
    device: torch.device,
    cache: dict[str, tuple[QueryBEV, float]],
) -> tuple[QueryBEV, float]:
    """The fused query BEV of a sequence query (``frames``, the query last, their views in
    ``inputs.query_views``) in the last frame's gravity frame, and its seconds: every frame's BEV build
    (``cache``d by query id, but counted for every sequence it is part of) plus the fusion."""
    bevs, seconds = [], 0.0
    for f in frames:
        if f.id not in cache:
            cache[f.id] = query_bev(mapper, inputs.query_views[f.id], device)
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


def localize_query(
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
    qv, gt, shared = query_truth(q, maps.inputs)
    seq = dict(sequence=plan.sequence, frames=len(frames) if frames else 1)
    bev = None
    for v in plan.variants:
        if v not in maps.maps:
            continue
        nm, map_sec = maps.maps[v]
        if bev is None:
            bev = (
                query_bev(mapper, qv, device)
                if plan.sequence == 1
                else sequence_bev(mapper, frames, maps.inputs, device, cache if cache is not None else {})
            )
        qb, q_sec = bev
        for cfg in plan.solvers:
            solved = solve(qb, nm, cfg, query_index, gt)
            seconds = q_sec + solved.pop("solver_seconds")
            yield QueryRecord(
                **shared, **solved, modality=v, seconds=seconds, map_seconds=map_sec, mapper=mapper_name, **seq
            )


def check_plan(plan: EvalPlan) -> None:
    for v in plan.variants:
        if v not in VARIANTS:
            raise ValueError(f"unknown modality variant {v!r}; choose from {sorted(VARIANTS)}")
    if plan.sequence < 1:
        raise ValueError(f"plan.sequence must be >= 1, not {plan.sequence}")


def sequences_of(reader: DatasetReader) -> dict[tuple[str, str, str], list[Query]]:
    """(segment, tile, capture sequence) -> all the dataset's queries of it, in the dataset's order."""
    seqs: dict[tuple[str, str, str], list[Query]] = {}
    for f in reader.queries():
        seqs.setdefault((f.segment, f.tile, f.view.sequence), []).append(f)
    return seqs


def evaluate(
    reader: DatasetReader, mapper, plan: EvalPlan, progress=None, on_map=None, mapper_name: str = "trained"
) -> Iterator[QueryRecord]:
    """Localize every selected query of ``plan.split`` with every solver and modality variant.

    ``mapper`` satisfies the NeuralMapper contract (``build_map(tile, views, aerial)``, ``build_query(view)``,
    ``map_of(map, modalities)``, ``config.modalities``). A tile's map is built once (:func:`tile_maps`; the
    queries come sorted by tile), a query's BEV once per query. Queries whose segment lacks a variant's
    modality are skipped for that variant. ``progress`` is called once per query; ``on_map(segment_id,
    tile_id, variant, nmap)`` once per variant's map. Yields records as they are computed, tagged with
    ``mapper_name``. With ``plan.sequence`` N > 1 each query is the sequence of it and the N-1 queries
    before it of its capture sequence, segment and tile (:func:`localize.sequences.sequence_frames`, among all
    the dataset's queries, not only the selected ones), fused into one query BEV.
    """
    check_plan(plan)
    queries = select_queries(reader, plan.split, plan.max_queries)
    device = next(iter(mapper.parameters()), torch.zeros(0)).device
    seqs = sequences_of(reader) if plan.sequence > 1 else {}
    by_tile = itertools.groupby(enumerate(queries), key=lambda iq: (iq[1].segment, iq[1].tile))
    for (segment_id, tile_id), group in by_tile:
        group = list(group)
        frames = {
            q.id: sequence_frames(seqs.get((q.segment, q.tile, q.view.sequence), []), q, plan.sequence)
            for _, q in group
            if plan.sequence > 1
        }
        needed = [q for _, q in group] + [f for fs in frames.values() for f in fs]
        maps = tile_maps(reader, mapper, plan, segment_id, tile_id, device, on_map, needed)
        cache: dict[str, tuple[QueryBEV, float]] = {}  # frame BEVs of this tile's sequence queries
        for qi, q in group:
            yield from localize_query(mapper, plan, q, qi, maps, device, mapper_name, frames.get(q.id), cache)
            if progress is not None:
                progress()


def views_to(views: ViewTensors, device: torch.device) -> ViewTensors:
    """``views`` on ``device`` (the same object on the CPU)."""
    if device.type == "cpu":
        return views
    return ViewTensors(views.images.to(device), views.cameras.to(device), views.world_T_cam.to(device), views.times)
