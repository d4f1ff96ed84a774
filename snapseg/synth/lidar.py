"""Simulated sensors that make labelled points: multi-beam LiDAR sweeps and SfM-like surface points."""

from __future__ import annotations

import numpy as np

from .presets import LIDAR_FOV_DEG, LIDAR_HEIGHT, LIDAR_RANGE_NOISE, SFM_LABEL_NOISE, SFM_POSITION_NOISE
from .render import Renderer


def lidar_sweeps(
    renderer: Renderer,
    centres: np.ndarray,
    beams: int,
    azimuth_step_deg: float,
    max_range: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Sweeps of a spinning multi-beam LiDAR at street-frame sensor centres (S, 3).

    Beams are spread evenly over LIDAR_FOV_DEG in elevation; one firing per ``azimuth_step_deg``.
    Returns street-frame points (N, 3) float64 with Gaussian range noise and their class ids (N,) int32;
    misses and returns beyond ``max_range`` are dropped.
    """
    el = np.radians(np.linspace(*LIDAR_FOV_DEG, beams))
    az = np.radians(np.arange(0.0, 360.0, azimuth_step_deg))
    E, A = np.meshgrid(el, az, indexing="ij")
    dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    pts, labels = [], []
    for c in centres:
        origins = np.broadcast_to(c, dirs.shape)
        hits = renderer.cast(origins.astype(np.float32), dirs.astype(np.float32))
        ok = hits.hit & (hits.t < max_range)
        r = hits.t[ok] + rng.normal(0.0, LIDAR_RANGE_NOISE, ok.sum())
        pts.append(c + dirs[ok] * r[:, None])
        labels.append(hits.cls[ok])
    return np.concatenate(pts), np.concatenate(labels).astype(np.int32)


def lidar_centres(x0: float, x1: float, step: float, y: float) -> np.ndarray:
    """Sensor centres (S, 3) every ``step`` metres along the lane at street-frame y."""
    xs = np.arange(x0, x1 + 1e-6, step)
    return np.stack([xs, np.full_like(xs, y), np.full_like(xs, LIDAR_HEIGHT)], 1)


def sfm_points(
    points: list[np.ndarray],
    labels: list[np.ndarray],
    cams: list[tuple[np.ndarray, dict]],
    depths: list[np.ndarray],
    label_ids: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulation-like points: surface samples of each view that at least one other view also sees.

    ``points``/``labels``: per view, candidate surface points (M, 3) and their true labels (M,), both in
    the street frame; ``cams``: per view (street_T_cam (4, 4), intrinsics dict fx, fy, cx, cy, width,
    height); ``depths``: per view z-depth images (H, W) metres. A point counts as seen by a view when it
    projects inside it and its depth agrees with the depth image within 3% + 5 cm.
    Returns points (N, 3) with SFM_POSITION_NOISE and labels (N,) int32 of which SFM_LABEL_NOISE are
    replaced by a different random id from ``label_ids``.
    """
    keep_p, keep_l = [], []
    for i, (p, lab) in enumerate(zip(points, labels)):
        seen = np.zeros(len(p), np.int32)
        for j, ((T, K), depth) in enumerate(zip(cams, depths)):
            if j == i:
                continue
            pc = (p - T[:3, 3]) @ T[:3, :3]
            z = pc[:, 2]
            front = z > 0.1
            u = K["fx"] * pc[:, 0] / np.where(front, z, 1) + K["cx"]
            v = K["fy"] * pc[:, 1] / np.where(front, z, 1) + K["cy"]
            inside = front & (u >= 0) & (u < K["width"]) & (v >= 0) & (v < K["height"])
            d = np.full(len(p), np.inf, np.float32)
            d[inside] = depth[v[inside].astype(np.int64), u[inside].astype(np.int64)]
            seen += inside & (np.abs(d - z) < 0.03 * z + 0.05)
        keep_p.append(p[seen >= 1])
        keep_l.append(lab[seen >= 1])
    xyz = np.concatenate(keep_p) + rng.normal(0.0, SFM_POSITION_NOISE, (sum(len(p) for p in keep_p), 3))
    lab = np.concatenate(keep_l).astype(np.int32)
    noisy = rng.random(len(lab)) < SFM_LABEL_NOISE
    others = rng.choice(label_ids, size=len(lab))
    same = others == lab
    others[same] = label_ids[(np.searchsorted(label_ids, others[same]) + 1) % len(label_ids)]
    lab[noisy] = others[noisy]
    return xyz, lab


def bev_top_labels(
    xyz: np.ndarray, labels: np.ndarray, origin: tuple[float, float], gsd: float, shape: tuple[int, int]
) -> np.ndarray:
    """Label of the top-most point in each cell of a north-up grid (H, W) (255 where empty).

    Cell (row, col) covers x in [x0 + col*gsd, ...) and y in (y0 - (row+1)*gsd, y0 - row*gsd].
    """
    H, W = shape
    col = np.floor((xyz[:, 0] - origin[0]) / gsd).astype(np.int64)
    row = np.floor((origin[1] - xyz[:, 1]) / gsd).astype(np.int64)
    ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    cell, z, lab = row[ok] * W + col[ok], xyz[ok, 2], labels[ok]
    order = np.lexsort((z, cell))  # by cell, then height: the last of each cell is the top-most
    cell, lab = cell[order], lab[order]
    last = np.r_[cell[1:] != cell[:-1], True]
    out = np.full(H * W, 255, np.int64)
    out[cell[last]] = lab[last]
    return out.reshape(H, W)
