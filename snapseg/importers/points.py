"""`snapseg import points FILE... --data DATASET --classes asprs|semantickitti|MAP.json`: add labelled point
files to the segments of an existing dataset.

Inputs are read by the rasterizer's own readers (:mod:`snapseg.data.pointio`): LAS / LAZ (laspy), PLY / PCD /
NPZ, SemanticKITTI ``.bin`` + ``.label``. A LAS/LAZ file holds CRS coordinates: its header CRS, if it has one,
must equal the dataset's, and the dataset origin is subtracted (as ``snapseg rasterize`` does); every other
format is in the dataset's local frame. A LAS/LAZ file whose points are all class 0 (created, never
classified) is refused.

Each file goes to the segments (of ``--segment``, default all) whose tile footprints hold at least one of its
points; a file that covers none is refused. Files stay where they are: a Points record stores the path
relative to the dataset root when the file is inside it, else its absolute path (docs/format.md, Points). Only
the segments' ``segment.json`` change (written atomically); every file is checked before anything is written.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snapseg.data.capture import FILE as CAPTURE
from snapseg.data.classes import class_map_names, get_class_map
from snapseg.data.dataset import POINT_KINDS, DatasetReader, DatasetWriter, PointCloud, Segment
from snapseg.data.pointio import detect_format, read_points
from snapseg.geo.georef import Georef, same_crs
from snapseg.infra.atomic import read_json, write_json
from snapseg.infra.errors import InputError

LAS_FORMATS = ("las", "laz")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", type=Path, nargs="+", metavar="FILE", help="LAS/LAZ, PLY, PCD, NPZ or SemanticKITTI .bin")
    p.add_argument("--data", type=Path, required=True, metavar="DATASET", help="dataset folder to add them to")
    p.add_argument(
        "--classes",
        required=True,
        metavar="MAP",
        help="class map of the files' labels: asprs, semantickitti (or another registered name) or a MAP.json",
    )
    p.add_argument("--kind", default="lidar", choices=POINT_KINDS, help="point kind recorded for the files")
    p.add_argument(
        "--segment",
        action="append",
        default=None,
        metavar="ID",
        help="add the files only to this segment (repeatable; default: every segment they cover)",
    )


@dataclass
class _Planned:
    path: Path  # resolved input file
    record_path: str  # as recorded in the Points record
    segments: list[str]  # segment ids whose tiles the file covers


def record_path(path: Path, root: Path) -> str:
    """``path`` relative to the dataset root when inside it, else absolute (docs/format.md, Points)."""
    path, root = path.resolve(), root.resolve()
    return path.relative_to(root).as_posix() if path.is_relative_to(root) else str(path)


def _class_map(classes: str, root: Path) -> str:
    """The Points record's class map: a registered name, or the MAP.json path (relative or absolute)."""
    if classes in class_map_names():
        return classes
    path = Path(classes)
    if not classes.endswith(".json"):
        raise InputError(
            None,
            f"--classes: unknown class map {classes!r}; expected one of {', '.join(class_map_names())} or a .json file",
        )
    if not path.is_file():
        raise InputError(path, "class map file does not exist")
    get_class_map(path)  # InputError naming the file when it is not a valid map
    return record_path(path, root)


def _check_las(path: Path, labels: np.ndarray, georef: Georef, dataset_json: Path) -> None:
    """A LAS/LAZ file needs a classification and the dataset's CRS (when its header has one)."""
    import laspy  # lazy: laspy (1 s), kept off `snapseg import --help`

    if not len(labels) or not labels.any():
        raise InputError(path, "has no classification (every point is class 0, never classified); classify it first")
    try:
        with laspy.open(path) as f:
            crs = f.header.parse_crs()
    except Exception as e:  # laspy / pyproj errors of an unreadable CRS record
        raise InputError(path, f"unreadable CRS in the LAS header ({type(e).__name__}: {e})") from None
    if crs is None:
        return
    want = georef.pyproj_crs()
    if want is None:
        raise InputError(path, f"has CRS {crs.name!r} but the dataset has none ({dataset_json})")
    if not same_crs(crs, want):
        raise InputError(
            path, f"its CRS {crs.name!r} differs from the dataset's {want.name!r} ({dataset_json}); reproject it first"
        )


def covered_segments(xyz: np.ndarray, segments: list[Segment]) -> list[str]:
    """Ids of the segments with a tile whose footprint holds one of the (finite) points ``xyz`` (N, 3)."""
    xy = xyz[np.isfinite(xyz).all(axis=1), :2]
    out = []
    for seg in segments:
        if any(bool(t.tile.world_to_cell(xy)[2].any()) for t in seg.tiles):
            out.append(seg.id)
    return out


