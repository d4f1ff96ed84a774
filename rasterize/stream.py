"""Many-tile rasterization: stream point files in chunks into thousands of tiles with bounded memory.

Plan: every file is split into tasks (point ranges of whole chunks; a LAS/LAZ file is read with laspy's
seek + chunked reads, other formats are read whole, one task per file). A task bins each chunk only into
the tiles it touches: a uniform grid over the world (:class:`TileGrid`) lists, per grid cell, the
tiles whose padded axis-aligned footprint box overlaps it; a chunk's points are sorted by grid cell and
each candidate tile runs the exact cell test of :func:`rasterize.core.bin_points` on its candidates.
A task returns its partial integer histograms (rows * cols * 11 per tile, sparse); the parent adds them
up (integer addition: any task order and any number of workers give the same sums) and finalises a tile
(surface argmax, object thresholds: :func:`rasterize.core.finalize`) once every task whose file's
bounding box overlaps it has been merged, then writes ``<id>.npz`` (and ``<id>.tif``) and frees it.
Memory: one chunk per worker plus the histograms of the tiles in flight, not the cloud.

Frames: tiles and points in one world frame (the points' CRS); xyz (N, 3) float64.
"""

from __future__ import annotations

import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from snapseg.classes import ClassMap
from snapseg.errors import InputError
from snapseg.tiles import Tile

from .core import SLOTS, RasterParams, RasterResult, count_nonfinite, finalize, slot_keys
from .readers import detect_format, read_points
from .tiles_list import NamedTile

_LAS = ("las", "laz")


# --- spatial index ---------------------------------------------------------------------------------------
def footprint_boxes(tiles: list[Tile]) -> np.ndarray:
    """(T, 4) [xmin, ymin, xmax, ymax] world boxes of the tiles' footprints, padded by one cell (so that
    every point the exact cell test keeps lies inside, whatever its rounding)."""
    boxes = np.empty((len(tiles), 4), np.float64)
    for i, t in enumerate(tiles):
        hl, hw = t.length / 2, t.width / 2
        c, s = abs(math.cos(t.yaw)), abs(math.sin(t.yaw))
        ex, ey = c * hl + s * hw + t.cell, s * hl + c * hw + t.cell
        boxes[i] = t.cx - ex, t.cy - ey, t.cx + ex, t.cy + ey
    return boxes


