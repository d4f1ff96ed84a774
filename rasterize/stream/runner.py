"""Running the tasks of the many-tile path: the work of one task (in a worker) and the pool that runs them.

A task bins each chunk of its points only into the tiles it touches (:class:`rasterize.stream.index.TileGrid`)
and returns its partial integer histograms, sparse: the nonzero entries per touched tile
(:class:`Partial`). :class:`TaskRunner` runs the tasks in this process, in a process pool or on dask, at
most ``2 * workers`` in flight. Memory per worker: one chunk and the task's partials, not the cloud.
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass

import numpy as np

from snapseg.data.classes import ClassMap
from snapseg.data.pointio import read_points
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError

from ..core import SLOTS, count_nonfinite, slot_keys
from .index import TileGrid
from .plan import LAS_FORMATS, PointFile, Task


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


def chunks(job: Job, task: Task) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(xyz (n, 3) float64, labels (n,) integer) chunks of the task's points, in file order. The arrays of a
    LAS chunk are overwritten by the next one: use them before advancing."""
    f = job.files[task.file]
    if f.fmt not in LAS_FORMATS:
        xyz, labels = read_points(f.path, f.fmt, job.label_attribute)
        for a in range(0, len(xyz), job.chunk_points):
            yield xyz[a : a + job.chunk_points], labels[a : a + job.chunk_points]
        return
    import laspy  # lazy: laspy (1 s) only for LAS/LAZ files, in each pool worker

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
    for xyz, labels in chunks(job, task):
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
            _TRIM = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _TRIM = False
    if _TRIM:
        _TRIM(0)


_TRIM = None


# --- running the tasks -----------------------------------------------------------------------------------
_WORKER_JOB: Job | None = None  # the job of a pool worker process, set once by its initializer


def init_worker(job: Job) -> None:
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
                ProcessPoolExecutor(max_workers=n, initializer=init_worker, initargs=(self.job,))
            )
            self._stack.callback(self._cancel)
            self._fill(self._pool.submit, _run_pooled)  # the first submit forks all n workers
        elif self._mode == "dask":
            self._client = self._stack.enter_context(dask_client(self.scheduler, self.workers))
            self._job_f = self._client.scatter(self.job, broadcast=True)
            self._window = 2 * max(1, sum(self._client.nthreads().values()))  # a remote cluster's own size
            from dask.distributed import as_completed as dask_completed  # lazy: dask (2 s) only with --scheduler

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
def dask_client(scheduler: str, workers: int) -> Iterator:
    try:
        from dask.distributed import Client, LocalCluster  # lazy: dask (2 s) only with --scheduler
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
