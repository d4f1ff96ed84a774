"""Tile layout: an imported capture -> tiles along the camera trajectory, area-disjoint splits, queries.

1. **Trajectories.** The views of each (capture, sequence), ordered by time then id; camera centres closer
   than ``min_step`` m to the previous kept one are dropped (a stationary vehicle).
2. **Tiles.** Every ``spacing`` m of arc length along each trajectory, a ``length`` x ``width`` m tile centred
   on it, its +x along the direction of travel. A station within ``spacing / 2`` m of an existing tile
   centre with a parallel or opposite heading (within 30 degrees) is the same street seen again: skipped.
3. **Area blocks and splits.** Each trajectory is cut into blocks of ``block`` m of arc length; a seeded
   draw gives whole blocks to train / val / test in the ``fractions``. A train or val tile whose footprint
   intersects a tile of a later split (val, test) is dropped, so no test tile overlaps a training tile.
   **Small captures**: when the default block (256 m; ``block`` None) leaves a split asked for without a tile,
   the block becomes a whole number of tile spacings, and the seed one of ``SEED_TRIES`` from ``seed`` on,
   chosen to serve the later stages best (train, then every split, then the most train tiles:
   :func:`shorter_layout`); one note says so and which flags reproduce it. An explicit ``block`` is kept
   and the note suggests one. A straight trajectory needs :func:`min_tiles` tiles (5 of 64 m every 32 m)
   for three splits.
4. **Segments.** One segment per block, holding its tiles, every view whose camera centre lies within
   ``view_margin`` m of one of its tiles, and all the capture's point files (the rasterizer keeps only points
   inside tiles), plus the imported point files that cover one of its tiles.
5. **Queries.** Where a segment's views come from several captures, the views of the captures other than
   the one with most views (on a tie, the earliest), whose camera centre lies inside a tile, are its queries. With one capture,
   every ``query_every``-th such frame is held out as a query. A query view is never a map view anywhere.
   Each query is paired with the tile containing its camera centre whose centre is nearest.

Orthophotos and imported point files (``snapseg import points``) recorded in the capture are re-attached to
the new segments (the point files to those whose tiles they cover); old rasters are removed, since
they belong to the old tiles. Frames: local metres of the dataset (snapseg.geo.georef), z up.
"""

from __future__ import annotations

import argparse
import math
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from snapseg.data.capture import Capture
from snapseg.data.dataset import SPLITS, DatasetReader, DatasetWriter, Query, Segment, TileRecord, View
from snapseg.geo.tiles import Tile
from snapseg.infra.atomic import atomic_dir, write_json
from snapseg.infra.errors import InputError
from snapseg.infra.progress import log
from snapseg.infra.settings import add_settings_arguments, resolve

from .orthophoto import attach
from .points import attach_points

DEFAULT_BLOCK = 256.0  # m of trajectory per block when --block is not given


@dataclass(frozen=True)
class LayoutConfig:
    length: float = 64.0  # tile extent along travel, m
    width: float = 16.0  # tile extent across travel, m
    cell: float = 0.2  # cell size, m
    spacing: float = 32.0  # distance between tile centres along travel, m (or --overlap)
    # length of trajectory given whole to one split, m (default: 256, shorter for a small capture, see
    # docs/import.md)
    block: float | None = None
    fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)  # train,val,test shares of the blocks
    view_margin: float = 8.0  # a segment holds the views within this distance of its tiles, m
    query_every: int = 5  # with one capture, hold out every N-th frame inside a tile as a query
    min_step: float = 0.5  # camera positions closer than this to the previous kept one are dropped, m
    seed: int = 0  # seed of the block-to-split draw

    def __post_init__(self):
        for name in ("length", "width", "cell", "spacing", "block", "min_step"):
            v = getattr(self, name)
            if v is None and name == "block":
                continue
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"--{name.replace('_', '-')}", f"must be a positive number, got {v}")
        for name in ("length", "width"):
            n = getattr(self, name) / self.cell
            if abs(n - round(n)) > 1e-6:
                raise InputError(f"--{name}", f"{getattr(self, name)} m is not a whole number of {self.cell} m cells")
        f = self.fractions
        if len(f) != 3 or any(not (math.isfinite(x) and x >= 0) for x in f) or sum(f) <= 0:
            raise InputError("--fractions", f"expected three non-negative numbers train,val,test, got {f}")
        if not (math.isfinite(self.view_margin) and self.view_margin >= 0):
            raise InputError("--view-margin", f"must be >= 0, got {self.view_margin}")
        if self.query_every < 2:
            raise InputError("--query-every", f"must be at least 2, got {self.query_every}")


