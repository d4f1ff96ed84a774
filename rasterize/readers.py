"""Readers for labelled point files: PLY / PCD / NPZ (snapseg.data.pointio, open3d), LAS / LAZ (laspy),
SemanticKITTI ``.bin`` + ``.label``.

Every reader returns ``(xyz, labels)``: xyz (N, 3) float64 in the file's own frame, labels (N,) integer
source ids (to be mapped by a :class:`snapseg.data.classes.ClassMap`). Bad files raise InputError naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from snapseg.data.pointio import read_labelled_points
from snapseg.infra.errors import InputError

FORMATS = ("auto", "ply", "pcd", "las", "laz", "semantickitti", "npz")
_SUFFIX_FORMAT = {".ply": "ply", ".pcd": "pcd", ".las": "las", ".laz": "laz", ".bin": "semantickitti", ".npz": "npz"}


def detect_format(path: str | Path, fmt: str = "auto") -> str:
    """The reader for ``path``: ``fmt`` itself, or from the suffix when ``fmt`` is "auto"."""
    path = Path(path)
    if fmt not in FORMATS:
        raise InputError(path, f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")
    if fmt != "auto":
        return fmt
    found = _SUFFIX_FORMAT.get(path.suffix.lower())
    if found is None:
        raise InputError(
            path,
            f"unknown point file format {path.suffix or '(no suffix)'!r}; expected "
            f"{', '.join(sorted(_SUFFIX_FORMAT))} or --format",
        )
    return found


def read_points(path: str | Path, fmt: str = "auto", label_attribute: str = "labels") -> tuple[np.ndarray, np.ndarray]:
    """Read one labelled point file -> (xyz (N, 3) float64, labels (N,) integer).

    ``label_attribute``: name of the PLY/PCD point attribute holding the labels.
    """
    path = Path(path)
    fmt = detect_format(path, fmt)
    if not path.is_file():
        raise InputError(path, "file does not exist")
    if fmt in ("ply", "pcd", "npz"):
        if path.suffix.lower() != f".{fmt}":
            raise InputError(path, f"format {fmt} needs a .{fmt} file name")
        return read_labelled_points(path, label_attribute)
    if fmt in ("las", "laz"):
        return read_las(path)
    return read_semantickitti(path)


def read_las(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """LAS / LAZ (laspy; LAZ decoded by lazrs) -> (scaled xyz (N, 3) float64, classification (N,) uint8)."""
    import laspy

    path = Path(path)
    try:
        las = laspy.read(path)
        xyz = np.empty((len(las.points), 3), np.float64)
        xyz[:, 0], xyz[:, 1], xyz[:, 2] = las.x, las.y, las.z
        labels = np.asarray(las.classification, np.uint8)
    except Exception as e:  # laspy, lazrs and numpy errors of a truncated or foreign file
        raise InputError(path, f"not a readable LAS/LAZ file ({type(e).__name__}: {e})") from None
    return xyz, labels


def semantickitti_label_path(bin_path: str | Path) -> Path:
    """The ``.label`` beside a ``.bin`` (same folder), or in the KITTI layout ``../labels/<stem>.label``."""
    bin_path = Path(bin_path)
    beside = bin_path.with_suffix(".label")
    if beside.is_file():
        return beside
    kitti = bin_path.parent.parent / "labels" / f"{bin_path.stem}.label"
    if kitti.is_file():
        return kitti
    raise InputError(bin_path, f"no label file: looked for {beside} and {kitti}")


def read_semantickitti(bin_path: str | Path, label_path: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """SemanticKITTI scan: ``.bin`` float32 (N, 4) x, y, z, remission + ``.label`` uint32 (N,).

    Returns xyz (N, 3) float64 in the sensor (velodyne) frame and the raw uint32 labels (semantic id =
    value & 0xFFFF, applied by the ``semantickitti`` class map).
    """
    bin_path = Path(bin_path)
    label_path = semantickitti_label_path(bin_path) if label_path is None else Path(label_path)
    size = bin_path.stat().st_size
    if size % 16:
        raise InputError(bin_path, f"truncated scan: {size} bytes is not a whole number of 16-byte points")
    lsize = label_path.stat().st_size
    if lsize % 4:
        raise InputError(label_path, f"truncated label file: {lsize} bytes is not a whole number of uint32 labels")
    if lsize // 4 != size // 16:
        raise InputError(label_path, f"has {lsize // 4} labels but {bin_path.name} has {size // 16} points")
    scan = np.fromfile(bin_path, np.float32).reshape(-1, 4)
    labels = np.fromfile(label_path, np.uint32)
    return scan[:, :3].astype(np.float64), labels
