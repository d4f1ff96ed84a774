"""A robust horizontal similarity between camera centres and measured positions (georeferencing a model).

An SfM model has no scale, position or heading; GPS or surveyed positions of its cameras give them. Phone GPS
altitudes are tens of metres off, so the fit keeps the model's up direction (the importers level the model:
z up) and estimates a **2D similarity** only: scale ``s``, heading ``theta`` (a rotation about z,
counter-clockwise, radians) and a horizontal translation. The vertical offset is the median of
``up_i - s * z_i`` over the inliers that have an altitude (0 when none has):

    x' = s * Rz(theta) @ x + (tx, ty, tz)

RANSAC over minimal sets of 2 cameras (every pair when there are at most 60 cameras, else a seeded sample),
then least squares (Umeyama) on the inliers, refitted until the inlier set is stable. Degenerate inputs are
refused (InputError naming ``where``): fewer than 3 usable cameras, positions (or the scaled camera centres)
that all lie within ``2 * noise`` of one another, a median horizontal residual over the threshold.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from snapseg.infra.errors import InputError

MIN_CAMERAS = 3
MAX_EXHAUSTIVE = 60  # cameras: every pair up to this (1770 pairs), a seeded sample of pairs above
SAMPLES = 2000


@dataclass(frozen=True)
class Similarity2D:
    """``x' = scale * Rz(heading) @ x + translation`` (a 2D similarity plus a vertical offset)."""

    scale: float
    heading: float  # radians, counter-clockwise about +z
    translation: tuple[float, float, float]

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) rotation about z."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def apply(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) points -> (N, 3) float64."""
        xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        return self.scale * xyz @ self.rotation.T + np.asarray(self.translation, np.float64)

    def apply_pose(self, world_T_cam: np.ndarray) -> np.ndarray:
        """A (4, 4) camera pose in the new frame (rotation turned by the heading, centre mapped)."""
        T = np.eye(4)
        T[:3, :3] = self.rotation @ np.asarray(world_T_cam, np.float64)[:3, :3]
        T[:3, 3] = self.apply(world_T_cam[:3, 3])[0]
        return T


@dataclass
class Fit:
    transform: Similarity2D
    residuals: np.ndarray  # (N,) horizontal metres, every usable camera
    up_residuals: np.ndarray  # (N,) vertical metres (NaN where no altitude)
    inliers: np.ndarray  # (N,) bool
    threshold: float  # RANSAC inlier threshold (metres)
    extra: dict = field(default_factory=dict)

    @property
    def median_residual(self) -> float:
        return float(np.median(self.residuals))


def umeyama_2d(src: np.ndarray, dst: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Least-squares similarity (scale, heading, (2,) translation) with ``dst ~ s R src + t`` (Umeyama 1991),
    proper rotations only."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    var = float((a**2).sum() / len(a))
    U, D, Vt = np.linalg.svd(b.T @ a / len(a))
    S = np.diag([1.0, 1.0 if np.linalg.det(U) * np.linalg.det(Vt) > 0 else -1.0])
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / var) if var > 0 else float("nan")
    return scale, math.atan2(R[1, 0], R[0, 0]), md - scale * R @ ms


def _pair(src: np.ndarray, dst: np.ndarray, i: int, j: int) -> tuple[float, float, np.ndarray] | None:
    ds, dd = src[j] - src[i], dst[j] - dst[i]
    ns, nd = float(np.hypot(*ds)), float(np.hypot(*dd))
    if ns <= 0 or nd <= 0:
        return None
    s = nd / ns
    th = math.atan2(dd[1], dd[0]) - math.atan2(ds[1], ds[0])
    c, n = math.cos(th), math.sin(th)
    return s, th, dst[i] - s * np.array([c * src[i, 0] - n * src[i, 1], n * src[i, 0] + c * src[i, 1]])


def _residuals(src: np.ndarray, dst: np.ndarray, s: float, th: float, t: np.ndarray) -> np.ndarray:
    c, n = math.cos(th), math.sin(th)
    pred = s * src @ np.array([[c, -n], [n, c]]).T + t
    return np.hypot(*(pred - dst).T)