def add_layout_arguments(p: argparse.ArgumentParser) -> None:

    add_settings_arguments(
        p, LayoutConfig, LayoutConfig(), {"length": "tile_length", "width": "tile_width"}, title="layout"
    )
    p.add_argument(
        "--overlap",
        type=float,
        default=None,
        help="overlap of consecutive tiles, m (sets spacing = tile length - overlap)",
    )


def layout_settings(args: argparse.Namespace) -> LayoutConfig:
    """LayoutConfig: defaults < --config (YAML/JSON, or a dataset.json's "layout") < flags < --set."""

    opt = resolve(LayoutConfig, args, LayoutConfig(), file_key="layout")
    return opt if args.overlap is None else replace(opt, spacing=opt.length - args.overlap)


# --- geometry ----------------------------------------------------------------------------------------
def stations_along(xy: np.ndarray, spacing: float) -> np.ndarray:
    """(x, y, yaw) every ``spacing`` m of arc length along the polyline xy (V, 2), from its first vertex;
    yaw of the segment each station lies on. Returns (S, 3) float64 (S = 0 for a line of no length)."""
    xy = np.asarray(xy, np.float64)
    seg = np.diff(xy, axis=0)
    seglen = np.hypot(seg[:, 0], seg[:, 1])
    keep = seglen > 0
    seg, seglen, starts = seg[keep], seglen[keep], xy[:-1][keep]
    if not len(seg):
        return np.zeros((0, 3))
    cum = np.concatenate([[0.0], np.cumsum(seglen)])
    s = np.arange(0.0, cum[-1] + 1e-9, spacing)
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    pos = starts[k] + seg[k] * ((s - cum[k]) / seglen[k])[:, None]
    return np.column_stack([pos, np.arctan2(seg[k, 1], seg[k, 0])])


def _corners(t: Tile) -> np.ndarray:
    hl, hw = t.length / 2, t.width / 2
    return t.tile_to_world(np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]], np.float64))


def rectangles_intersect(a: Tile, b: Tile) -> bool:
    """Whether two tile footprints share interior area (separating axis test; touching edges do not)."""
    ca, cb = _corners(a), _corners(b)
    for yaw in (a.yaw, b.yaw):
        for axis in (np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])):
            pa, pb = ca @ axis, cb @ axis
            if pa.max() <= pb.min() + 1e-9 or pb.max() <= pa.min() + 1e-9:
                return False
    return True


def distance_to_tile(t: Tile, xy: np.ndarray) -> np.ndarray:
    """Distance (N,) of world points xy (N, 2) to the tile's footprint (0 inside)."""
    local = t.world_to_tile(np.asarray(xy, np.float64))
    dx = np.maximum(np.abs(local[:, 0]) - t.length / 2, 0)
    dy = np.maximum(np.abs(local[:, 1]) - t.width / 2, 0)
    return np.hypot(dx, dy)


