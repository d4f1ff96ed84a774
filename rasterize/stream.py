"""Many-tile rasterization: stream point files in chunks into thousands of tiles with bounded memory.

Plan: every file is split into tasks (point ranges of whole chunks; a LAS/LAZ file is read with laspy's
seek + chunked reads, other formats are read whole, one task per file). A task bins each chunk only into
the tiles it touches: a uniform grid of cells a quarter of a tile's short side (:class:`TileGrid`) lists,
per grid cell, the tiles whose padded footprint rectangle overlaps it; a chunk's points are looked up in
the grid, paired with the tiles of their cell and grouped by tile (radix sort), and each tile runs the
exact cell test of :func:`rasterize.core.bin_points` on its candidates (about 1.5x the points it keeps).
A task returns its partial integer histograms (sparse: the nonzero entries per touched tile).

The parent (:func:`rasterize_tiles`) only merges: it keeps a tile's sparse partial sums (or, once they
would outgrow it, its dense histogram) until every task whose file's bounding box overlaps the tile is
in (integer addition: any task order and any number of workers give the same sums), then hands them to
its writer threads (:class:`TileWriter`), which finalise the tile (:func:`finalize_sparse`: core's
``finalize`` on the occupied cells) and write ``<id>.tif`` and then ``<id>.npz`` atomically while the
parent goes on merging. At most ``2 * workers`` tasks are in flight and at most ``2 * threads`` tiles
wait for a writer. Memory: one chunk per worker, the in-flight tasks' partials and the tiles in flight
(their counts, at most 1.1 MB each at 80 x 320), not the cloud.

Frames: tiles and points in one world frame (the points' CRS); xyz (N, 3) float64.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import sys
import threading
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, as_completed, wait
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from snapseg.data.classes import ClassMap
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError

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
    """Uniform grid of ``size`` m cells from (x0, y0), nx * ny cells, framed by one empty cell on every side
    (where points off the grid land): padded cell k = (gy + 1) * (nx + 2) + gx + 1 lists the tiles
    ``members[offsets[k]:offsets[k] + counts[k]]`` whose padded footprint rectangle (the tile grown by one
    of its cells on every side) overlaps grid cell (gx, gy) (CSR layout). ``size`` is a quarter of the tiles'
    (median) short side, so the cells listed for a tile cover little more than the tile itself (for tiles
    more than 8x longer than wide, 1/32 of the long side)."""

    x0: float
    y0: float
    size: float
    nx: int
    ny: int
    offsets: np.ndarray  # ((nx + 2) * (ny + 2),) int64: first member of each padded cell
    counts: np.ndarray  # ((nx + 2) * (ny + 2),) int32: number of members of each padded cell
    members: np.ndarray  # (M,) int32 tile indices
    num_tiles: int = 0

    @classmethod
    def build(cls, tiles: list[Tile], max_cells: int = 1 << 22, per_side: int = 4) -> TileGrid:
        boxes = footprint_boxes(tiles)
        x0, y0 = boxes[:, 0].min(), boxes[:, 1].min()
        span_x, span_y = boxes[:, 2].max() - x0, boxes[:, 3].max() - y0
        sides = np.array([(min(t.length, t.width), max(t.length, t.width)) for t in tiles])
        # a quarter of the short side; for thin tiles at least 1/32 of the long one (bounded covering work)
        size = max(float(np.median(sides[:, 0])) / per_side, float(np.median(sides[:, 1])) / (8 * per_side))
        size = max(size, math.sqrt(span_x * span_y / max_cells), 1e-3)  # cap the table at ~max_cells
        nx, ny = int(span_x // size) + 1, int(span_y // size) + 1
        # blocks of tiles of ~2M box cells together: bounded temporaries for any number and shape of tiles
        gx, gy = np.floor((boxes[:, [0, 2]] - x0) / size), np.floor((boxes[:, [1, 3]] - y0) / size)
        box_cells = (gx[:, 1] - gx[:, 0] + 1) * (gy[:, 1] - gy[:, 0] + 1)
        block = (np.cumsum(box_cells) // (1 << 21)).astype(np.int64)
        cuts = [0, *(np.flatnonzero(np.diff(block)) + 1).tolist(), len(tiles)]
        keys, owners = [], []
        for a, b in zip(cuts[:-1], cuts[1:]):
            k, o = _covered_cells(tiles[a:b], boxes[a:b], x0, y0, size, nx, ny)
            keys.append(k)
            owners.append(o + a)
        keys, owners = np.concatenate(keys), np.concatenate(owners).astype(np.int32)
        order = np.argsort(keys, kind="stable")
        counts = np.bincount(keys, minlength=(nx + 2) * (ny + 2))
        offsets = np.cumsum(counts) - counts
        return cls(float(x0), float(y0), size, nx, ny, offsets, counts.astype(np.int32), owners[order], len(tiles))

    def _axis(self, v: np.ndarray, v0: float, n: int) -> np.ndarray:
        """Padded grid column (or row) of coordinates v: 1 + floor((v - v0) / size) in [1, n], 0 or n + 1
        off the grid (NaN: 0). The product with 1 / size may put a point within rounding of a grid line in
        the neighbouring cell, which touches it too: the candidates stay a superset."""
        u = v - v0
        u *= 1.0 / self.size
        np.fmax(u, -1.0, out=u)  # fmax/fmin drop NaN: a NaN coordinate lands in the empty frame
        np.fmin(u, float(n), out=u)
        u += 1.0
        return u.astype(np.int32 if (self.nx + 2) * (self.ny + 2) < 1 << 31 else np.int64)  # truncation = floor

    def candidates(self, xyz: np.ndarray) -> dict[int, np.ndarray]:
        """Tile index -> ascending indices of the points of ``xyz`` (N, 3) in the grid cells listed for the
        tile: a superset of the points the tile keeps (the exact cell test decides)."""
        key = self._axis(xyz[:, 1], self.y0, self.ny)
        key *= self.nx + 2
        key += self._axis(xyz[:, 0], self.x0, self.nx)
        cnt = self.counts[key]
        idx = np.flatnonzero(cnt)
        if not len(idx):
            return {}
        key, cnt = key[idx], cnt[idx]
        lo = self.offsets[key]
        if cnt.max() == 1:  # each point in one tile's cells: no expansion
            point, tile = idx, self.members[lo]
        else:  # (point, tile) pairs: point i repeated once per tile listed in its grid cell
            point = np.repeat(idx, cnt)
            start = np.cumsum(cnt) - cnt
            pos = np.arange(len(point), dtype=np.int64) - np.repeat(start - lo, cnt)
            tile = self.members[pos]
        per = np.bincount(tile, minlength=self.num_tiles)
        present = np.flatnonzero(per)
        if len(present) == 1:
            return {int(present[0]): point}
        # group the pairs by tile: a stable radix sort of the chunk-local tile numbers keeps point order
        local = np.zeros(len(per), np.int32)
        local[present] = np.arange(len(present), dtype=np.int32)
        local = local[tile]
        order = np.argsort(local.astype(np.uint16) if len(present) <= 1 << 16 else local, kind="stable")
        point = point[order]
        ends = np.cumsum(per[present]).tolist()
        starts = [0] + ends[:-1]
        return {t: point[a:b] for t, a, b in zip(present.tolist(), starts, ends)}


def _covered_cells(
    tiles: list[Tile], boxes: np.ndarray, x0: float, y0: float, size: float, nx: int, ny: int
) -> tuple[np.ndarray, np.ndarray]:
    """(grid cell keys, tile numbers 0..len(tiles)-1) of the grid cells that overlap each tile's padded
    rectangle: the cells of its box that pass the separating-axis test on the tile's own axes."""
    gx0 = np.clip(np.floor((boxes[:, 0] - x0) / size), 0, nx - 1).astype(np.int64)
    gy0 = np.clip(np.floor((boxes[:, 1] - y0) / size), 0, ny - 1).astype(np.int64)
    gx1 = np.clip(np.floor((boxes[:, 2] - x0) / size), 0, nx - 1).astype(np.int64)
    gy1 = np.clip(np.floor((boxes[:, 3] - y0) / size), 0, ny - 1).astype(np.int64)
    wide = gx1 - gx0 + 1
    n = wide * (gy1 - gy0 + 1)
    owner = np.repeat(np.arange(len(tiles)), n)
    local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    gx = gx0[owner] + local % wide[owner]
    gy = gy0[owner] + local // wide[owner]
    prm = np.array(
        [(t.cx, t.cy, math.cos(t.yaw), math.sin(t.yaw), t.length / 2 + t.cell, t.width / 2 + t.cell) for t in tiles],
        np.float64,
    )[owner]
    dx = x0 + (gx + 0.5) * size - prm[:, 0]
    dy = y0 + (gy + 0.5) * size - prm[:, 1]
    c, s = prm[:, 2], prm[:, 3]
    reach = size / 2 * (np.abs(c) + np.abs(s)) * (1 + 1e-9) + 1e-6  # half the square's extent along a tile axis
    hit = (np.abs(c * dx + s * dy) <= prm[:, 4] + reach) & (np.abs(-s * dx + c * dy) <= prm[:, 5] + reach)
    return ((gy + 1) * (nx + 2) + gx + 1)[hit], owner[hit]  # keys of the padded table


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
            raise InputError(
                f.path,
                f"CRS {f.crs.name!r} differs from {first.crs.name!r} of {first.path}; "
                f"all point files of one call must share a CRS",
            )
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
            near = np.flatnonzero(
                (boxes[:, 0] <= xmax) & (boxes[:, 2] >= xmin) & (boxes[:, 1] <= ymax) & (boxes[:, 3] >= ymin)
            )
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
    chunk_points: int = 500_000


