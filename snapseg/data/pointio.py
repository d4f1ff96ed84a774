"""Labelled point clouds in the dataset's own formats: PLY (integer label attribute) and NPZ.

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
    import open3d as o3d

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
        import open3d as o3d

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