# --- layout ------------------------------------------------------------------------------------------
def trajectories(views: list[View], min_step: float = 0.5) -> list[tuple[str, list[int], np.ndarray]]:
    """Per (capture, sequence): (key, view indices in time order, camera centres xy (P, 2) of the kept
    positions, consecutive ones at least ``min_step`` m apart)."""
    groups: dict[tuple[str, str], list[int]] = {}
    for i, v in enumerate(views):
        groups.setdefault((v.capture, v.sequence), []).append(i)
    out = []
    for (capture, sequence), idx in sorted(groups.items()):
        idx.sort(key=lambda i: (views[i].time, views[i].id))
        kept = []
        for i in idx:
            c = np.asarray(views[i].world_T_cam, np.float64)[:2, 3]
            if not kept or np.hypot(*(c - kept[-1])) >= min_step:
                kept.append(c)
        out.append((f"{capture}/{sequence}" if capture else sequence, idx, np.array(kept).reshape(-1, 2)))
    return out


def _heading(view: View) -> float:
    """Yaw of the camera's optical axis projected on the ground plane (for a trajectory of one position)."""
    z = np.asarray(view.world_T_cam, np.float64)[:3, 2]
    return math.atan2(z[1], z[0]) if np.hypot(z[0], z[1]) > 1e-6 else 0.0


def _same_street(a: tuple[float, float, float], b: tuple[float, float, float], spacing: float) -> bool:
    if math.hypot(a[0] - b[0], a[1] - b[1]) >= spacing / 2:
        return False
    d = abs((a[2] - b[2] + math.pi / 2) % math.pi - math.pi / 2)  # heading difference modulo 180 degrees
    return d < math.radians(30)


@dataclass
class _Block:
    key: str
    tiles: list[Tile]
    split: str = "train"


@dataclass(frozen=True)
class _Station:
    trajectory: int  # index of its trajectory (longest first)
    index: int  # station number along it (skipped stations count)
    tile: Tile


def _stations(views: list[View], opt: LayoutConfig) -> list[_Station]:
    """A tile every ``spacing`` m along every trajectory, longest first, skipping streets already tiled."""
    trajs = sorted(trajectories(views, opt.min_step), key=lambda t: -len(t[2]))  # longest first
    placed: list[tuple[float, float, float]] = []
    out: list[_Station] = []
    for n, (_key, idx, xy) in enumerate(trajs):
        st = stations_along(xy, opt.spacing) if len(xy) > 1 else np.zeros((0, 3))
        if not len(st):  # one position: one tile along the camera's heading
            st = np.array([[xy[0, 0], xy[0, 1], _heading(views[idx[0]])]])
        for k, (x, y, yaw) in enumerate(st):
            if any(_same_street((x, y, yaw), p, opt.spacing) for p in placed):
                continue
            placed.append((x, y, yaw))
            out.append(_Station(n, k, Tile(float(x), float(y), float(yaw), opt.length, opt.width, opt.cell)))
    return out


def _split_stations(stations: list[_Station], opt: LayoutConfig, block: float, seed: int) -> tuple[list[_Block], int]:
    """Blocks of ``block`` m of each trajectory with their split (seeded draw), overlapping tiles of earlier
    splits dropped; returns (blocks, tiles dropped). Blocks may be left without tiles."""
    blocks: list[_Block] = []
    for s in stations:
        bkey = f"s{s.trajectory:02d}b{math.floor(s.index * opt.spacing / block + 1e-9):03d}"
        if not blocks or blocks[-1].key != bkey:
            blocks.append(_Block(bkey, []))
        blocks[-1].tiles.append(s.tile)
    _assign_splits(blocks, opt.fractions, seed)
    return blocks, _drop_overlaps(blocks)


def _missing(blocks: list[_Block], fractions: tuple[float, float, float]) -> list[str]:
    """The splits asked for (fraction > 0) that hold no tile."""
    have = {b.split for b in blocks if b.tiles}
    return [s for s, f in zip(SPLITS, fractions) if f > 0 and s not in have]


def min_tiles(opt: LayoutConfig) -> int:
    """Tiles a straight trajectory needs for train, val and test that do not overlap: one per split plus, at
    each of the two split boundaries, the tiles overlapping the next split's first tile, which are dropped."""
    return 3 + 2 * (math.ceil(opt.length / opt.spacing - 1e-9) - 1)