def fit_similarity_2d(
    model_xyz: np.ndarray,
    target_xyz: np.ndarray,
    noise: float,
    max_median: float,
    where: object,
    what: str = "positions",
    seed: int = 0,
) -> Fit:
    """Fit ``target ~ s Rz model + t`` robustly (module docstring). ``model_xyz`` (N, 3) camera centres in the
    levelled model frame; ``target_xyz`` (N, 3) measured positions (up may be NaN); ``noise``: the positions'
    horizontal error (metres, one sigma), the RANSAC inlier threshold is ``3 * noise``; ``max_median``: the
    largest accepted median horizontal residual. InputError naming ``where`` (the file or source) otherwise."""
    src = np.asarray(model_xyz, np.float64).reshape(-1, 3)
    dst = np.asarray(target_xyz, np.float64).reshape(-1, 3)
    model_spread = _check_recoverable(src, dst, noise, where, what)
    # centre both sets for conditioning
    c_src, c_dst = src[:, :2].mean(0), dst[:, :2].mean(0)
    a, b = src[:, :2] - c_src, dst[:, :2] - c_dst
    thr = 3.0 * noise
    best = _ransac_inliers(a, b, noise, thr, seed)
    if best is None or best.sum() < MIN_CAMERAS:
        found = 0 if best is None else int(best.sum())
        raise InputError(
            where,
            f"only {found} of {len(src)} cameras agree with their {what} within {thr:g} m: the fit needs at least "
            f"{MIN_CAMERAS} usable cameras",
        )
    s, th, t, inl = _refine(a, b, best, thr)
    if not (math.isfinite(s) and s > 0):
        raise InputError(where, f"the camera centres do not determine a scale against the {what}")
    if s * model_spread < 2 * noise:
        raise InputError(
            where,
            f"the camera centres, scaled to the {what}, all lie within {s * model_spread:.2f} m of one another, "
            f"within twice the noise ({noise:g} m): scale and heading cannot be recovered",
        )
    txy = c_dst + t - s * _rot2(th) @ c_src
    has_up = inl & np.isfinite(dst[:, 2])
    tz = float(np.median(dst[has_up, 2] - s * src[has_up, 2])) if has_up.any() else 0.0
    sim = Similarity2D(float(s), float(th), (float(txy[0]), float(txy[1]), tz))
    mapped = sim.apply(src)
    res = np.hypot(*(mapped[:, :2] - dst[:, :2]).T)
    up_res = mapped[:, 2] - dst[:, 2]
    fit = Fit(sim, res, up_res, res < thr, thr)
    if fit.median_residual > max_median:
        raise InputError(
            where,
            f"median horizontal residual {fit.median_residual:.2f} m over the {max_median:g} m threshold "
            f"(residuals {', '.join(f'{v:.1f}' for v in res[:8])}{' ...' if len(res) > 8 else ''} m): the model does not "
            f"fit its {what}",
        )
    return fit


def _check_recoverable(src: np.ndarray, dst: np.ndarray, noise: float, where: object, what: str) -> float:
    """Refuse inputs from which neither scale nor heading can be recovered; return the model's horizontal
    extent."""
    n = len(src)
    if n < MIN_CAMERAS:
        raise InputError(where, f"{n} camera(s) with {what}: the fit needs at least {MIN_CAMERAS}")
    if not (np.isfinite(src).all() and np.isfinite(dst[:, :2]).all()):
        raise InputError(where, f"camera centres and {what} must be finite")
    spread = _extent(dst[:, :2])
    if spread < 2 * noise:
        raise InputError(
            where,
            f"the {what} all lie within {spread:.2f} m of one another, within twice their noise "
            f"({noise:g} m): scale and heading cannot be recovered",
        )
    model_spread = _extent(src[:, :2])
    if model_spread <= 1e-9 * max(1.0, float(np.abs(src).max())):
        raise InputError(where, "the camera centres all coincide horizontally: scale and heading cannot be recovered")
    return model_spread


def _ransac_inliers(a: np.ndarray, b: np.ndarray, noise: float, thr: float, seed: int) -> np.ndarray | None:
    """Inliers (N,) of the best 2-camera hypothesis (most inliers within ``thr``, then the MSAC cost), over
    every pair of up to MAX_EXHAUSTIVE cameras or SAMPLES random pairs; None if no pair spans the noise."""
    n = len(a)
    if n <= MAX_EXHAUSTIVE:
        pairs = list(itertools.combinations(range(n), 2))
    else:
        rng = np.random.default_rng(seed)
        pairs = [tuple(rng.choice(n, 2, replace=False)) for _ in range(SAMPLES)]
    best, best_key = None, None
    for i, j in pairs:
        h = _pair(a, b, int(i), int(j))
        if h is None or np.hypot(*(b[j] - b[i])) < noise:  # a pair within the noise fixes nothing
            continue
        r = _residuals(a, b, *h)
        inl = r < thr
        key = (int(inl.sum()), -float(np.minimum(r, thr).sum()))  # most inliers, then MSAC cost
        if best_key is None or key > best_key:
            best, best_key = inl, key
    return best


def _refine(a: np.ndarray, b: np.ndarray, inl: np.ndarray, thr: float) -> tuple[float, float, np.ndarray, np.ndarray]:
    """Least squares on the inliers, re-selected until the set is stable (at most 10 rounds): (scale,
    heading, translation, inliers)."""
    for _ in range(10):  # least squares on the inliers until the set is stable
        s, th, t = umeyama_2d(a[inl], b[inl])
        r = _residuals(a, b, s, th, t)
        new = r < thr
        if new.sum() < MIN_CAMERAS or (new == inl).all():
            break
        inl = new
    return s, th, t, inl


def _rot2(th: float) -> np.ndarray:
    c, n = math.cos(th), math.sin(th)
    return np.array([[c, -n], [n, c]])


def _extent(xy: np.ndarray) -> float:
    """The largest distance between two of the points (N, 2) (bounded above for many points)."""
    if len(xy) < 2:
        return 0.0
    if len(xy) > 2000:  # bounded memory: twice the largest distance from the centroid (an upper bound)
        return 2.0 * float(np.hypot(*(xy - xy.mean(0)).T).max())
    d = xy[:, None, :] - xy[None, :, :]
    return float(np.sqrt((d**2).sum(-1)).max())
