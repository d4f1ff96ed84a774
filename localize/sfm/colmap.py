"""COLMAP plumbing of the SfM+SIFT baseline (localize.sfm.baseline): its settings, snapseg cameras and images as
COLMAP's, and COLMAP's SIFT extraction and matching options.

Both snapseg and COLMAP put pixel (0, 0) at the top-left CORNER of the top-left pixel (snapseg/geo/cameras.py;
COLMAP's models.h, see snapseg/importers/colmap.py, which converts the other way), so f and c are copied as they
are: pinhole without distortion -> PINHOLE, with distortion -> OPENCV (k3 = 0) or FULL_OPENCV (k3 != 0,
k4..k6 = 0), fisheye -> OPENCV_FISHEYE. snapseg's ``max_fov`` has no COLMAP counterpart (COLMAP projects any
point in front of the camera).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import pycolmap
import torch
from torch import Tensor

from snapseg.geo.cameras import Camera


@dataclass
class SfmConfig:
    """Settings of the SfM+SIFT baseline (COLMAP's defaults unless said)."""

    max_features: int = 8192  # SIFT features per image
    first_octave: int = -1  # -1: SIFT starts on the 2x upsampled image (COLMAP's default)
    peak_threshold: float = 0.02 / 3  # SIFT detection threshold (COLMAP's default)
    max_ratio: float = 0.8  # matching: Lowe's ratio test
    max_distance: float = 0.7  # matching: largest descriptor distance
    cross_check: bool = True  # matching: mutual nearest neighbours only
    guided: bool = True  # map pairs: matching guided by the known poses (else COLMAP's pose-free verification)
    epipolar_max_error: float = 4.0  # guided matching: largest distance to the epipolar line, pixels
    exhaustive_max_images: int = 30  # match all pairs up to this many map views, else spatial pairs
    spatial_neighbors: int = 10  # spatial matching: nearest map views (by camera centre) paired with each
    min_pair_matches: int = 3  # triangulation ignores image pairs with fewer matches (COLMAP: 15)
    min_tri_angle: float = 1.5  # degrees: smallest triangulation angle (COLMAP's default)
    two_view_tracks: bool = True  # keep points seen by two views only (COLMAP drops them by default)
    min_correspondences: int = 6  # a query with fewer 2D-3D correspondences fails
    min_inliers: int = 6  # a pose with fewer PnP inliers fails
    max_error: float = 4.0  # PnP RANSAC inlier threshold, pixels (COLMAP: 12, for megapixel images)
    num_threads: int = -1  # COLMAP threads (-1: all cores)
    seed: int = 0  # RANSAC and triangulation seed
    quiet: bool = True  # silence COLMAP's INFO log while running

    def __post_init__(self):
        if self.exhaustive_max_images < 2 or self.spatial_neighbors < 1:
            raise ValueError("exhaustive_max_images must be >= 2 and spatial_neighbors >= 1")
        if self.min_correspondences < 4 or self.min_inliers < 4:
            raise ValueError("min_correspondences and min_inliers must be >= 4 (absolute pose needs 4 points)")


# --------------------------------------------------------------------------------------------
# 1. cameras
# --------------------------------------------------------------------------------------------
def colmap_model(cam: Camera) -> tuple[str, list[float]]:
    """A single snapseg camera (batch ()) -> (COLMAP model name, its params in COLMAP's order).

    The corner pixel convention is COLMAP's, so fx, fy, cx, cy map directly. Pinhole: no distortion ->
    PINHOLE [fx, fy, cx, cy]; else OPENCV [.., k1, k2, p1, p2] (k3 = 0) or FULL_OPENCV [.., k1, k2, p1, p2, k3,
    0, 0, 0] (COLMAP's rational model with zero denominator terms = snapseg's k1, k2, p1, p2, k3 model).
    Fisheye (Kannala-Brandt, equidistant) -> OPENCV_FISHEYE [fx, fy, cx, cy, k1, k2, k3, k4].
    """
    if cam.shape != torch.Size([]):
        raise ValueError(f"expected a single camera, got a batch of shape {tuple(cam.shape)}")
    fx, fy = (float(v) for v in cam.f.double())
    cx, cy = (float(v) for v in cam.c.double())
    dist = [float(v) for v in cam.dist.double()]
    if cam.model == "fisheye":
        return "OPENCV_FISHEYE", [fx, fy, cx, cy, *dist]
    if not any(dist):
        return "PINHOLE", [fx, fy, cx, cy]
    k1, k2, p1, p2, k3 = dist
    if k3 == 0.0:
        return "OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2]
    return "FULL_OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]


def colmap_camera(cam: Camera, camera_id: int = 1):
    """A single snapseg camera (batch ()) -> ``pycolmap.Camera`` (:func:`colmap_model`; size rounded to pixels)."""
    model, params = colmap_model(cam)
    w, h = (int(round(float(v))) for v in cam.size)
    return pycolmap.Camera(model=model, width=w, height=h, params=params, camera_id=camera_id)


def uint8_image(image: Tensor) -> np.ndarray:
    """(3, H, W) float image in [0, 1] (snapseg.data.tensors.image_tensor) -> (H, W, 3) uint8 RGB, contiguous."""
    a = (image.detach().cpu().float().clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0)
    return np.ascontiguousarray(a.numpy())


def require_pycolmap():
    """pycolmap, checked to have the 4.x API this module uses (rigs and frames, in-memory SIFT, guided
    matching with cameras); RuntimeError naming the installed version otherwise."""
    need = [
        (pycolmap.Reconstruction, "add_image_with_trivial_frame"),
        (pycolmap, "FeatureExtractor"),
        (pycolmap, "FeatureMatcher"),
        (pycolmap.Bitmap, "from_array"),
    ]
    if not all(hasattr(obj, name) for obj, name in need):
        raise RuntimeError(f"the sfm-sift baseline needs pycolmap 4.x, found {getattr(pycolmap, '__version__', '?')}")
    return pycolmap


@contextlib.contextmanager
def colmap_log(quiet: bool):
    """COLMAP logs every step at INFO to stderr; keep warnings and errors only while ``quiet``."""
    if not quiet:
        yield
        return
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(int(old), int(pycolmap.logging.WARNING))
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def extraction_options(config: SfmConfig):
    o = pycolmap.FeatureExtractionOptions()
    o.use_gpu = False
    o.num_threads = config.num_threads
    o.sift.max_num_features = config.max_features
    o.sift.first_octave = config.first_octave
    o.sift.peak_threshold = config.peak_threshold
    return o


def matching_options(config: SfmConfig):
    o = pycolmap.FeatureMatchingOptions()
    o.use_gpu = False
    o.num_threads = config.num_threads
    o.sift.max_ratio = config.max_ratio
    o.sift.max_distance = config.max_distance
    o.sift.cross_check = config.cross_check
    return o