SEED_TRIES = 16  # seeds tried (--seed, --seed + 1, ...) for a small capture's shorter blocks
SEARCH_MAX_TILES = 300  # captures with more tiles are not searched for a shorter block (each try is O(tiles^2))


def _score(blocks: list[_Block], fractions: tuple[float, float, float]) -> tuple[bool, int, int]:
    """How well a layout serves the later stages: (has train tiles, splits asked for that have tiles, train tiles)."""
    have = {b.split for b in blocks if b.tiles}
    asked = [s for s, f in zip(SPLITS, fractions) if f > 0]
    train = sum(len(b.tiles) for b in blocks if b.split == "train")
    return "train" in have, sum(s in have for s in asked), train


def shorter_layout(stations: list[_Station], opt: LayoutConfig, block: float) -> tuple[float, int, tuple] | None:
    """(block, seed, score) of the best layout with a shorter block: among blocks of 1 up to fewer tile spacings
    than ``block`` and the seeds --seed .. --seed + SEED_TRIES - 1, the highest :func:`_score` (train first,
    then every split asked for, then the most train tiles; ties: the longer block, then the first seed);
    None for a capture of more than SEARCH_MAX_TILES tiles or a block of one spacing."""
    if len(stations) > SEARCH_MAX_TILES:
        return None
    top = min(math.ceil(block / opt.spacing - 1e-9) - 1, len(stations))
    best: tuple | None = None  # (score, tiles per block, -seed)
    for seed in range(opt.seed, opt.seed + SEED_TRIES):
        for m in range(top, 0, -1):
            key = (_score(_split_stations(stations, opt, m * opt.spacing, seed)[0], opt.fractions), m, -seed)
            best = key if best is None or key > best else best
    return None if best is None else (best[1] * opt.spacing, -best[2], best[0])


def stages_without(missing: list[str]) -> str:
    """What the later stages do without the ``missing`` splits (docs/import.md, Layout)."""
    out = []
    if "train" in missing:
        out.append("pretrain and finetune have nothing to train on")
    if "val" in missing:
        out.append("pretrain has no validation loss")
    if "test" in missing:
        out.append(f"localize takes the {'train' if 'val' in missing else 'val'} queries")
    if "train" not in missing:
        if "val" in missing and "test" in missing:
            out.append("finetune cannot score")
        elif "val" in missing:
            out.append("finetune calibrates on the train tiles")
        elif "test" in missing:
            out.append("finetune scores on val")
    return ", ".join(out)


def _small_capture_note(
    opt: LayoutConfig, block: float, found: tuple[float, int] | None, missing: list[str], left: list[str], n: int
) -> str:
    """The one note line of a layout whose requested ``block`` leaves the ``missing`` splits empty; ``found``:
    the block and seed used (or suggested) instead, ``left``: the splits still missing with them."""
    what = f"{block:g} m blocks leave no {' or '.join(missing)} split"
    if found is None:
        why = (
            f"{n} tiles, fewer than the {min_tiles(opt)} that give" if n < min_tiles(opt) else "no shorter block gives"
        )
        return f"small capture: {what} ({why} train, val and test without overlap): {stages_without(missing)}"
    b, seed = found
    flags = f"--block {b:g} --fractions {','.join(f'{f:g}' for f in opt.fractions)}" + (
        f" --seed {seed}" if seed != opt.seed else ""
    )
    still = f"; still no {' or '.join(left)} split: {stages_without(left)}" if left else ""
    if opt.block is None:
        return f"small capture: {what}; laid out in blocks of {b:g} m instead ({flags} reproduces it){still}"
    gives = "train, val and test" if not left else f"fewer missing splits (no {' or '.join(left)})"
    return f"--block {opt.block:g}: {what} ({stages_without(missing)}); {flags} would give {gives}"


