"""The LiDAR part of `snapseg export`: one LAS 1.4 file per segment (LAZ when laspy has a LAZ backend) and
``classes.json``, the class map that ``snapseg import points --classes`` reads back.

- Points: every ``lidar`` point file of the segment (a file listed by several segments goes with the first),
  in CRS coordinates (local + origin). Scale 0.0001 m on every axis (0.1 mm steps: a point moves by at most
  0.05 mm), offset the origin plus the file's rounded (1 m) centre, so the int32 coordinates reach +-214 km
  around it; a wider file is refused.
- Classification (LAS 1.4 point format 6, 8 bits): each point's label through its record's class map, then
  ASPRS codes where ASPRS has the class (road surface 11, building 6, high vegetation 5 for tree), user codes
  64+ for the other snapseg classes (:data:`LAS_CODES`), 71+ for the synthetic city's extra ids (when the
  class map is ``snapseg``; the city's car, terrain, ...), and 1 (unclassified) for every other label (no
  label, an id the class map ignores). classes.json maps the snapseg classes' codes back; the other codes
  stay unlisted, so they are ignored on import exactly as the original labels were.
"""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np

from snapseg.data.classes import CLASSES, IGNORED, SYNTH_EXTRA_IDS, get_class_map
from snapseg.data.dataset import DatasetReader
from snapseg.data.pointio import read_points
from snapseg.geo.georef import Georef
from snapseg.infra.atomic import atomic_path, write_json
from snapseg.infra.errors import InputError
from snapseg.infra.progress import bar

# snapseg class -> LAS classification: ASPRS where it has the class, else user-definable codes (64-255).
LAS_CODES: dict[str, int] = {
    "road": 11,  # ASPRS road surface
    "sidewalk": 64,
    "crosswalk": 65,
    "building": 6,  # ASPRS building
    "tree": 5,  # ASPRS high vegetation
    "fence": 66,
    "pole": 67,
    "street_light": 68,
    "traffic_sign": 69,
    "traffic_light": 70,
}
SYNTH_CODES: dict[int, int] = {src: 71 + k for k, src in enumerate(sorted(SYNTH_EXTRA_IDS))}  # car 71, ...
UNCLASSIFIED = 1  # ASPRS "unclassified": no label, or a label the class map ignores
SCALE = 1e-4  # metres per LAS integer step
INT32 = 2**31 - 1


def las_suffix() -> str:
    """``.laz`` when laspy can write LAZ (lazrs or laszip), else ``.las``."""
    return ".laz" if laspy.LazBackend.detect_available() else ".las"


def class_map_doc() -> dict:
    """classes.json: ``{"name", "map": {code: class}}`` (snapseg.data.classes.load_class_map_json), with the
    unlisted codes explained under ``"other"`` (ignored by the reader)."""
    other = {str(UNCLASSIFIED): "unclassified (no label, or a label its class map ignores)"}
    other.update({str(code): f"synthetic {SYNTH_EXTRA_IDS[src]}" for src, code in SYNTH_CODES.items()})
    return {
        "name": "snapseg-export",
        "map": {str(code): name for name, code in sorted(LAS_CODES.items(), key=lambda kv: kv[1])},
        "other": other,
    }


def las_classes(labels: np.ndarray, class_map: str, reader: DatasetReader) -> np.ndarray:
    """Source labels (N,) of a Points record with class map ``class_map`` (a registered name or a .json
    path, dataset-relative or absolute, as the rasterizer resolves it) -> LAS codes (N,) uint8."""
    cmap = get_class_map(reader.path(class_map) if class_map.endswith(".json") else class_map)
    ids = cmap.apply(labels)
    lut = np.array([LAS_CODES[c] for c in CLASSES], np.uint8)
    out = np.full(len(labels), UNCLASSIFIED, np.uint8)
    known = ids != IGNORED
    out[known] = lut[ids[known]]
    if cmap.name == "snapseg":
        for src, code in SYNTH_CODES.items():
            out[np.asarray(labels) == src] = code
    return out


def segment_points(reader: DatasetReader, seg, done: set[Path]) -> tuple[np.ndarray, np.ndarray] | None:
    """The segment's LiDAR files not written yet: xyz (N, 3) local metres, LAS codes (N,); None if none."""
    xyz, codes = [], []
    origin = np.asarray(reader.georef.origin, np.float64)
    for p in seg.points:
        path = reader.path(p.file).resolve()
        if p.kind != "lidar" or path in done:
            continue
        done.add(path)
        pts, labels = read_points(path, label_attribute=p.label_attribute)
        if path.suffix.lower() in (".las", ".laz"):
            pts = pts - origin  # LAS/LAZ hold CRS coordinates
        xyz.append(pts)
        codes.append(las_classes(labels, p.class_map, reader))
    return (np.concatenate(xyz), np.concatenate(codes)) if xyz else None


def write_las(path: Path, xyz: np.ndarray, codes: np.ndarray, georef: Georef) -> None:
    """Points xyz (N, 3) local metres with LAS codes (N,) as LAS 1.4 point format 6 in the CRS, atomically."""
    ok = np.isfinite(xyz).all(axis=1)
    xyz, codes = xyz[ok], codes[ok]
    centre = np.round((xyz.min(0) + xyz.max(0)) / 2) if len(xyz) else np.zeros(3)
    steps = np.round((xyz - centre) / SCALE)
    if len(steps) and np.abs(steps).max() > INT32:
        raise InputError(path, f"points span more than {2 * INT32 * SCALE / 1000:.0f} km: too wide for one LAS file")
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.full(3, SCALE)
    header.offsets = centre + np.asarray(georef.origin, np.float64)
    header.add_crs(georef.pyproj_crs())
    las = laspy.LasData(header)
    las.X, las.Y, las.Z = (steps[:, k].astype(np.int32) for k in range(3))
    las.classification = codes
    with atomic_path(path) as tmp:
        las.write(str(tmp))


def write_lidar(reader: DatasetReader, georef: Georef, out: Path) -> dict[str, int]:
    """``out/lidar/<segment><.laz|.las>`` per segment with LiDAR points and ``out/classes.json``; returns
    {file (relative to out): points}."""
    suffix, written, done = las_suffix(), {}, set()
    for seg in bar(reader.segments(), desc="lidar", unit="segment", leave=False):
        got = segment_points(reader, seg, done)
        if got is None:
            continue
        rel = f"lidar/{seg.id}{suffix}"
        write_las(out / rel, *got, georef)
        written[rel] = int(np.isfinite(got[0]).all(axis=1).sum())
    if written:
        write_json(out / "classes.json", class_map_doc())
    return written
