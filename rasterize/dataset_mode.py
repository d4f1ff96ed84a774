"""Dataset mode: rasterize every segment's labelled points over each of its tiles.

For each segment, the point files of one kind (``lidar`` or ``sfm``; by default lidar when the dataset has
lidar files, else sfm) are read once (each with its
recorded class map and label attribute) and binned over every tile whose raster
``DATASET/rasters/<segment>/<tile>.npz`` (DatasetReader.raster_path) does not exist yet. Rasters
are written atomically, so an existing file is a finished one and a rerun resumes where it stopped.

A run that would write no raster (no segment has point files of the kind), or only rasters without a
labelled cell (every point unlabelled, or none in a tile), is refused with an InputError that says why and
what to pass, before anything is written: a segment's rasters are written as soon as one of them has a
labelled cell; the others wait until one segment has (or a raster from an earlier run exists).
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from snapseg.data.classes import IGNORED, NO_SURFACE, get_class_map
from snapseg.data.dataset import POINT_KINDS, DatasetReader
from snapseg.data.outputs import DatasetFolder
from snapseg.geo.georef import same_crs
from snapseg.infra.errors import InputError
from snapseg.infra.progress import bar as progress_bar

from .config import RasterConfig
from .core import bin_points, result_warnings
from .sources import PointSource, load_sources
from .stream.plan import inspect_file


@dataclass
class RasterizeResult:
    """What :func:`rasterize_dataset` did: the dataset whose rasters/ it wrote, the raster files written and those
    already there, and its warnings."""

    data: DatasetFolder
    written: list[Path] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)  # already done (a rerun resumes)
    warnings: list[str] = field(default_factory=list)


@dataclass
class _Job:
    root: Path
    segment: str
    kind: str
    tiles: list[str]  # tile ids still to do
    params: RasterConfig
    defer: bool = False  # write nothing unless one of the rasters has a labelled cell


@dataclass
class _Outcome:
    written: list[Path]
    warnings: list[str]
    labelled: bool  # one of the rasters has a labelled cell (a surface class or an object)
    points: int = 0  # points of the segment's files
    labelled_points: int = 0  # of them with a snapseg class (not ignored / 255)


def _run_job(job: _Job) -> _Outcome:
    """Rasterize one segment's pending tiles (with ``job.defer``: only when one has a labelled cell). An
    InputError (picklable) reaches the caller from a worker process as it is."""
    reader = DatasetReader(job.root)
    seg = reader.segment(job.segment)
    sources = []
    for rec in seg.points:
        if rec.kind != job.kind:
            continue
        path = reader.path(rec.file)
        try:
            name = rec.class_map
            cmap = get_class_map(reader.path(name) if name.endswith(".json") else name)
        except InputError as e:
            raise InputError(path, f"class map of points {rec.id!r}: {e.problem}") from None
        origin = _las_origin(path, reader) if path.suffix.lower() in (".las", ".laz") else None
        sources.append(PointSource(path, cmap, "auto", rec.label_attribute, origin))
    points = load_sources(sources)
    results, warns, nonfinite = [], [], False
    for tile_id in job.tiles:
        result = bin_points(points.xyz, points.ids, seg.tile(tile_id).tile, job.params)
        out = reader.raster_path(job.segment, tile_id)
        warns += [f"{out}: {w}" for w in result_warnings(result) if "non-finite" not in w]
        results.append((out, result))
        nonfinite |= result.num_nonfinite > 0
    if nonfinite:
        warns += [f"{f}: dropped {n} points with non-finite coordinates" for f, n in points.nonfinite_by_file().items()]
    labelled = any(bool((r.surface != NO_SURFACE).any() or r.objects.any()) for _, r in results)
    written = [r.save(out) for out, r in results] if labelled or not job.defer else []
    return _Outcome(written, warns, labelled, len(points.ids), int((points.ids != IGNORED).sum()))


def _las_origin(path: Path, reader: DatasetReader) -> tuple[float, float, float]:
    """LAS/LAZ files of a dataset hold CRS coordinates: check the header's CRS against the dataset's and
    return the dataset origin to subtract (docs/format.md, Points)."""
    crs, georef = inspect_file(path).crs, reader.georef
    if crs is not None and georef.crs is not None:
        want = georef.pyproj_crs()
        if not same_crs(crs, want):
            raise InputError(
                path,
                f"its CRS {crs.name!r} differs from the dataset's {want.name!r} "
                f"({reader.root / 'dataset.json'}); reproject the file first",
            )
    return georef.origin


def rasterize_dataset(
    root: str | Path,
    kind: str = "auto",
    workers: int = 1,
    params: RasterConfig = RasterConfig(),
    overwrite: bool = False,
    progress: bool = True,
) -> RasterizeResult:
    """Write the rasters of every tile of every segment of the dataset at ``root`` (see module doc).

    ``kind`` "auto" (the default): "lidar" when a segment has lidar point files, else "sfm" when one has sfm
    point files, else "lidar". ``workers`` > 1 runs segments in that many processes. Segments without point files of ``kind``
    are skipped with a warning. Returns a :class:`RasterizeResult`: the paths written and skipped, the warnings. InputError, with
    nothing written, when no raster would be written or none would have a labelled cell (module doc).
    """
    if kind not in (*POINT_KINDS, "auto"):
        raise InputError(root, f"unknown point kind {kind!r}; expected auto or one of {POINT_KINDS}")
    if workers < 1:
        raise InputError(None, f"--workers must be >= 1, got {workers}")
    reader = DatasetReader(root)
    reader.validate()
    if kind == "auto":
        kind = auto_kind(reader)
    summary, jobs, kinds = _plan_jobs(reader, kind, params, overwrite)
    if not jobs and not summary.skipped:
        raise InputError(reader.root, _nothing_to_write(kind, kinds))
    bar = progress_bar(total=sum(len(j.tiles) for j in jobs), desc="rasterize", unit="tile", enabled=progress)
    deferred: list[_Job] = []
    counts = [0, 0]  # points, labelled points

    def collect(job: _Job, outcome: _Outcome):
        if job.defer and not outcome.labelled:
            deferred.append(job)  # written (with its warnings) once another segment has labelled cells
        else:
            summary.written += outcome.written
            summary.warnings += outcome.warnings
            bar.update(len(outcome.written))
        counts[0] += outcome.points
        counts[1] += outcome.labelled_points

    try:
        _run_jobs(jobs, workers, collect)
        if deferred and not summary.written and not summary.skipped:
            n = sum(len(j.tiles) for j in deferred)
            raise InputError(reader.root, _no_labelled_cell(kind, n, *counts))
        _run_jobs([_Job(j.root, j.segment, j.kind, j.tiles, j.params) for j in deferred], workers, collect)
    finally:
        bar.close()
    return summary


def auto_kind(reader: DatasetReader) -> str:
    """The point kind a dataset run uses by default: lidar when any segment has lidar files, else sfm when any
    has sfm files, else lidar (refused later as a dataset without point files)."""
    kinds = {p.kind for seg in reader.segments() for p in seg.points}
    return "sfm" if "lidar" not in kinds and "sfm" in kinds else "lidar"


def _plan_jobs(
    reader: DatasetReader, kind: str, params: RasterConfig, overwrite: bool
) -> tuple[RasterizeResult, list[_Job], set[str]]:
    """One job per segment with tiles to write (those existing are skipped unless ``overwrite``), the summary
    so far (skipped rasters, segments without ``kind`` points) and the point kinds the dataset has."""
    summary = RasterizeResult(DatasetFolder(reader.root))
    jobs = []
    kinds: set[str] = set()
    for seg in reader.segments():
        kinds |= {p.kind for p in seg.points}
        if not any(p.kind == kind for p in seg.points):
            summary.warnings.append(f"{reader.root / 'segments' / seg.id}: no {kind!r} point files; tiles skipped")
            continue
        todo = []
        for t in seg.tiles:
            out = reader.raster_path(seg.id, t.id)
            if out.exists() and not overwrite:
                summary.skipped.append(out)
            else:
                todo.append(t.id)
        if todo:
            jobs.append(_Job(reader.root, seg.id, kind, todo, params, defer=True))
    return summary, jobs, kinds


def _run_jobs(jobs: list[_Job], workers: int, collect) -> None:
    if workers == 1 or len(jobs) <= 1:
        for job in jobs:
            collect(job, _run_job(job))
    else:
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs))) as pool:
            futures = {pool.submit(_run_job, job): job for job in jobs}
            for fut in as_completed(futures):
                collect(futures[fut], fut.result())


def _nothing_to_write(kind: str, kinds: set[str]) -> str:
    """Why a dataset run would write no raster, and what to pass."""
    if kind not in kinds and kinds:
        other = sorted(kinds)
        return (
            f"no segment has {kind!r} point files, so no raster would be written; the dataset has "
            f"{' and '.join(map(repr, other))} point files: pass --kind {other[0]}"
        )
    if kind in kinds:  # and no tile to do nor done
        return (
            f"the segments with {kind!r} point files have no tiles, so no raster would be written; "
            f"lay the dataset out first (snapseg layout)"
        )
    return (
        "the dataset has no point files, so no raster would be written; add labelled points to its segments "
        "(docs/format.md, Points)"
    )


def _no_labelled_cell(kind: str, rasters: int, points: int, labelled: int) -> str:
    """Why a dataset run would write only rasters without a labelled cell, and what to pass."""
    head = f"none of the {rasters} rasters would have a labelled cell, so none is written: "
    if labelled == 0:
        fix = (
            "import the capture with --labels (masks or label images, docs/import.md)"
            if kind == "sfm"
            else "give the point files labels their class map knows (docs/format.md, Points)"
        )
        return head + f"all {points} {kind!r} points are unlabelled (255 or a class the map ignores); {fix}"
    return (
        head + f"the {labelled} labelled {kind!r} points of {points} fall outside every tile (or below the raster "
        f"thresholds min_surface_points / object_min_points); check the tiles and the points' frame"
    )