def choose_layout(views: list[View], opt: LayoutConfig) -> tuple[LayoutConfig, list[_Block], list[str]]:
    """The layout settings used (``block`` and ``seed`` settled), the non-empty blocks with their split, and
    notes. With the default block (``opt.block`` None), a capture too small for every split gets the shorter
    block (and seed) of :func:`shorter_layout` when it serves the later stages better; an explicit ``--block``
    is kept and the note suggests that one."""
    stations = _stations(views, opt)
    if not stations:
        raise InputError("layout", "the capture has no views to lay tiles along")
    block = DEFAULT_BLOCK if opt.block is None else opt.block
    blocks, dropped = _split_stations(stations, opt, block, opt.seed)
    used = replace(opt, block=block)
    notes: list[str] = []
    missing = _missing(blocks, opt.fractions)
    if missing:
        found = shorter_layout(stations, opt, block)
        better = found is not None and found[2] > _score(blocks, opt.fractions)
        left = missing
        if better:
            alt, _ = _split_stations(stations, opt, found[0], found[1])
            left = _missing(alt, opt.fractions)
            if opt.block is None:
                used = replace(opt, block=found[0], seed=found[1])
                blocks, dropped = _split_stations(stations, opt, found[0], found[1])
        notes.append(_small_capture_note(opt, block, found[:2] if better else None, missing, left, len(stations)))
    if dropped:
        notes.append(f"{dropped} tile(s) dropped where they overlapped a tile of a later split")
    return used, [b for b in blocks if b.tiles], notes


def _assign_splits(blocks: list[_Block], fractions: tuple[float, float, float], seed: int) -> None:
    n = len(blocks)
    share = np.asarray(fractions, np.float64) / sum(fractions)
    counts = np.floor(share * n).astype(int)
    for i in np.argsort(-(share * n - counts))[: n - counts.sum()]:  # largest remainders
        counts[i] += 1
    if n >= 3:  # every split asked for gets at least one block, taken from train
        for i in (2, 1):
            if share[i] > 0 and counts[i] == 0 and counts[0] > 1:
                counts[i], counts[0] = 1, counts[0] - 1
    order = np.random.default_rng(seed).permutation(n)
    splits = [s for s, c in zip(SPLITS, counts) for _ in range(c)]
    for b, s in zip((blocks[i] for i in order), splits):
        b.split = s


def _drop_overlaps(blocks: list[_Block]) -> int:
    """Drop train (then val) tiles that intersect a tile of a later split; returns how many."""
    rank = {s: i for i, s in enumerate(SPLITS)}
    dropped = 0
    for b in blocks:
        later = [t for o in blocks if rank[o.split] > rank[b.split] for t in o.tiles]
        keep = [t for t in b.tiles if not any(rectangles_intersect(t, o) for o in later)]
        dropped += len(b.tiles) - len(keep)
        b.tiles = keep
    return dropped


def build_segments(capture: Capture, blocks: list[_Block], opt: LayoutConfig) -> tuple[list[Segment], list[Query]]:
    """Segments with their views (minus queries) and all point files, and the queries."""
    views = capture.views
    centres = np.array([np.asarray(v.world_T_cam, np.float64)[:2, 3] for v in views]).reshape(-1, 2)
    order = {i: k for _, idx, _ in trajectories(views, 0.0) for k, i in enumerate(idx)}  # frame index in sequence
    near, inside = [], []
    for b in blocks:
        dist = np.stack([distance_to_tile(t, centres) for t in b.tiles])  # (T, V)
        near.append(np.flatnonzero(dist.min(0) <= opt.view_margin))
        inside.append(dist)
    query_of: dict[int, int] = {}  # view index -> block index
    for bi in range(len(blocks)):
        ids = near[bi]
        caps = {views[i].capture for i in ids}
        if len(caps) > 1:
            first = {c: min(views[i].time for i in ids if views[i].capture == c) for c in caps}
            main = max(caps, key=lambda c: (sum(views[i].capture == c for i in ids), -first[c]))
            cand = [i for i in ids if views[i].capture != main]
        else:
            cand = [i for i in ids if order[i] % opt.query_every == opt.query_every - 1]
        for i in cand:
            if inside[bi][:, i].min() == 0 and i not in query_of:
                query_of[i] = bi
    segments, queries = [], []
    for bi, b in enumerate(blocks):
        sid = b.key
        tiles = [TileRecord(f"t{k:04d}", t) for k, t in enumerate(b.tiles)]
        seg_views = [views[i] for i in near[bi] if i not in query_of]
        segments.append(Segment(sid, b.split, seg_views, tiles, [], list(capture.points), {"layout": {"block": b.key}}))
        for i in (i for i, qb in query_of.items() if qb == bi):
            ins = [k for k in range(len(b.tiles)) if inside[bi][k, i] == 0]
            k = min(ins, key=lambda k: math.hypot(b.tiles[k].cx - centres[i, 0], b.tiles[k].cy - centres[i, 1]))
            queries.append(Query(f"{sid}-{views[i].id}".replace("/", "_"), sid, tiles[k].id, views[i]))
    return segments, queries