def local_points(path: Path, georef: Georef, dataset_json: Path) -> np.ndarray:
    """The points of ``path`` (N, 3) float64 in the dataset's local metres: a LAS/LAZ file's CRS (and
    classification) checked and the origin subtracted; other formats as they are."""
    fmt = detect_format(path)
    xyz, labels = read_points(path, fmt)
    if fmt in LAS_FORMATS:
        _check_las(path, labels, georef, dataset_json)
        xyz = xyz - np.asarray(georef.origin, np.float64)
    return xyz


def _span(xyz: np.ndarray) -> str:
    ok = xyz[np.isfinite(xyz).all(axis=1)]
    if not len(ok):
        return "it has no finite point"
    return (
        f"its {len(ok)} points span x {ok[:, 0].min():.1f}..{ok[:, 0].max():.1f}, "
        f"y {ok[:, 1].min():.1f}..{ok[:, 1].max():.1f} in the dataset frame"
    )


def _plan_file(file: Path, reader: DatasetReader, segments: list[Segment]) -> _Planned:
    path = file.resolve()
    xyz = local_points(path, reader.georef, reader.root / "dataset.json")
    covered = covered_segments(xyz, segments)
    if not covered:
        n = sum(len(s.tiles) for s in segments)
        raise InputError(
            path, f"covers none of the {n} tiles of {len(segments)} segments of {reader.root}; {_span(xyz)}"
        )
    return _Planned(path, record_path(path, reader.root), covered)


def attach_points(root: Path, georef: Georef, segments: list[Segment], rec: PointCloud) -> list[str]:
    """Add the imported point file ``rec`` (a Points record of capture.json's ``imported_points``) to the
    ``segments`` (in place) whose tiles it covers, as ``snapseg import points`` did; the caller writes them.
    Returns notes (a file that covers none of them). InputError when the file cannot be read or placed."""
    root = Path(root)
    path = Path(rec.file) if Path(rec.file).is_absolute() else root / rec.file
    if not path.is_file():
        raise InputError(path, f"imported point file recorded in {root / CAPTURE} does not exist")
    xyz = local_points(path, georef, root / CAPTURE)
    covered = set(covered_segments(xyz, segments))
    for seg in segments:
        if seg.id in covered:
            _add_record(seg, PointCloud(path.stem, rec.file, rec.kind, rec.class_map, rec.label_attribute))
    if not covered:
        return [f"{rec.file}: covers none of the new tiles ({_span(xyz)}); not attached"]
    return []


def record_in_capture(root: Path, records: list[PointCloud]) -> bool:
    """Record the imported files in ``root/capture.json`` (``imported_points``, replacing records of the same
    file) so that ``snapseg layout`` re-attaches them; False when the dataset has no capture.json."""
    cap = Path(root) / CAPTURE
    if not cap.is_file():
        return False
    d = read_json(cap)
    files = {r.file for r in records}
    kept = [p for p in d.get("imported_points") or [] if p.get("file") not in files]
    d["imported_points"] = kept + [r.to_dict() for r in records]
    write_json(cap, d)
    return True


def _select_segments(reader: DatasetReader, wanted: list[str] | None) -> list[Segment]:
    if not wanted:
        return reader.segments()
    unknown = [s for s in wanted if s not in reader.segment_ids]
    if unknown:
        raise InputError(
            reader.root / "dataset.json", f"--segment: unknown segment {unknown[0]!r}; it has {reader.segment_ids}"
        )
    return [reader.segment(s) for s in dict.fromkeys(wanted)]


def _add_record(seg: Segment, rec: PointCloud) -> None:
    """Add ``rec`` (replacing a record of the same file); its id is the file stem, made unique."""
    seg.points = [p for p in seg.points if p.file != rec.file]
    ids = {p.id for p in seg.points}
    base, n = rec.id, 2
    while rec.id in ids:
        rec.id, n = f"{base}_{n}", n + 1
    seg.points.append(rec)


def run(args: argparse.Namespace) -> int:
    """Check every file, then add its Points records to the segments it covers and rewrite their segment.json."""
    root: Path = args.data
    reader = DatasetReader(root)
    reader.validate()
    cmap = _class_map(args.classes, root)
    segments = _select_segments(reader, args.segment)
    for f in args.files:
        if not f.is_file():
            raise InputError(f, "point file does not exist")
    planned = [_plan_file(f, reader, segments) for f in args.files]
    changed: dict[str, Segment] = {}
    for p in planned:
        for sid in p.segments:
            seg = changed.setdefault(sid, reader.segment(sid))
            _add_record(seg, PointCloud(p.path.stem, p.record_path, args.kind, cmap, "labels"))
    writer = DatasetWriter(root, reader.name)
    for seg in changed.values():
        writer.write_segment(seg)
    recorded = record_in_capture(root, [PointCloud(p.path.stem, p.record_path, args.kind, cmap) for p in planned])
    for p in planned:
        print(
            f"{root}: {p.record_path} ({args.kind}, classes {cmap}) added to {len(p.segments)} of "
            f"{len(reader.segment_ids)} segments: {', '.join(p.segments)}"
            + (f"; recorded in {CAPTURE}" if recorded else "")
        )
    return 0