@dataclass(frozen=True)
class TileGrid:
    """Uniform grid of ``size`` m cells from (x0, y0), nx * ny cells; cell k = gy * nx + gx lists the tiles
    ``members[offsets[k]:offsets[k + 1]]`` whose padded footprint box overlaps it (CSR layout)."""

    x0: float
    y0: float
    size: float
    nx: int
    ny: int
    offsets: np.ndarray  # (nx * ny + 1,) int64
    members: np.ndarray  # (M,) int32 tile indices

    @classmethod
    def build(cls, tiles: list[Tile], max_cells: int = 1 << 22) -> TileGrid:
        boxes = footprint_boxes(tiles)
        x0, y0 = boxes[:, 0].min(), boxes[:, 1].min()
        span_x, span_y = boxes[:, 2].max() - x0, boxes[:, 3].max() - y0
        size = float(np.median(np.sqrt((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]))))
        size = max(size, math.sqrt(span_x * span_y / max_cells), 1e-3)  # cap the table at ~max_cells
        nx, ny = int(span_x // size) + 1, int(span_y // size) + 1
        gx0, gy0 = np.floor((boxes[:, 0] - x0) / size), np.floor((boxes[:, 1] - y0) / size)
        gx1, gy1 = np.floor((boxes[:, 2] - x0) / size), np.floor((boxes[:, 3] - y0) / size)
        keys, owners = [], []
        for i in range(len(tiles)):
            gx, gy = np.meshgrid(np.arange(gx0[i], gx1[i] + 1), np.arange(gy0[i], gy1[i] + 1))
            keys.append((gy * nx + gx).astype(np.int64).ravel())
            owners.append(np.full(gx.size, i, np.int32))
        keys, owners = np.concatenate(keys), np.concatenate(owners)
        order = np.argsort(keys, kind="stable")
        offsets = np.zeros(nx * ny + 1, np.int64)
        np.cumsum(np.bincount(keys, minlength=nx * ny), out=offsets[1:])
        return cls(float(x0), float(y0), size, nx, ny, offsets, owners[order])

    def candidates(self, xyz: np.ndarray) -> dict[int, np.ndarray]:
        """Tile index -> indices (ascending grid cell, then point order) of the points of ``xyz`` (N, 3) in
        the grid cells its box overlaps: a superset of the points the tile keeps."""
        gx = np.floor((xyz[:, 0] - self.x0) / self.size)
        gy = np.floor((xyz[:, 1] - self.y0) / self.size)
        ok = (gx >= 0) & (gx < self.nx) & (gy >= 0) & (gy < self.ny)  # NaN fails every test
        idx = np.flatnonzero(ok)
        key = (gy[idx] * self.nx + gx[idx]).astype(np.int64)
        busy = self.offsets[key + 1] > self.offsets[key]
        idx, key = idx[busy], key[busy]
        if not len(key):
            return {}
        lo = key.min()
        local = key - lo
        # a chunk is spatially coherent in practice: 16-bit local keys sort by radix in linear time
        order = np.argsort(local.astype(np.uint16) if local.max() < 1 << 16 else local, kind="stable")
        key, idx = key[order], idx[order]
        cut = np.flatnonzero(np.diff(key)) + 1
        starts = np.concatenate([[0], cut])
        ends = np.concatenate([cut, [len(key)]])
        pieces: dict[int, list[np.ndarray]] = {}
        for k, a, b in zip(key[starts].tolist(), starts.tolist(), ends.tolist()):
            for t in self.members[self.offsets[k] : self.offsets[k + 1]].tolist():
                pieces.setdefault(t, []).append(idx[a:b])
        return {t: p[0] if len(p) == 1 else np.concatenate(p) for t, p in pieces.items()}


# --- planning ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PointFile:
    """A point file of the run: path, reader, number of points (None until read for non-LAS), bounding box
    [xmin, ymin, xmax, ymax] from the LAS header (None: unknown, may touch any tile), CRS (pyproj or None)."""

    path: Path
    fmt: str
    count: int | None
    bbox: tuple[float, float, float, float] | None
    crs: object | None = None


def inspect_file(path: str | Path, fmt: str = "auto") -> PointFile:
    """Header facts of one point file (LAS/LAZ: point count, bounds and CRS without reading the points)."""
    path = Path(path)
    fmt = detect_format(path, fmt)
    if not path.is_file():
        raise InputError(path, "file does not exist")
    if fmt not in _LAS:
        if fmt == "semantickitti":
            raise InputError(path, "SemanticKITTI scans need --poses, which the many-tile mode does not take")
        return PointFile(path, fmt, None, None)
    import laspy

    try:
        with laspy.open(path) as f:
            h = f.header
            count = int(h.point_count)
            bbox = (float(h.mins[0]), float(h.mins[1]), float(h.maxs[0]), float(h.maxs[1]))
            scale = float(max(h.scales[0], h.scales[1]))
    except Exception as e:  # laspy / lazrs errors of a foreign or truncated header
        raise InputError(path, f"not a readable LAS/LAZ file ({type(e).__name__}: {e})") from None
    try:
        crs = h.parse_crs()
    except Exception as e:  # a CRS VLR pyproj cannot parse
        raise InputError(path, f"unreadable CRS in the LAS header ({type(e).__name__}: {e})") from None
    pad = scale  # header bounds are rounded like the coordinates; one scale step covers it
    return PointFile(path, fmt, count, (bbox[0] - pad, bbox[1] - pad, bbox[2] + pad, bbox[3] + pad), crs)


def common_crs(files: list[PointFile]):
    """The one CRS of the files that have one (None if none has); InputError if two differ."""
    first = next((f for f in files if f.crs is not None), None)
    for f in files:
        if f.crs is not None and not f.crs.equals(first.crs, ignore_axis_order=True):
            raise InputError(f.path, f"CRS {f.crs.name!r} differs from {first.crs.name!r} of {first.path}; "
                                     f"all point files of one call must share a CRS")
    return None if first is None else first.crs


@dataclass(frozen=True)
class Task:
    """Points [start, stop) of file ``file`` (stop None: to the end); ``tiles``: tile indices it may touch."""

    file: int
    start: int
    stop: int | None
    tiles: tuple[int, ...]


def plan_tasks(files: list[PointFile], boxes: np.ndarray, task_points: int) -> list[Task]:
    """Split files into tasks of ``task_points`` points (LAS/LAZ; other files: one task each), each with the
    tiles whose box (T, 4) overlaps the file's bounding box. Files and tasks with no such tile are left out."""
    tasks = []
    for i, f in enumerate(files):
        if f.bbox is None:
            near = np.arange(len(boxes))
        else:
            xmin, ymin, xmax, ymax = f.bbox
            near = np.flatnonzero((boxes[:, 0] <= xmax) & (boxes[:, 2] >= xmin) & (boxes[:, 1] <= ymax) & (boxes[:, 3] >= ymin))
        if not len(near):
            continue
        near_t = tuple(near.tolist())
        if f.count is None:
            tasks.append(Task(i, 0, None, near_t))
        else:
            tasks += [Task(i, a, min(a + task_points, f.count), near_t) for a in range(0, f.count, task_points)]
    return tasks


# --- the work of one task (runs in a worker) -----------------------------------------------------------
@dataclass(frozen=True)
class Job:
    """What every task needs: the files, the pending tiles and their grid, the class map, reader options."""

    files: tuple[PointFile, ...]
    tiles: tuple[Tile, ...]
    grid: TileGrid
    class_map: ClassMap
    label_attribute: str = "labels"
    chunk_points: int = 1_000_000


@dataclass
class Partial:
    """A task's outcome: per touched tile, the nonzero entries (flat index int32, count uint32) of its
    histogram; points read and points with a non-finite coordinate."""

    task: Task
    hists: dict[int, tuple[np.ndarray, np.ndarray]]
    points: int
    nonfinite: int


def _chunks(job: Job, task: Task) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(xyz (n, 3) float64, labels (n,) integer) chunks of the task's points, in file order."""
    f = job.files[task.file]
    if f.fmt not in _LAS:
        xyz, labels = read_points(f.path, f.fmt, job.label_attribute)
        for a in range(0, len(xyz), job.chunk_points):
            yield xyz[a : a + job.chunk_points], labels[a : a + job.chunk_points]
        return
    import laspy

    try:  # single-threaded lazrs: parallelism comes from the workers, and a rayon pool does not survive fork
        with laspy.open(f.path, laz_backend=laspy.LazBackend.Lazrs if f.fmt == "laz" else None) as reader:
            if task.start:
                reader.seek(task.start)
            left = task.stop - task.start
            while left > 0:
                pts = reader.read_points(min(job.chunk_points, left))
                if len(pts) == 0:
                    raise InputError(f.path, f"truncated: ends before the {f.count} points its header declares")
                left -= len(pts)
                xyz = np.empty((len(pts), 3), np.float64)
                xyz[:, 0], xyz[:, 1], xyz[:, 2] = pts.x, pts.y, pts.z  # as read_las: bit-identical values
                yield xyz, np.asarray(pts.classification, np.uint8)
    except InputError:
        raise
    except Exception as e:  # laspy / lazrs errors of a damaged file
        raise InputError(f.path, f"not a readable LAS/LAZ file ({type(e).__name__}: {e})") from None


def run_task(job: Job, task: Task) -> Partial:
    """Bin the task's points into the tiles they touch -> sparse partial histograms (see :class:`Partial`)."""
    f = job.files[task.file]
    planned = set(task.tiles)
    keys: dict[int, list[np.ndarray]] = {}  # tile -> flat histogram indices of its kept points, per chunk
    points = nonfinite = 0
    for xyz, labels in _chunks(job, task):
        points += len(xyz)
        if f.bbox is None:
            nonfinite += count_nonfinite(xyz)
        try:
            ids = job.class_map.apply(labels)
        except TypeError as e:
            raise InputError(f.path, str(e)) from None
        for t, idx in job.grid.candidates(xyz).items():
            key, keep, _ = slot_keys(xyz[idx], ids[idx], job.tiles[t])
            key = key[keep]
            if len(key):
                if t not in planned:  # tiles are assigned to files by header bounds: this point would be lost
                    raise InputError(f.path, "points lie outside the bounding box of the LAS header; rewrite "
                                             "the header bounds (e.g. laspy, or lasinfo -repair_bb)")
                keys.setdefault(t, []).append(key.astype(np.int32))
    sparse = {}
    for t, parts in keys.items():
        rows, cols = job.tiles[t].shape
        key = parts[0] if len(parts) == 1 else np.concatenate(parts)
        if len(key) * 4 < rows * cols * SLOTS:  # few points: sort them; else one bincount over the tile
            nz, vals = np.unique(key, return_counts=True)
        else:
            hist = np.bincount(key, minlength=rows * cols * SLOTS)
            nz = np.flatnonzero(hist)
            vals = hist[nz]
        sparse[t] = (nz.astype(np.int32), vals.astype(np.uint32))
    return Partial(task, sparse, points, nonfinite)


# --- merging and writing (the parent) ------------------------------------------------------------------
@dataclass
class TileMerger:
    """Sums the partial histograms of the tasks; a tile is finished once every task that may touch it is in."""

    tiles: tuple[Tile, ...]
    tasks: list[Task]
    hists: dict[int, np.ndarray] = field(default_factory=dict)
    waiting: np.ndarray = field(init=False)  # (T,) tasks still to come per tile

    def __post_init__(self):
        self.waiting = np.zeros(len(self.tiles), np.int64)
        for task in self.tasks:
            self.waiting[list(task.tiles)] += 1

    def untouched(self) -> list[int]:
        """Tiles no task can touch (no file overlaps them): finished from the start, empty."""
        return np.flatnonzero(self.waiting == 0).tolist()

    def add(self, part: Partial) -> list[int]:
        """Merge one task's partial sums; returns the tiles this completes."""
        for t, (nz, vals) in part.hists.items():
            if t not in part.task.tiles:
                raise RuntimeError(f"task {part.task} returned counts for tile {t} it was not planned for")
            hist = self.hists.get(t)
            if hist is None:
                rows, cols = self.tiles[t].shape
                hist = self.hists[t] = np.zeros(rows * cols * SLOTS, np.uint32)
            hist[nz] += vals
        done = []
        for t in part.task.tiles:
            self.waiting[t] -= 1
            if self.waiting[t] == 0:
                done.append(t)
        return done

    def result(self, t: int, params: RasterParams) -> RasterResult:
        """The finished rasters of tile t (its histogram is freed)."""
        tile = self.tiles[t]
        rows, cols = tile.shape
        hist = self.hists.pop(t, None)
        if hist is None:
            hist = np.zeros(rows * cols * SLOTS, np.uint32)
        return finalize(hist, tile, params)


@dataclass
class CitySummary:
    """What a many-tile run did: tile ids written and skipped (already done), and warnings."""

    written: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    points: int = 0


def rasterize_tiles(
    inputs: list[str | Path],
    tiles: list[NamedTile],
    class_map: ClassMap,
    out: str | Path,
    *,
    params: RasterParams = RasterParams(),
    fmt: str = "auto",
    label_attribute: str = "labels",
    workers: int = 1,
    scheduler: str | None = None,
    chunk_points: int = 1_000_000,
    task_chunks: int = 4,
    geotiff: bool = False,
    tiles_crs: str | None = None,
    progress: bool = True,
    shuffle_seed: int | None = None,
) -> CitySummary:
    """Rasterize every tile of ``tiles`` from all ``inputs`` into ``out/<id>.npz`` (+ ``<id>.tif`` with
    ``geotiff``) and ``out/index.geojson``. See the module doc and docs/rasterize.md.

    Tiles whose ``<id>.npz`` exists are skipped (writes are atomic: an existing file is complete); with
    ``geotiff`` a missing ``<id>.tif`` of such a tile is made from its NPZ. ``workers``: processes
    (1: in this process); ``scheduler``: None, ``"local"`` (a dask LocalCluster of ``workers`` processes)
    or a dask scheduler address. ``task_chunks`` chunks of ``chunk_points`` make one task.
    ``shuffle_seed``: run the tasks in a seeded random order (results never depend on the order).
    """
    from tqdm.auto import tqdm

    from .output import tile_index_feature, write_index

    out = Path(out)
    for name, v in (("--workers", workers), ("--chunk-points", chunk_points)):
        if v < 1:
            raise InputError(name, f"must be >= 1, got {v}")
    files = [inspect_file(p, fmt) for p in inputs]
    crs = common_crs(files)
    if tiles_crs is not None and crs is not None:
        _check_tiles_crs(tiles_crs, crs)
    summary = CitySummary()
    pending, done_before = [], []
    for t in tiles:
        (done_before if (out / f"{t.id}.npz").exists() else pending).append(t)
    summary.skipped = [t.id for t in done_before]
    if geotiff:
        from .output import write_geotiff

        for t in done_before:  # a run without --geotiff before: make the missing GeoTIFFs from the NPZs
            if not (out / f"{t.id}.tif").exists():
                write_geotiff(RasterResult.load(out / f"{t.id}.npz"), out / f"{t.id}.tif", crs)
    out.mkdir(parents=True, exist_ok=True)
    index: dict[str, dict] = {}
    if pending:
        job_tiles = tuple(t.tile for t in pending)
        job = Job(tuple(files), job_tiles, TileGrid.build(list(job_tiles)), class_map, label_attribute, chunk_points)
        tasks = plan_tasks(files, footprint_boxes(list(job_tiles)), chunk_points * task_chunks)
        if shuffle_seed is not None:
            tasks = [tasks[i] for i in np.random.default_rng(shuffle_seed).permutation(len(tasks))]
        merger = TileMerger(job_tiles, tasks)
        bar = tqdm(total=sum(files[i].count or 0 for i in {t.file for t in tasks}), unit="pt", unit_scale=True,
                   desc="rasterize", disable=None if progress else True, file=sys.stderr)
        nonfinite: dict[int, int] = {}

        def finish(t: int) -> None:
            result = merger.result(t, params)
            name = pending[t].id
            if result.num_in_tile == 0:
                summary.warnings.append(f"{out / name}.npz: no point falls inside the tile: the raster is empty")
            if geotiff:
                write_geotiff(result, out / f"{name}.tif", crs)
            result.save(out / f"{name}.npz")  # last: an existing NPZ means the tile is complete
            summary.written.append(name)
            index[name] = tile_index_feature(name, result)

        for t in merger.untouched():
            finish(t)
        try:
            for part in _execute(job, tasks, workers, scheduler):
                if files[part.task.file].count is None:
                    bar.total += part.points
                bar.update(part.points)
                summary.points += part.points
                if part.nonfinite:
                    nonfinite[part.task.file] = nonfinite.get(part.task.file, 0) + part.nonfinite
                for t in merger.add(part):
                    finish(t)
        finally:
            bar.close()
        summary.warnings += [f"{files[i].path}: dropped {n} points with non-finite coordinates"
                             for i, n in sorted(nonfinite.items())]
    for t in done_before:
        index[t.id] = tile_index_feature(t.id, RasterResult.load(out / f"{t.id}.npz"))
    write_index(out / "index.geojson", [index[t.id] for t in tiles], crs)
    return summary


def _check_tiles_crs(tiles_crs: str, points_crs) -> None:
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        crs = CRS.from_user_input(tiles_crs)
    except CRSError as e:
        raise InputError("--tiles", f"unknown CRS {tiles_crs!r} in the tile list ({e})") from None
    if not crs.equals(points_crs, ignore_axis_order=True):
        raise InputError("--tiles", f"the tile list is in {crs.name!r} but the points in {points_crs.name!r}; "
                                    f"reproject the tile list to the points' CRS (a rotated rectangle does not "
                                    f"stay one under reprojection, so it is not done here)")


def _execute(job: Job, tasks: list[Task], workers: int, scheduler: str | None) -> Iterator[Partial]:
    """Run the tasks in this process (workers 1), a process pool, or on dask; yields partials as they finish."""
    if scheduler is not None:
        yield from _execute_dask(job, tasks, workers, scheduler)
    elif workers == 1 or len(tasks) <= 1:
        for task in tasks:
            yield run_task(job, task)
    else:
        with ProcessPoolExecutor(max_workers=min(workers, len(tasks))) as pool:
            futures = [pool.submit(run_task, job, task) for task in tasks]
            try:
                for fut in as_completed(futures):
                    yield fut.result()
            finally:
                for fut in futures:
                    fut.cancel()


def _execute_dask(job: Job, tasks: list[Task], workers: int, scheduler: str) -> Iterator[Partial]:
    try:
        from dask.distributed import Client, LocalCluster, as_completed as dask_completed
    except ImportError:
        raise InputError("--scheduler", "needs dask.distributed (pip install 'dask[distributed]')") from None
    cluster = None
    try:
        if scheduler == "local":
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout=30)
            except (OSError, ValueError) as e:
                raise InputError("--scheduler", f"cannot reach the dask scheduler {scheduler!r}: {e}") from None
        try:
            job_f = client.scatter(job, broadcast=True)
            futures = [client.submit(run_task, job_f, task, pure=False) for task in tasks]
            for fut in dask_completed(futures):
                part = fut.result()
                fut.release()
                yield part
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()


def default_workers() -> int:
    """Worker processes when --workers is not given: the CPUs this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