def lay_out(root: str | Path, capture: Capture, opt: LayoutConfig) -> DatasetReader:
    """(Re)write ``segments/``, ``queries.jsonl`` and ``dataset.json`` of ``root`` from the capture; stale
    rasters are removed. Returns the validated reader."""

    root = Path(root)
    opt, blocks, notes = choose_layout(capture.views, opt)
    segments, queries = build_segments(capture, blocks, opt)
    for rec in capture.imported_points:  # before the orthophotos write their crops: a missing file stops it
        notes += attach_points(root, capture.georef, segments, rec)
    if capture.orthophotos:
        for spec in capture.orthophotos:
            notes += attach(root, capture.georef, segments, spec)
    writer = DatasetWriter(root, capture.name)
    with atomic_dir(root / "segments") as tmp:
        for seg in segments:
            (tmp / seg.id).mkdir()
            write_json(tmp / seg.id / "segment.json", seg.to_dict())
    if (root / "rasters").exists():
        shutil.rmtree(root / "rasters")
        notes.append("old rasters removed (they belonged to the previous tiles)")
    writer.write_queries(queries)
    splits = {s: [g.id for g in segments if g.split == s] for s in SPLITS}
    writer.write_index(
        {s: ids for s, ids in splits.items() if ids},
        {"source": capture.source, "layout": asdict(opt)},
        georef=capture.georef,
    )
    for n in notes:
        log.info(f"note: {n}")
    reader = DatasetReader(root)
    reader.validate()
    return reader


def summary(reader: DatasetReader, capture: Capture) -> str:
    """What a dataset holds, in a few lines: views, points, tiles and queries per split, CRS, extent."""
    segs = reader.segments()
    tiles = [t.tile for s in segs for t in s.tiles]
    corners = np.concatenate([_corners(t) for t in tiles])
    lo, hi = corners.min(0), corners.max(0)
    per = ", ".join(
        f"{s} {sum(len(g.tiles) for g in segs if g.split == s)} tiles / "
        f"{sum(1 for q in reader.queries() if reader.split_of(q.segment) == s)} queries"
        for s in SPLITS
        if reader.splits.get(s)
    )
    g = capture.georef
    crs = "none (local frame)" if g.crs is None else (g.crs if len(g.crs) < 40 else g.pyproj_crs().name)
    lines = [
        f"{reader.root}: ok: {len(capture.views)} views, {len(capture.points)} point file(s), "
        f"{len(segs)} segments ({per})",
        f"  CRS {crs}, origin ({g.origin[0]:.3f}, {g.origin[1]:.3f}, {g.origin[2]:.3f})",
        f"  extent local x [{lo[0]:.1f}, {hi[0]:.1f}] y [{lo[1]:.1f}, {hi[1]:.1f}] m "
        f"({hi[0] - lo[0]:.0f} x {hi[1] - lo[1]:.0f} m)",
    ]
    return "\n".join(lines)