@dataclass
class Partial:
    """A task's outcome: per touched tile, the nonzero entries (flat index int32, count uint32) of its
    histogram; points read and points with a non-finite coordinate."""

    task: Task
    hists: dict[int, tuple[np.ndarray, np.ndarray]]
    points: int
    nonfinite: int


def _chunks(job: Job, task: Task) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(xyz (n, 3) float64, labels (n,) integer) chunks of the task's points, in file order. The arrays of a
    LAS chunk are overwritten by the next one: use them before advancing."""
    f = job.files[task.file]
    if f.fmt not in _LAS:
        xyz, labels = read_points(f.path, f.fmt, job.label_attribute)
        for a in range(0, len(xyz), job.chunk_points):
            yield xyz[a : a + job.chunk_points], labels[a : a + job.chunk_points]
        return
    import laspy

    # single-threaded lazrs: parallelism comes from the workers, and a rayon pool does not survive fork.
    # Only the LAZ layers of x, y, z and classification are decompressed (point formats 6-10 store the
    # others, e.g. GPS time, intensity, RGB, in layers lazrs can skip; older formats decode whole points).
    sel = laspy.DecompressionSelection
    keep = sel.XY_RETURNS_CHANNEL | sel.Z | sel.CLASSIFICATION
    try:
        with laspy.open(
            f.path, laz_backend=laspy.LazBackend.Lazrs if f.fmt == "laz" else None, decompression_selection=keep
        ) as reader:
            if task.start:
                reader.seek(task.start)
            left = task.stop - task.start
            buf = np.empty((min(job.chunk_points, left), 3), np.float64)  # reused: the chunks are yielded as views
            while left > 0:
                pts = reader.read_points(min(job.chunk_points, left))
                if len(pts) == 0:
                    raise InputError(f.path, f"truncated: ends before the {f.count} points its header declares")
                left -= len(pts)
                xyz = buf[: len(pts)]
                for k, name in enumerate("XYZ"):  # laspy's own scaling, (X * scale) + offset in float64, in place:
                    col = xyz[:, k]  # bit-identical to pts.x (read_las), without its temporaries
                    np.multiply(pts.array[name], pts.scales[k], out=col)
                    col += pts.offsets[k]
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
            key, keep, _ = slot_keys(np.take(xyz, idx, axis=0), ids[idx], job.tiles[t])
            key = key[keep]
            if len(key):
                if t not in planned:  # tiles are assigned to files by header bounds: this point would be lost
                    raise InputError(
                        f.path,
                        "points lie outside the bounding box of the LAS header; rewrite "
                        "the header bounds (e.g. laspy, or lasinfo -repair_bb)",
                    )
                keys.setdefault(t, []).append(key.astype(np.int32))
        del xyz, labels, ids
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
    del keys
    release_free_memory()  # once per task: a trim per chunk would cost ~5% in page faults
    return Partial(task, sparse, points, nonfinite)


def release_free_memory() -> None:
    """Hand the C heap's free pages back to the OS (glibc ``malloc_trim``; elsewhere nothing). numpy's
    chunk-sized temporaries come from the heap once glibc's adaptive mmap threshold has grown past them, and
    without a trim the freed pages stay resident: peak RSS would creep up with the number of chunks read."""
    global _TRIM
    if _TRIM is None:
        try:
            import ctypes

            _TRIM = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _TRIM = False
    if _TRIM:
        _TRIM(0)


_TRIM = None


# --- running the tasks -----------------------------------------------------------------------------------
_WORKER_JOB: Job | None = None  # the job of a pool worker process, set once by its initializer


def _init_worker(job: Job) -> None:
    global _WORKER_JOB
    _WORKER_JOB = job


def _run_pooled(task: Task) -> Partial:
    return run_task(_WORKER_JOB, task)


class TaskRunner:
    """Runs the tasks in this process (``workers`` 1), a process pool, or on dask, and yields their partials
    as they finish. At most ``2 * workers`` tasks (on dask: twice the cluster's threads) are submitted and
    not yet consumed, so finished partials never pile up in the parent (nor the results on a cluster). Use as a context manager: entering
    starts the worker processes, before the parent starts its writer threads (fork after threads is unsafe).
    """

    def __init__(self, job: Job, tasks: list[Task], workers: int, scheduler: str | None):
        self.job, self.tasks, self.workers, self.scheduler = job, tasks, workers, scheduler
        self._stack = contextlib.ExitStack()
        self._mode = "dask" if scheduler is not None else "local" if workers == 1 or len(tasks) <= 1 else "pool"
        self._window = 2 * max(1, min(workers, len(tasks)))

    def __enter__(self) -> TaskRunner:
        self._todo = iter(self.tasks)
        self._pending: set = set()
        if self._mode == "pool":
            n = min(self.workers, len(self.tasks))
            self._pool = self._stack.enter_context(
                ProcessPoolExecutor(max_workers=n, initializer=_init_worker, initargs=(self.job,))
            )
            self._stack.callback(self._cancel)
            self._fill(self._pool.submit, _run_pooled)  # the first submit forks all n workers
        elif self._mode == "dask":
            self._client = self._stack.enter_context(_dask_client(self.scheduler, self.workers))
            self._job_f = self._client.scatter(self.job, broadcast=True)
            self._window = 2 * max(1, sum(self._client.nthreads().values()))  # a remote cluster's own size
            from dask.distributed import as_completed as dask_completed

            self._stack.callback(self._cancel)
            first = [self._dask_submit(task) for task in itertools.islice(self._todo, self._window)]
            self._completed = dask_completed(first)
        return self

    def __exit__(self, *exc) -> None:
        self._stack.close()

    def _cancel(self) -> None:
        for fut in self._pending:
            fut.cancel()
        self._pending.clear()

    def _fill(self, submit, fn) -> None:
        while len(self._pending) < self._window:
            task = next(self._todo, None)
            if task is None:
                return
            self._pending.add(submit(fn, task))

    def _dask_submit(self, task: Task):
        fut = self._client.submit(run_task, self._job_f, task, pure=False)
        self._pending.add(fut)
        return fut

    def __iter__(self) -> Iterator[Partial]:
        if self._mode == "local":
            for task in self._todo:
                yield run_task(self.job, task)  # looked up at call time (tests slow it down)
        elif self._mode == "pool":
            while self._pending:  # n tasks run, n more wait queued: the workers stay busy while we merge
                done, self._pending = wait(self._pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    yield fut.result()
                self._fill(self._pool.submit, _run_pooled)
        else:
            for fut in self._completed:
                part = fut.result()
                self._pending.discard(fut)
                fut.release()
                nxt = next(self._todo, None)
                if nxt is not None:
                    self._completed.add(self._dask_submit(nxt))
                del fut
                yield part


@contextlib.contextmanager
def _dask_client(scheduler: str, workers: int) -> Iterator:
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise InputError("--scheduler", "needs dask.distributed (pip install 'dask[distributed]')") from None
    if scheduler == "local":
        with (
            LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster,
            Client(cluster) as client,
        ):
            yield client
        return
    try:
        client = Client(scheduler, timeout=30)
    except (OSError, ValueError) as e:
        raise InputError("--scheduler", f"cannot reach the dask scheduler {scheduler!r}: {e}") from None
    with client:
        yield client


# --- merging and writing (the parent) ------------------------------------------------------------------
Counts = list  # a tile's summed counts in the making: [(flat index int32, count uint32), ...] partial sums


@dataclass
class TileMerger:
    """Sums the partial histograms of the tasks; a tile is finished once every task that may touch it is in.

    A tile in flight keeps the sparse partial sums it received (8 B per nonzero entry) until they would
    take more than half its dense histogram (rows * cols * 11 uint32: 1.1 MB at 80 x 320), then one dense
    histogram: a sparsely hit tile costs what its points cost, a dense one at most 1.1 MB.
    """

    tiles: tuple[Tile, ...]
    tasks: list[Task]
    hists: dict[int, np.ndarray | Counts] = field(default_factory=dict)
    waiting: np.ndarray = field(init=False)  # (T,) tasks still to come per tile

    def __post_init__(self):
        self.waiting = np.zeros(len(self.tiles), np.int64)
        for task in self.tasks:
            self.waiting[list(task.tiles)] += 1
        self._entries: dict[int, int] = {}

    def untouched(self) -> list[int]:
        """Tiles no task can touch (no file overlaps them): finished from the start, empty."""
        return np.flatnonzero(self.waiting == 0).tolist()

    def add(self, part: Partial) -> list[int]:
        """Merge one task's partial sums; returns the tiles this completes."""
        for t, (nz, vals) in part.hists.items():
            if t not in part.task.tiles:
                raise RuntimeError(f"task {part.task} returned counts for tile {t} it was not planned for")
            held = self.hists.get(t)
            if isinstance(held, np.ndarray):
                held[nz] += vals
                continue
            if held is None:
                held = self.hists[t] = []
            held.append((nz, vals))
            self._entries[t] = self._entries.get(t, 0) + len(nz)
            rows, cols = self.tiles[t].shape
            if self._entries[t] * 2 > rows * cols * SLOTS // 2:  # 8 B per sparse entry vs 4 B per dense one
                hist = self.hists[t] = np.zeros(rows * cols * SLOTS, np.uint32)
                for nz, vals in held:  # nz are unique within one partial: fancy += adds each entry once
                    hist[nz] += vals
                del self._entries[t]
        done = []
        for t in part.task.tiles:
            self.waiting[t] -= 1
            if self.waiting[t] == 0:
                done.append(t)
        return done

    def take(self, t: int) -> np.ndarray | Counts:
        """The summed counts of finished tile t, handed over (the merger forgets them): a dense histogram
        or the list of partial sums (see :func:`finalize_sparse`)."""
        self._entries.pop(t, None)
        return self.hists.pop(t, [])


def occupied_cells(tile: Tile, counts: np.ndarray | Counts) -> tuple[np.ndarray, np.ndarray]:
    """A tile's summed counts (dense histogram or partial sums) -> (ascending flat cell indices of the cells
    with any count (m,), their histogram rows (m, 11) uint32)."""
    if isinstance(counts, np.ndarray):
        nz = np.flatnonzero(counts)
        vals = counts[nz]
    elif not counts:
        nz, vals = np.zeros(0, np.int64), np.zeros(0, np.uint32)
    elif len(counts) == 1:
        nz, vals = counts[0]
    else:  # partial sums of several tasks: sum the entries they share
        nz = np.concatenate([a for a, _ in counts])
        vals = np.concatenate([v for _, v in counts])
        order = np.argsort(nz, kind="stable")
        nz, vals = nz[order], vals[order]
        if len(nz):
            first = np.flatnonzero(np.concatenate([[True], nz[1:] != nz[:-1]]))
            nz, vals = nz[first], np.add.reduceat(vals, first).astype(np.uint32)
    nz = nz.astype(np.int64)
    cell = nz // SLOTS  # non-decreasing, as nz ascends: a cell's entries are adjacent
    new = np.empty(len(cell), bool)
    new[:1] = True
    np.not_equal(cell[1:], cell[:-1], out=new[1:])
    cells, row = cell[new], np.cumsum(new) - 1
    hist = np.zeros((len(cells), SLOTS), np.uint32)
    hist[row, nz - cell * SLOTS] = vals  # entries are unique: plain assignment
    return cells, hist


def finalize_sparse(tile: Tile, counts: np.ndarray | Counts, params: RasterParams = RasterParams()) -> RasterResult:
    """``finalize`` (rasterize.core) of a tile from its summed counts, run on its occupied cells only.

    core.finalize works cell by cell (a cell's rasters depend on its own 11 counts alone), so it runs here
    on the m occupied cells plus one empty cell, laid out as a 1 x (m + 1) tile, and the result is scattered
    back; every unoccupied cell gets the empty cell's values. Equal to ``finalize`` on the dense histogram
    (tested), in a tenth of the time when few cells are hit: the dense form spends ~2 ms per 80 x 320 tile
    in numpy reductions over the 11-long slot axis.
    """
    rows, cols = tile.shape
    cells, hist = occupied_cells(tile, counts)
    m = len(cells)
    packed = np.zeros((m + 1) * SLOTS, np.uint32)  # the last cell stays empty
    packed[: m * SLOTS] = hist.ravel()
    part = finalize(packed, Tile(0.0, 0.0, 0.0, float(m + 1), 1.0, 1.0), params)
    surface = np.full(rows * cols, part.surface[0, m], part.surface.dtype)
    surface[cells] = part.surface[0, :m]
    observed = np.full(rows * cols, part.observed[0, m], part.observed.dtype)
    observed[cells] = part.observed[0, :m]
    objects = np.empty((rows * cols, part.objects.shape[-1]), part.objects.dtype)
    objects[:] = part.objects[0, m]
    objects[cells] = part.objects[0, :m]
    out = np.zeros((rows * cols, part.counts.shape[-1]), part.counts.dtype)
    out[cells] = part.counts[0, :m]
    return RasterResult(
        surface.reshape(rows, cols),
        objects.reshape(rows, cols, -1),
        out.reshape(rows, cols, -1),
        observed.reshape(rows, cols),
        tile,
        params,
        0,
        part.num_in_tile,
        0,
    )


class TileWriter:
    """Finalises and writes finished tiles on ``threads`` threads of the parent while it goes on merging
    (zlib, numpy's reductions and GDAL release the GIL). At most ``2 * threads`` tiles wait, each holding its
    counts; :meth:`submit` blocks beyond that, which bounds the parent's memory when writing is the
    slower side. Per tile: finalize, GeoTIFF (optional), then the NPZ last, atomically (snapseg.infra.atomic): an
    existing NPZ is a complete tile, which is what resume relies on."""

    def __init__(self, out: Path, params: RasterParams, geotiff: bool, crs, threads: int):
        self.out, self.params, self.geotiff, self.crs = out, params, geotiff, crs
        self._pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="snapseg-write")
        self._slots = threading.Semaphore(2 * threads)
        self._futures: set = set()
        self.features: dict[str, dict] = {}  # tile id -> its index.geojson feature
        self.empty: set[str] = set()  # ids of tiles with no point

    def submit(self, name: str, tile: Tile, counts: np.ndarray | Counts) -> None:
        self._slots.acquire()
        try:
            fut = self._pool.submit(self._write, name, tile, counts)
        except BaseException:
            self._slots.release()
            raise
        fut.add_done_callback(lambda _: self._slots.release())
        self._futures.add(fut)
        self._collect([f for f in self._futures if f.done()])  # a failed write stops the run early

    def _write(self, name: str, tile: Tile, counts: np.ndarray | Counts) -> tuple[str, dict, bool]:
        from .output import tile_index_feature, write_geotiff

        result = finalize_sparse(tile, counts, self.params)
        del counts
        if self.geotiff:
            write_geotiff(result, self.out / f"{name}.tif", self.crs)
        result.save(self.out / f"{name}.npz")  # last: an existing NPZ means the tile is complete
        return name, tile_index_feature(name, result), result.num_in_tile == 0

    def _collect(self, done) -> None:
        for fut in done:
            self._futures.discard(fut)
            name, feature, empty = fut.result()
            self.features[name] = feature
            if empty:
                self.empty.add(name)

    def close(self) -> None:
        """Wait for every submitted tile (raises the first write error)."""
        try:
            self._collect(list(as_completed(list(self._futures))))
        finally:
            self._pool.shutdown(wait=True, cancel_futures=True)

    def abort(self) -> None:
        """Drop the tiles not yet started; let the running ones finish their (atomic) writes."""
        self._pool.shutdown(wait=True, cancel_futures=True)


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
    chunk_points: int = 500_000,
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
    (1: in this process) and the parent's writer threads; ``scheduler``: None, ``"local"`` (a dask
    LocalCluster of ``workers`` processes) or a dask scheduler address. ``task_chunks`` chunks of
    ``chunk_points`` make one task. ``shuffle_seed``: run the tasks in a seeded random order (results never
    depend on the order).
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
        nonfinite: dict[int, int] = {}
        with TaskRunner(job, tasks, workers, scheduler) as runner:  # worker processes first, then threads
            writer = TileWriter(out, params, geotiff, crs, min(workers, 6) + 2)  # + 2: fsync waits
            bar = tqdm(
                total=sum(files[i].count or 0 for i in {t.file for t in tasks}),
                unit="pt",
                unit_scale=True,
                desc="rasterize",
                disable=None if progress else True,
                file=sys.stderr,
            )
            try:
                for t in merger.untouched():
                    writer.submit(pending[t].id, job_tiles[t], merger.take(t))
                for part in runner:
                    if files[part.task.file].count is None:
                        bar.total += part.points
                    bar.update(part.points)
                    summary.points += part.points
                    if part.nonfinite:
                        nonfinite[part.task.file] = nonfinite.get(part.task.file, 0) + part.nonfinite
                    for t in merger.add(part):
                        writer.submit(pending[t].id, job_tiles[t], merger.take(t))
                    del part
                writer.close()
            except BaseException:
                writer.abort()
                raise
            finally:
                bar.close()
        index.update(writer.features)
        summary.written = [t.id for t in pending if t.id in writer.features]
        empty = [t.id for t in pending if t.id in writer.empty]
        if empty:
            shown = ", ".join(empty[:3]) + (", ..." if len(empty) > 3 else "")
            summary.warnings.append(
                f"{out}: {len(empty)} of {len(pending)} tiles have no point inside (empty rasters: {shown}; "
                f"index.geojson lists every tile's points)"
            )
        summary.warnings += [
            f"{files[i].path}: dropped {n} points with non-finite coordinates" for i, n in sorted(nonfinite.items())
        ]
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
        raise InputError(
            "--tiles",
            f"the tile list is in {crs.name!r} but the points in {points_crs.name!r}; "
            f"reproject the tile list to the points' CRS (a rotated rectangle does not "
            f"stay one under reprojection, so it is not done here)",
        )


def default_workers() -> int:
    """Worker processes when --workers is not given: the CPUs this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
