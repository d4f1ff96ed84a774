"""KITTI-format poses and calibration, to accumulate several scans into one z-up world frame.

``poses.txt``: one line per scan, 12 numbers = the 3x4 row-major matrix cam0_first_T_cam0_i (KITTI
odometry: the pose of scan i's left camera in the frame of the first scan's left camera).
``calib.txt``: lines ``KEY: numbers``; ``Tr`` (or ``Tr_velo_to_cam``) is cam0_T_velo, 12 numbers.

KITTI's camera frame has y down and z forward, so accumulating in it would give rasters of the wrong
plane. Like the SemanticKITTI tools, scans are accumulated in the velodyne frame of the first scan
(z up): world_T_velo_i = Tr^-1 @ pose_i @ Tr. Without a calibration the poses are taken as
world_T_sensor directly. Scan i is the one whose file name stem is the integer i (``000123.bin``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from snapseg.errors import InputError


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
