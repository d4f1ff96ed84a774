"""Labelled point clouds: the dataset's own formats, PLY (integer label attribute) and NPZ, and the readers
of every labelled point file (PLY / PCD / NPZ, LAS / LAZ with laspy, SemanticKITTI ``.bin`` + ``.label``), shared
by ``snapseg rasterize`` and ``snapseg import points``.

PLY is read and written with open3d's tensor API; labels are stored as int32 (open3d cannot write
int64 attributes). NPZ holds ``xyz`` (N, 3) float and ``labels`` (N,) integer, no pickle.
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np

from snapseg.infra.atomic import atomic_path, save_npz
from snapseg.infra.errors import InputError


def write_labelled_ply(path: str | Path, xyz: np.ndarray, labels: np.ndarray, attribute: str = "labels") -> None:
    """Write points (N, 3) float and labels (N,) as a binary PLY with an int32 attribute, atomically."""
    import open3d as o3d  # lazy: open3d (2 s); `snapseg rasterize --help` reaches this module

    pcd = o3d.t.geometry.PointCloud()
    pcd.point.positions = o3d.core.Tensor(np.ascontiguousarray(xyz, np.float64))
    pcd.point[attribute] = o3d.core.Tensor(np.ascontiguousarray(labels, np.int32).reshape(-1, 1))
    with atomic_path(path) as tmp:
        if not o3d.t.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
            raise OSError(f"open3d failed to write {path}")


def read_labelled_points(path: str | Path, attribute: str = "labels") -> tuple[np.ndarray, np.ndarray]:
    """Read (xyz (N, 3) float64, labels (N,) int64) from a .ply/.pcd (open3d) or .npz file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file does not exist")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                if "xyz" not in z or "labels" not in z:
                    raise InputError(path, f"NPZ needs arrays 'xyz' and 'labels', has {sorted(z.files)}")
                xyz, labels = z["xyz"], z["labels"]
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise InputError(path, f"not a readable NPZ file ({e})") from None
        except zlib.error as e:
            raise InputError(path, f"damaged NPZ file ({e})") from None
    elif suffix in (".ply", ".pcd"):
        import open3d as o3d  # lazy: open3d (2 s); `snapseg rasterize --help` reaches this module

        if suffix == ".ply":
            check_ply_complete(path)
        pcd = o3d.t.io.read_point_cloud(str(path))
        if "positions" not in pcd.point:
            raise InputError(path, "no points could be read (empty, truncated or not a point cloud)")
        xyz = pcd.point.positions.numpy()
        if attribute not in pcd.point:
            have = sorted(k for k in pcd.point if k != "positions")
            raise InputError(path, f"no label attribute {attribute!r} (attributes: {have or 'none'})")
        labels = pcd.point[attribute].numpy().reshape(-1)
    else:
        raise InputError(path, f"unknown point file format {suffix!r}; expected .ply, .pcd or .npz")
    xyz = np.asarray(xyz, np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(path, f"xyz must have shape (N, 3), got {xyz.shape}")
    if labels.shape != (len(xyz),):
        raise InputError(path, f"labels must have shape ({len(xyz)},), got {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise InputError(path, f"labels must be integers, got dtype {labels.dtype}")
    return xyz, labels.astype(np.int64)


def write_points_npz(path: str | Path, xyz: np.ndarray, labels: np.ndarray) -> None:
    save_npz(path, xyz=np.asarray(xyz, np.float64), labels=np.asarray(labels, np.int32))


_PLY_SIZES = {
    "char": 1,
    "uchar": 1,
    "int8": 1,
    "uint8": 1,
    "short": 2,
    "ushort": 2,
    "int16": 2,
    "uint16": 2,
    "int": 4,
    "uint": 4,
    "int32": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}


def check_ply_complete(path: str | Path) -> None:
    """Raise InputError if a PLY file holds fewer bytes (binary) or lines (ASCII) than its header
    declares. open3d reads a truncated PLY with only a printed warning and returns garbage points."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(65536)
        end = head.find(b"end_header")
        if not head.startswith(b"ply") or end < 0:
            raise InputError(path, "not a PLY file (no 'ply' magic or no 'end_header')")
        body_start = head.index(b"\n", end) + 1 if b"\n" in head[end:] else len(head)
        fmt, elements = None, []  # [(count, stride or None if it has list properties)]
        for line in head[:end].decode("ascii", "replace").splitlines():
            words = line.split()
            if not words:
                continue
            if words[0] == "format" and len(words) > 1:
                fmt = words[1]
            elif words[0] == "element" and len(words) == 3:
                elements.append([int(words[2]), 0])
            elif words[0] == "property" and elements:
                if len(words) > 1 and words[1] == "list":
                    elements[-1][1] = None
                elif elements[-1][1] is not None:
                    elements[-1][1] += _PLY_SIZES.get(words[1], 0)
        size = path.stat().st_size - body_start
        if fmt in ("binary_little_endian", "binary_big_endian"):
            need, exact = 0, True
            for count, stride in elements:
                if stride is None:
                    exact = False
                    break
                need += count * stride
            if exact and size < need:
                raise InputError(path, f"truncated PLY: header declares {need} data bytes, file holds {size}")
        elif fmt == "ascii":
            f.seek(body_start)
            lines = sum(1 for ln in f if ln.strip())
            need = sum(count for count, _ in elements)
            if lines < need:
                raise InputError(path, f"truncated PLY: header declares {need} data lines, file holds {lines}")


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
    import laspy  # lazy: laspy (1 s); `snapseg rasterize --help` reaches this module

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
