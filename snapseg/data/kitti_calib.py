"""KITTI-format poses and calibration, to accumulate several scans into one z-up world frame.

``poses.txt``: one line per scan, 12 numbers = the 3x4 row-major matrix cam0_first_T_cam0_i (KITTI
odometry: the pose of scan i's left camera in the frame of the first scan's left camera).
``calib.txt``: lines ``KEY: numbers``; ``Tr`` (or ``Tr_velo_to_cam``) is cam0_T_velo, 12 numbers.

KITTI's camera frame has y down and z forward, so accumulating in it would give rasters of the wrong
plane. Like the SemanticKITTI tools, scans are accumulated in the velodyne frame of the first scan
(z up): world_T_velo_i = Tr^-1 @ pose_i @ Tr. Without a calibration the poses are taken as
world_T_sensor directly. Scan i is the one whose file name stem is the integer i (``000123.bin``).

The odometry ``calib.txt`` also holds ``P0``..``P3``: the 3x4 projection matrices of the four rectified
cameras, in the rectified frame of camera 0 (:func:`read_calib_file`, :func:`rectified_camera`).
``times.txt``: one time per scan, seconds since the start of the sequence (:func:`read_times`).
SemanticKITTI scans (``.bin`` float32 x, y, z, remission) and labels (``.label`` uint32, semantic id =
value & 0xFFFF, instance id = value >> 16) are read by :func:`read_scan` and :func:`read_labels`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snapseg.infra.errors import InputError


def _matrix_3x4(values: list[str], path: Path, where: str) -> np.ndarray:
    try:
        nums = np.array([float(v) for v in values], np.float64)
    except ValueError:
        raise InputError(path, f"{where}: expected numbers") from None
    if nums.shape != (12,):
        raise InputError(path, f"{where}: expected 12 numbers (a 3x4 matrix), got {len(nums)}")
    if not np.isfinite(nums).all():
        raise InputError(path, f"{where}: numbers must be finite")
    m = np.eye(4)
    m[:3] = nums.reshape(3, 4)
    return m


def _read_lines(path: Path, what: str) -> list[str]:
    try:
        return path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read {what}: {e}") from None


def read_poses(path: str | Path) -> np.ndarray:
    """poses.txt -> (S, 4, 4) float64, one homogeneous matrix per line."""
    path = Path(path)
    lines = _read_lines(path, "poses")
    poses = [_matrix_3x4(ln.split(), path, f"line {i}") for i, ln in enumerate(lines, 1) if ln.strip()]
    if not poses:
        raise InputError(path, "no poses in the file")
    return np.stack(poses)


def read_calib(path: str | Path) -> np.ndarray:
    """calib.txt -> cam0_T_velo (4, 4) float64 from its ``Tr:`` (or ``Tr_velo_to_cam:``) line."""
    path = Path(path)
    for ln in _read_lines(path, "calibration"):
        key, _, rest = ln.partition(":")
        if key.strip() in ("Tr", "Tr_velo_to_cam"):
            m = _matrix_3x4(rest.split(), path, key.strip())
            if abs(np.linalg.det(m[:3, :3]) - 1) > 1e-3:
                raise InputError(path, f"{key.strip()}: rotation part is not a rotation")
            return m
    raise InputError(path, "no 'Tr:' line (velodyne to camera 0)")


def scan_index(path: str | Path) -> int:
    """Scan number from a KITTI file name (``000123.bin`` -> 123)."""
    path = Path(path)
    if not path.stem.isdigit():
        raise InputError(path, "file name is not a scan number (expected e.g. 000123.bin) to look up its pose")
    return int(path.stem)


def world_T_scans(poses: np.ndarray, calib: np.ndarray | None) -> np.ndarray:
    """(S, 4, 4) KITTI poses (+ optional cam0_T_velo) -> world_T_velo (S, 4, 4), world = first velodyne frame."""
    if calib is None:
        return poses
    return np.linalg.inv(calib) @ poses @ calib


def transform_points(world_T_scan: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points (N, 3) -> (N, 3) float64."""
    return xyz @ world_T_scan[:3, :3].T + world_T_scan[:3, 3]


