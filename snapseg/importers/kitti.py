"""`snapseg import kitti ROOT --sequence NN --out DATASET`: a KITTI odometry sequence as a capture.

Layout read (the KITTI odometry downloads, SemanticKITTI labels optional)::

    ROOT/sequences/NN/{calib.txt, times.txt, image_0..3/<frame:06d>.png, velodyne/<frame:06d>.bin,
                       labels/<frame:06d>.label}
    ROOT/poses/NN.txt  or  ROOT/sequences/NN/poses.txt    cam0_first_T_cam0_i, one 3x4 row per frame

Frames. World = the velodyne frame of frame 0 (x forward, y left, z up, metres; KITTI has no CRS, so the
capture's Georef is empty). With Tr = cam0_T_velo and pose_i = cam0_0_T_cam0_i (:mod:`snapseg.data.kitti_calib`):

    world_T_velo_i  = Tr^-1 @ pose_i @ Tr
    world_T_camk_i  = Tr^-1 @ pose_i @ cam0_T_camk,   cam0_T_camk = [I | -K^-1 Pk[:, 3]]

(the rectified Pk = K [I | t] maps camera-0 coordinates X to camera k's K (X + t)). Camera k is a
distortion-free pinhole (the images are rectified) with K = Pk[:, :3]; cx, cy are K's plus 0.5 (corner
convention). The rotation of each world_T_cam is projected onto SO(3) (KITTI's text poses carry ~1e-7
errors).

Views: id ``<cam>_<frame:06d>`` (cam = ``image_k``), sequence ``NN-image_k`` (one per camera stream),
capture ``NN``, platform ``car``, time ``--start-time`` + times.txt. Images are hard-linked (or copied) to
``images/image_k/<frame>.png``.

LiDAR: the scans of the kept frames are moved into the world frame and written ``--scans-per-file`` at a
time to ``points/scans_<first frame:06d>.npz`` (xyz float64, labels int32: the raw SemanticKITTI value
with its instance id in the upper 16 bits, read through the ``semantickitti`` class map). Each file is
voxel-downsampled at ``--voxel`` metres, keeping the first point of each voxel (0 = keep every point).
Without labels (no ``labels/`` folder, or ``--no-labels``) every point gets label 0 (``unlabeled``): the
geometry is kept but the rasterizer ignores it. Without a ``velodyne/`` folder no point file is written.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from snapseg.data.capture import Capture, place_file
from snapseg.data.dataset import CameraSpec, PointCloud, View
from snapseg.data.kitti_calib import (
    read_calib_file,
    read_labels,
    read_poses,
    read_scan,
    read_times,
    rectified_camera,
    transform_points,
    world_T_scans,
)
from snapseg.data.pointio import write_points_npz
from snapseg.geo.georef import Georef
from snapseg.infra.errors import InputError
from snapseg.infra.progress import log


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", type=Path, metavar="ROOT", help="KITTI odometry folder (holds sequences/ and poses/)")
    p.add_argument("--sequence", required=True, metavar="NN", help="sequence id, e.g. 00")
    p.add_argument("--cameras", default="2", metavar="K[,K]", help="camera indices 0-3 to import (image_K)")
    p.add_argument("--every", type=int, default=1, metavar="K", help="keep every K-th frame")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="keep at most N frames")
    p.add_argument(
        "--start-time",
        type=float,
        default=0.0,
        metavar="T",
        help="Unix time (s) of the sequence's first frame; times.txt is added to it",
    )
    p.add_argument(
        "--labels",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="use SemanticKITTI labels/ (default: when the folder exists)",
    )
    p.add_argument(
        "--voxel",
        type=float,
        default=0.05,
        metavar="M",
        help="voxel size (m) of the point files, first point per voxel kept; 0 keeps all",
    )
    p.add_argument("--scans-per-file", type=int, default=10, metavar="N", help="scans accumulated per point file")


def _project_rotation(T: np.ndarray) -> np.ndarray:
    """The 4x4 transform with its rotation replaced by the nearest rotation matrix (SVD)."""
    u, _, vt = np.linalg.svd(T[:3, :3])
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    out = T.copy()
    out[:3, :3] = r
    return out


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the image file's header (PIL reads only the header)."""

    if not path.is_file():
        raise InputError(path, "image file does not exist")
    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, UnidentifiedImageError) as e:
        raise InputError(path, f"not a readable image: {e}") from None


