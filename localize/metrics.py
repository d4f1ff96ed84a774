"""Localization metrics from per-query errors: joint recall, area under the recall curve, difficulty splits.

All functions take per-query arrays, so recall at any threshold can be computed after the fact.

- recall(m, deg): percentage of queries with position error < m AND rotation error < deg (strict, as the
  official ``compute_recall``).
- AUC up to (M, D): the mean of recall(s*M, s*D) over s in [0, 1] (both thresholds scaled together), i.e.
  the normalised integral of the recall curve (our convention; the paper's analysis code is unreleased).
  It is computed exactly: a query counts for every s > e = max(dt/M, dr/D), so the integral is
  mean(max(0, 1 - e)), the limit of the trapezoidal rule over an ever finer threshold grid.
- splits by the closest map view: easy (< 10 m AND < 45 deg), hard (> 10 m AND > 60 deg), medium the rest.
- slices (:func:`slices`): the same block per platform (car, backpack), per time gap between map and query
  (same_day < 1 day <= days < 30 days <= months) and per difficulty split; every slice is always present,
  an empty one with queries 0 and null recall/AUC.
Recall and AUC are reported in percent.
"""

from __future__ import annotations

import math

import numpy as np

RECALL_THRESHOLDS = ((1.0, 2.0), (2.5, 5.0), (5.0, 10.0))  # (metres, degrees)
AUC_THRESHOLDS = ((2.5, 5.0), (5.0, 10.0))
SPLITS = ("easy", "medium", "hard")
PLATFORM_SLICES = ("car", "backpack")  # snapseg.data.dataset.PLATFORMS
GAP_SLICES = (("same_day", 0.0, 1.0), ("days", 1.0, 30.0), ("months", 30.0, math.inf))  # [lo, hi) days


def threshold_key(m: float, deg: float) -> str:
    """(2.5, 5) -> '2.5m_5deg'."""
    return f"{m:g}m_{deg:g}deg"


def recall(err_m: np.ndarray, err_deg: np.ndarray, max_m: float, max_deg: float) -> float:
    """Percentage of queries with both errors strictly below the thresholds (nan for no queries)."""
    err_m, err_deg = np.asarray(err_m, np.float64), np.asarray(err_deg, np.float64)
    if err_m.size == 0:
        return float("nan")
    return float(100.0 * np.mean((err_m < max_m) & (err_deg < max_deg)))


def recall_curve(
    err_m: np.ndarray, err_deg: np.ndarray, max_m: float, max_deg: float, steps: int = 101
) -> tuple[np.ndarray, np.ndarray]:
    """(s (steps,) in [0, 1], recall % at (s*max_m, s*max_deg)) for plotting."""
    s = np.linspace(0.0, 1.0, steps)
    return s, np.array([recall(err_m, err_deg, t * max_m, t * max_deg) for t in s])


def auc(err_m: np.ndarray, err_deg: np.ndarray, max_m: float, max_deg: float) -> float:
    """Area under the joint recall curve up to (max_m, max_deg), normalised to percent (nan for none)."""
    err_m, err_deg = np.asarray(err_m, np.float64), np.asarray(err_deg, np.float64)
    if err_m.size == 0:
        return float("nan")
    e = np.maximum(err_m / max_m, err_deg / max_deg)
    return float(100.0 * np.mean(np.clip(1.0 - e, 0.0, 1.0)))


def difficulty(closest_m: np.ndarray, closest_deg: np.ndarray) -> np.ndarray:
    """Per-query split name by the closest map view (distance m, angle deg) -> array of 'easy'/'medium'/'hard'."""
    closest_m, closest_deg = np.asarray(closest_m, np.float64), np.asarray(closest_deg, np.float64)
    out = np.full(closest_m.shape, "medium", dtype="<U6")
    out[(closest_m < 10.0) & (closest_deg < 45.0)] = "easy"
    out[(closest_m > 10.0) & (closest_deg > 60.0)] = "hard"
    return out


def _none_if_nan(x: float) -> float | None:
    return None if np.isnan(x) else round(x, 4)


def metrics_block(err_m: np.ndarray, err_deg: np.ndarray) -> dict:
    """{"queries", "recall": {key: %}, "auc": {key: %}} (null values for an empty set)."""
    return {
        "queries": int(np.asarray(err_m).size),
        "recall": {threshold_key(m, d): _none_if_nan(recall(err_m, err_deg, m, d)) for m, d in RECALL_THRESHOLDS},
        "auc": {threshold_key(m, d): _none_if_nan(auc(err_m, err_deg, m, d)) for m, d in AUC_THRESHOLDS},
    }


def summarize(
    err_m: np.ndarray, err_deg: np.ndarray, closest_m: np.ndarray, closest_deg: np.ndarray, seconds: np.ndarray
) -> dict:
    """The summary.json layout of one solver/modality: overall block + seconds_per_query + splits."""
    err_m, err_deg = np.asarray(err_m, np.float64), np.asarray(err_deg, np.float64)
    split = difficulty(closest_m, closest_deg)
    out = metrics_block(err_m, err_deg)
    sec = np.asarray(seconds, np.float64)
    out["seconds_per_query"] = round(float(sec.mean()), 4) if sec.size else None
    out["splits"] = {s: metrics_block(err_m[split == s], err_deg[split == s]) for s in SPLITS}
    return out


def gap_slice(gap_days: np.ndarray) -> np.ndarray:
    """Per-query time-gap slice name: 'same_day' (< 1 day), 'days' (< 30 days), 'months' (>= 30 days);
    '' for a NaN gap (in no slice)."""
    gap = np.abs(np.asarray(gap_days, np.float64))
    out = np.full(gap.shape, "", dtype="<U8")
    for name, lo, hi in GAP_SLICES:
        out[(gap >= lo) & (gap < hi)] = name
    return out


def slices(
    err_m: np.ndarray,
    err_deg: np.ndarray,
    platform,
    gap_days: np.ndarray,
    closest_m: np.ndarray,
    closest_deg: np.ndarray,
) -> dict:
    """{"platform": {"car", "backpack"}, "gap": {"same_day", "days", "months"}, "difficulty": {"easy",
    "medium", "hard"}} -> :func:`metrics_block` of the queries in each slice (per-query arrays, one entry per
    query). Every slice is present; an empty one has queries 0 and null recall/AUC."""
    err_m, err_deg = np.asarray(err_m, np.float64), np.asarray(err_deg, np.float64)
    platform = np.asarray(platform, dtype=str).reshape(err_m.shape)
    by = {
        "platform": (platform, PLATFORM_SLICES),
        "gap": (gap_slice(gap_days), [g[0] for g in GAP_SLICES]),
        "difficulty": (difficulty(closest_m, closest_deg), SPLITS),
    }
    return {
        axis: {name: metrics_block(err_m[label == name], err_deg[label == name]) for name in names}
        for axis, (label, names) in by.items()
    }
