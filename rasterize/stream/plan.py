"""Planning the many-tile path: the point files' header facts and the tasks they are split into.

Every file is split into tasks (point ranges of whole chunks; a LAS/LAZ file is read with laspy's seek +
chunked reads, other formats are read whole, one task per file), each with the tiles whose padded box
overlaps the file's bounding box (from the LAS header; unknown for other formats: every tile).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snapseg.data.pointio import detect_format
from snapseg.infra.errors import InputError

LAS_FORMATS = ("las", "laz")  # formats read in chunks, with header bounds and CRS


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
    if fmt not in LAS_FORMATS:
        if fmt == "semantickitti":
            raise InputError(path, "SemanticKITTI scans need --poses, which the many-tile mode does not take")
        return PointFile(path, fmt, None, None)
    import laspy  # lazy: laspy (1 s) only for LAS/LAZ files; dataset mode and the pool workers import this module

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


def check_tiles_crs(tiles_crs: str, points_crs) -> None:
    """InputError unless the tile list's CRS (text of its GeoJSON ``crs`` member) is the points' CRS."""
    from pyproj import CRS  # lazy: pyproj (0.5 s) only for a tile list that carries a CRS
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