def voxel_first(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """Indices (M,) into xyz (N, 3) of the first point of every occupied voxel of size ``voxel``, sorted."""
    if voxel <= 0 or len(xyz) == 0:
        return np.arange(len(xyz))
    cells = np.floor(xyz / voxel).astype(np.int64)
    cells -= cells.min(0)
    span = cells.max(0) + 1
    key = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, first = np.unique(key, return_index=True)
    return np.sort(first)


def _frames(n: int, every: int, max_frames: int | None) -> list[int]:
    if every < 1:
        raise InputError("--every", f"must be >= 1, got {every}")
    if max_frames is not None and max_frames < 1:
        raise InputError("--max-frames", f"must be >= 1, got {max_frames}")
    return list(range(0, n, every))[:max_frames]


def _cameras(text: str) -> list[int]:
    try:
        cams = [int(c) for c in text.split(",") if c.strip()]
    except ValueError:
        raise InputError("--cameras", f"expected camera indices like 2,3, got {text!r}") from None
    if not cams or any(c not in range(4) for c in cams) or len(set(cams)) != len(cams):
        raise InputError("--cameras", f"expected distinct camera indices 0-3, got {text!r}")
    return cams


def read(args: argparse.Namespace, root: Path) -> Capture:
    """Read the sequence, place its images and point files under ``root`` and return the Capture."""
    seq = str(args.sequence)
    seq_dir = args.root / "sequences" / seq
    if not seq_dir.is_dir() and seq.isdigit() and (args.root / "sequences" / seq.zfill(2)).is_dir():
        seq = seq.zfill(2)
        seq_dir = args.root / "sequences" / seq
    if not seq_dir.is_dir():
        raise InputError(seq_dir, "sequence folder does not exist (expected ROOT/sequences/NN)")
    cams = _cameras(args.cameras)
    if args.scans_per_file < 1:
        raise InputError("--scans-per-file", f"must be >= 1, got {args.scans_per_file}")
    if args.voxel < 0:
        raise InputError("--voxel", f"must be >= 0, got {args.voxel}")

    calib = read_calib_file(seq_dir / "calib.txt")
    pose_files = [args.root / "poses" / f"{seq}.txt", seq_dir / "poses.txt"]
    pose_file = next((p for p in pose_files if p.is_file()), None)
    if pose_file is None:
        raise InputError(
            pose_files[0],
            f"no poses: neither this file nor {pose_files[1]} exists "
            f"(KITTI test sequences 11-21 have no ground-truth poses)",
        )
    poses = read_poses(pose_file)
    times = read_times(seq_dir / "times.txt")
    if len(times) < len(poses):
        raise InputError(seq_dir / "times.txt", f"has {len(times)} times but {pose_file} has {len(poses)} poses")
    frames = _frames(len(poses), args.every, args.max_frames)
    velo_inv = np.linalg.inv(calib.Tr)

    views: list[View] = []
    for k in cams:
        if k not in calib.P:
            raise InputError(seq_dir / "calib.txt", f"no 'P{k}:' line for camera {k}")
        K, cam0_T_camk = rectified_camera(calib.P[k], seq_dir / "calib.txt", k)
        cam = f"image_{k}"
        for i in frames:
            src = seq_dir / cam / f"{i:06d}.png"
            w, h = _image_size(src)
            spec = CameraSpec(
                "pinhole", w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5, [0.0] * 5
            )
            world_T_cam = _project_rotation(velo_inv @ poses[i] @ cam0_T_camk)
            rel = place_file(src, root, f"images/{cam}/{i:06d}.png")
            views.append(
                View(
                    f"{cam}_{i:06d}",
                    rel,
                    spec,
                    world_T_cam,
                    float(args.start_time + times[i]),
                    "car",
                    f"{seq}-{cam}",
                    seq,
                )
            )

    points = _write_points(args, seq_dir, root, poses, calib.Tr, frames)
    return Capture(f"kitti-{seq}", "kitti", Georef(), views, points, [])


def _write_points(
    args: argparse.Namespace, seq_dir: Path, root: Path, poses: np.ndarray, Tr: np.ndarray, frames: list[int]
) -> list[PointCloud]:
    """Accumulate the kept frames' scans into world (first velodyne frame) point files; their records."""

    velo_dir, label_dir = seq_dir / "velodyne", seq_dir / "labels"
    if not velo_dir.is_dir():
        log.info(f"note: {velo_dir}: no velodyne folder; the capture has no point clouds")
        return []
    use_labels = label_dir.is_dir() if args.labels is None else args.labels
    if use_labels and not label_dir.is_dir():
        raise InputError(label_dir, "label folder does not exist (--labels was given)")
    world_T_velo = world_T_scans(poses, Tr)
    records: list[PointCloud] = []
    for start in range(0, len(frames), args.scans_per_file):
        chunk = frames[start : start + args.scans_per_file]
        xyz, labels = [], []
        for i in chunk:
            scan = read_scan(velo_dir / f"{i:06d}.bin")
            xyz.append(transform_points(world_T_velo[i], scan[:, :3].astype(np.float64)))
            labels.append(
                read_labels(label_dir / f"{i:06d}.label", len(scan)) if use_labels else np.zeros(len(scan), np.uint32)
            )
        xyz_all, lab_all = np.concatenate(xyz), np.concatenate(labels)
        keep = voxel_first(xyz_all, args.voxel)
        pid = f"scans_{chunk[0]:06d}"
        rel = f"points/{pid}.npz"
        # the uint32 raw value as int32 bits: the class map's & 0xFFFF still finds the semantic id
        write_points_npz(root / rel, xyz_all[keep], lab_all[keep].view(np.int32))
        records.append(PointCloud(pid, rel, "lidar", "semantickitti"))
    return records
