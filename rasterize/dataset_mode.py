"""Dataset mode: rasterize every segment's labelled points over each of its tiles.

For each segment, the point files of one kind (``lidar`` or ``sfm``) are read once (each with its
recorded class map and label attribute) and binned over every tile whose raster
``DATASET/rasters/<segment>/<tile>.npz`` (DatasetReader.raster_path) does not exist yet. Rasters
are written atomically, so an existing file is a finished one and a rerun resumes where it stopped.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from snapseg.data.classes import get_class_map
from snapseg.data.dataset import POINT_KINDS, DatasetReader
from snapseg.geo.georef import same_crs
from snapseg.infra.errors import InputError
from snapseg.infra.progress import bar as progress_bar

from .core import RasterConfig, bin_points, result_warnings
from .plan import inspect_file
from .sources import PointSource, load_sources


@dataclass
class DatasetSummary:
    written: list[Path] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)  # already done
    warnings: list[str] = field(default_factory=list)


@dataclass
class _Job:
    root: Path
    segment: str
    kind: str
    tiles: list[str]  # tile ids still to do
    params: RasterConfig


def _run_job(job: _Job) -> tuple[list[Path], list[str]]:
    """Rasterize one segment's pending tiles -> (written, warnings). An InputError (picklable) reaches the
    caller from a worker process as it is."""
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
    written, warns, nonfinite = [], [], False
    for tile_id in job.tiles:
        result = bin_points(points.xyz, points.ids, seg.tile(tile_id).tile, job.params)
        out = reader.raster_path(job.segment, tile_id)
        warns += [f"{out}: {w}" for w in result_warnings(result) if "non-finite" not in w]
        written.append(result.save(out))
        nonfinite |= result.num_nonfinite > 0
    if nonfinite:
        warns += [f"{f}: dropped {n} points with non-finite coordinates" for f, n in points.nonfinite_by_file().items()]
    return written, warns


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
    kind: str = "lidar",
    workers: int = 1,
    params: RasterConfig = RasterConfig(),
    overwrite: bool = False,
    progress: bool = True,
) -> DatasetSummary:
    """Write the rasters of every tile of every segment of the dataset at ``root`` (see module doc).

    ``workers`` > 1 runs segments in that many processes. Segments without point files of ``kind``
    are skipped with a warning. Returns the paths written and skipped and the warnings.
    """
    if kind not in POINT_KINDS:
        raise InputError(root, f"unknown point kind {kind!r}; expected one of {POINT_KINDS}")
    if workers < 1:
        raise InputError(None, f"--workers must be >= 1, got {workers}")
    reader = DatasetReader(root)
    reader.validate()
    summary = DatasetSummary()
    jobs = []
    for seg in reader.segments():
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
            jobs.append(_Job(reader.root, seg.id, kind, todo, params))
    bar = progress_bar(total=sum(len(j.tiles) for j in jobs), desc="rasterize", unit="tile", enabled=progress)

    def collect(outcome):
        written, warns = outcome
        summary.written += written
        summary.warnings += warns
        bar.update(len(written))

    try:
        if workers == 1 or len(jobs) <= 1:
            for job in jobs:
                collect(_run_job(job))
        else:
            with ProcessPoolExecutor(max_workers=min(workers, len(jobs))) as pool:
                futures = [pool.submit(_run_job, job) for job in jobs]
                for fut in as_completed(futures):
                    collect(fut.result())
    finally:
        bar.close()
    return summary