@dataclass
class KittiCalib:
    """An odometry ``calib.txt``: ``P`` maps camera index k -> the 3x4 projection matrix ``Pk`` (rectified
    camera-0 frame to pixels of camera k, OpenCV pixel-centre convention); ``Tr`` is cam0_T_velo (4, 4)."""

    P: dict[int, np.ndarray]
    Tr: np.ndarray


def read_calib_file(path: str | Path) -> KittiCalib:
    """Parse every ``P<k>:`` line (3x4) and the ``Tr:`` (or ``Tr_velo_to_cam:``) line of a calib.txt."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "calibration file does not exist")
    P: dict[int, np.ndarray] = {}
    for ln in _read_lines(path, "calibration"):
        key, _, rest = ln.partition(":")
        key = key.strip()
        if len(key) == 2 and key[0] == "P" and key[1].isdigit():
            P[int(key[1])] = _matrix_3x4(rest.split(), path, key)[:3]
    return KittiCalib(P, read_calib(path))


def rectified_camera(P: np.ndarray, path: str | Path, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Split a rectified projection matrix ``Pk = K [I | t]`` (3, 4) into K (3, 3) and cam0_T_camk (4, 4).

    A point X (3,) of the rectified camera-0 frame projects to camera k at ``K (X + t)``, so camera k's
    coordinates are X + t: camk_T_cam0 = [I | t] and cam0_T_camk = [I | -t] (camera k's centre is at -t
    in camera 0). With t = K^-1 Pk[:, 3]. KITTI sequence 00: t2 = (+0.06, ...), so camera 2 sits 0.06 m
    left of camera 0 (-x); t3 = (-0.47, ...), camera 3 sits 0.47 m right of it.
    """
    K = np.asarray(P, np.float64)[:, :3]
    if abs(K[0, 1]) > 1e-9 or abs(K[1, 0]) > 1e-9 or not np.allclose(K[2], [0, 0, 1]) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(
            path,
            f"P{k}: not a rectified projection matrix K [I | t] (its left 3x3 must be an "
            f"upper-triangular K with no skew, last row [0, 0, 1])",
        )
    t = np.linalg.solve(K, np.asarray(P, np.float64)[:, 3])
    cam0_T_camk = np.eye(4)
    cam0_T_camk[:3, 3] = -t
    return K, cam0_T_camk


def read_times(path: str | Path) -> np.ndarray:
    """times.txt -> (S,) float64 seconds since the start of the sequence, one per scan."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "times file does not exist")
    out = []
    for i, ln in enumerate(_read_lines(path, "times"), 1):
        if not ln.strip():
            continue
        try:
            out.append(float(ln))
        except ValueError:
            raise InputError(path, f"line {i}: expected one number (seconds), got {ln.strip()!r}") from None
    times = np.array(out, np.float64)
    if not np.isfinite(times).all():
        raise InputError(path, "times must be finite")
    return times


def read_scan(path: str | Path) -> np.ndarray:
    """A velodyne ``.bin`` -> (N, 4) float32 x, y, z (velodyne frame, metres), remission."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "scan file does not exist")
    size = path.stat().st_size
    if size % 16:
        raise InputError(path, f"truncated scan: {size} bytes is not a whole number of 16-byte points")
    return np.fromfile(path, np.float32).reshape(-1, 4)


def read_labels(path: str | Path, n: int | None = None) -> np.ndarray:
    """A SemanticKITTI ``.label`` -> (N,) uint32 raw labels; ``n``: the scan's point count, checked."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "label file does not exist")
    size = path.stat().st_size
    if size % 4:
        raise InputError(path, f"truncated label file: {size} bytes is not a whole number of uint32 labels")
    if n is not None and size // 4 != n:
        raise InputError(path, f"has {size // 4} labels but its scan has {n} points")
    return np.fromfile(path, np.uint32)
