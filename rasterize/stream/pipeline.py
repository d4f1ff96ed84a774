"""Many-tile rasterization: stream point files in chunks into thousands of tiles with bounded memory.

The streaming path, one module per step:

- :mod:`rasterize.stream.plan`: header facts of the point files (:func:`~rasterize.stream.plan.inspect_file`) and their
  split into tasks (point ranges of whole chunks; a LAS/LAZ file is read with laspy's seek + chunked reads,
  other formats are read whole, one task per file), each with the tiles its file's bounding box overlaps;
- :mod:`rasterize.stream.index`: a uniform grid of cells a quarter of a tile's short side (:class:`TileGrid`)
  that lists, per grid cell, the tiles whose padded footprint overlaps it; a chunk's points are paired with
  the tiles of their cell and each tile runs the exact cell test of :func:`rasterize.core.bin_points` on
  its candidates (about 1.5x the points it keeps);
- :mod:`rasterize.stream.runner`: a task bins its chunks and returns its partial integer histograms (sparse: the
  nonzero entries per touched tile); tasks run in this process, a process pool or on dask;
- :mod:`rasterize.stream.merge`: the parent only merges: it keeps a tile's sparse partial sums (or, once they
  would outgrow it, its dense histogram) until every task whose file's bounding box overlaps the tile is in
  (integer addition: any task order and any number of workers give the same sums);
- :mod:`rasterize.stream.writer`: writer threads (:class:`TileWriter`) finalise the tile
  (:func:`~rasterize.stream.merge.finalize_sparse`: core's ``finalize`` on the occupied cells) and write
  ``<id>.tif`` and then ``<id>.npz`` atomically while the parent goes on merging;
- this module: :func:`rasterize_tiles`, which chains them under a :class:`StreamConfig`.

At most ``2 * workers`` tasks are in flight and at most ``2 * threads`` tiles wait for a writer. Memory:
one chunk per worker, the in-flight tasks' partials and the tiles in flight (their counts, at most 1.1 MB
each at 80 x 320), not the cloud.

Frames: tiles and points in one world frame (the points' CRS); xyz (N, 3) float64.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from snapseg.data.classes import ClassMap
from snapseg.infra.errors import InputError

from ..config import RasterConfig
from ..core import RasterResult
from ..output import tile_index_feature, write_geotiff, write_index
from .index import TileGrid, footprint_boxes
from .merge import TileMerger
from .plan import PointFile, Task, check_tiles_crs, common_crs, inspect_file, plan_tasks
from .runner import Job, TaskRunner
from .tiles_list import NamedTile
from .writer import TileWriter


@dataclass(frozen=True)
class StreamConfig:
    """How the many-tile path reads, runs and writes (what the rasters mean is :class:`RasterConfig`)."""

    fmt: str = "auto"  # input format of the point files (auto: from each file's suffix)
    label_attribute: str = "labels"  # PLY/PCD point attribute holding the labels
    workers: int = 1  # worker processes (1: in this process); also sizes the parent's writer threads
    scheduler: str | None = None  # None, "local" (a dask LocalCluster of `workers` processes) or an address
    chunk_points: int = 500_000  # points read and binned at a time
    task_chunks: int = 4  # chunks of `chunk_points` that make one task
    geotiff: bool = False  # also write <id>.tif (surface + object bands) beside each <id>.npz
    progress: bool = True  # show a progress bar on stderr
    shuffle_seed: int | None = None  # run the tasks in a seeded random order (results never depend on it)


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
    config: StreamConfig = StreamConfig(),
    *,
    params: RasterConfig = RasterConfig(),
    tiles_crs: str | None = None,
) -> CitySummary:
    """Rasterize every tile of ``tiles`` from all ``inputs`` into ``out/<id>.npz`` (+ ``<id>.tif`` with
    ``config.geotiff``) and ``out/index.geojson``. See the module doc and docs/rasterize.md.

    Tiles whose ``<id>.npz`` exists are skipped (writes are atomic: an existing file is complete); with
    ``geotiff`` a missing ``<id>.tif`` of such a tile is made from its NPZ. ``tiles_crs``: the CRS text of
    the tile list, which must be the points' CRS.
    """
    out = Path(out)
    for name, v in (("--workers", config.workers), ("--chunk-points", config.chunk_points)):
        if v < 1:
            raise InputError(name, f"must be >= 1, got {v}")
    files = [inspect_file(p, config.fmt) for p in inputs]
    crs = common_crs(files)
    if tiles_crs is not None and crs is not None:
        check_tiles_crs(tiles_crs, crs)
    summary = CitySummary()
    pending, done_before = [], []
    for t in tiles:
        (done_before if (out / f"{t.id}.npz").exists() else pending).append(t)
    summary.skipped = [t.id for t in done_before]
    if config.geotiff:
        write_missing_geotiffs(out, done_before, crs)
    out.mkdir(parents=True, exist_ok=True)
    index: dict[str, dict] = {}
    if pending:
        index.update(rasterize_pending(files, pending, class_map, out, config, params, crs, summary))
    for t in done_before:
        index[t.id] = tile_index_feature(t.id, RasterResult.load(out / f"{t.id}.npz"))
    write_index(out / "index.geojson", [index[t.id] for t in tiles], crs)
    return summary


def write_missing_geotiffs(out: Path, done: list[NamedTile], crs) -> None:
    """A run without --geotiff before: make the missing GeoTIFFs of the finished tiles from their NPZs."""
    for t in done:
        if not (out / f"{t.id}.tif").exists():
            write_geotiff(RasterResult.load(out / f"{t.id}.npz"), out / f"{t.id}.tif", crs)


def rasterize_pending(
    files: list[PointFile],
    pending: list[NamedTile],
    class_map: ClassMap,
    out: Path,
    config: StreamConfig,
    params: RasterConfig,
    crs,
    summary: CitySummary,
) -> dict[str, dict]:
    """Plan, run, merge and write the tiles not done yet -> their index features; ``summary`` gets the ids
    written, the points read and the warnings."""
    job_tiles = tuple(t.tile for t in pending)
    grid = TileGrid.build(list(job_tiles))
    job = Job(tuple(files), job_tiles, grid, class_map, config.label_attribute, config.chunk_points)
    tasks = plan_tasks(files, footprint_boxes(list(job_tiles)), config.chunk_points * config.task_chunks)
    if config.shuffle_seed is not None:
        tasks = [tasks[i] for i in np.random.default_rng(config.shuffle_seed).permutation(len(tasks))]
    merger = TileMerger(job_tiles, tasks)
    with TaskRunner(job, tasks, config.workers, config.scheduler) as runner:  # worker processes first, then threads
        writer = TileWriter(out, params, config.geotiff, crs, min(config.workers, 6) + 2)  # + 2: fsync waits
        bar = points_bar(files, tasks, config.progress)
        try:
            nonfinite = merge_and_write(runner, merger, writer, pending, files, bar, summary)
            writer.close()
        except BaseException:
            writer.abort()
            raise
        finally:
            bar.close()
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
    return writer.features


def points_bar(files: list[PointFile], tasks: list[Task], enabled: bool):
    """A tqdm bar over the points of the planned tasks' files (grown as files of unknown size are read)."""
    return tqdm(
        total=sum(files[i].count or 0 for i in {t.file for t in tasks}),
        unit="pt",
        unit_scale=True,
        desc="rasterize",
        disable=None if enabled else True,
        file=sys.stderr,
    )


def merge_and_write(
    runner: TaskRunner,
    merger: TileMerger,
    writer: TileWriter,
    pending: list[NamedTile],
    files: list[PointFile],
    bar,
    summary: CitySummary,
) -> dict[int, int]:
    """Merge the partials as the runner yields them and hand every finished tile to the writer -> points
    with a non-finite coordinate per file index; ``summary.points`` counts the points read."""
    nonfinite: dict[int, int] = {}
    for t in merger.untouched():
        writer.submit(pending[t].id, merger.tiles[t], merger.take(t))
    for part in runner:
        if files[part.task.file].count is None:
            bar.total += part.points
        bar.update(part.points)
        summary.points += part.points
        if part.nonfinite:
            nonfinite[part.task.file] = nonfinite.get(part.task.file, 0) + part.nonfinite
        for t in merger.add(part):
            writer.submit(pending[t].id, merger.tiles[t], merger.take(t))
        del part
    return nonfinite


def default_workers() -> int:
    """Worker processes when --workers is not given: the CPUs this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
