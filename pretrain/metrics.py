"""Localization metrics from per-query errors: joint recall, area under the recall curve, difficulty splits.

All functions take per-query arrays, so recall at any threshold can be computed after the fact.

- recall(m, deg): percentage of queries with position error < m AND rotation error < deg (strict, as the
  official ``compute_recall``).
- AUC up to (M, D): the mean of recall(s*M, s*D) over s in [0, 1] (both thresholds scaled together), i.e.
  the normalised integral of the recall curve (our convention; the paper's analysis code is unreleased).
  It is computed exactly: a query counts for every s > e = max(dt/M, dr/D), so the integral is
  mean(max(0, 1 - e)), the limit of the trapezoidal rule over an ever finer threshold grid.
- splits by the closest map view: easy (< 10 m AND < 45 deg), hard (> 10 m AND > 60 deg), medium the rest.
Recall and AUC are reported in percent.
"""

from __future__ import annotations

import numpy as np

RECALL_THRESHOLDS = ((1.0, 2.0), (2.5, 5.0), (5.0, 10.0))  # (metres, degrees)
AUC_THRESHOLDS = ((2.5, 5.0), (5.0, 10.0))
SPLITS = ("easy", "medium", "hard")


def threshold_key(m: float, deg: float) -> str:
    """(2.5, 5) -> '2.5m_5deg'."""
    return f"{m:g}m_{deg:g}deg"


def recall(err_m: np.ndarray, err_deg: np.ndarray, max_m: float, max_deg: float) -> float:
    """Percentage of queries with both errors strictly below the thresholds (nan for no queries)."""
    err_m, err_deg = np.asarray(err_m, np.float64), np.asarray(err_deg, np.float64)
    if err_m.size == 0:
        return float("nan")
    return float(100.0 * np.mean((err_m < max_m) & (err_deg < max_deg)))


def recall_curve(err_m: np.ndarray, err_deg: np.ndarray, max_m: float, max_deg: float,
                 steps: int = 101) -> tuple[np.ndarray, np.ndarray]:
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


def summarize(err_m: np.ndarray, err_deg: np.ndarray, closest_m: np.ndarray, closest_deg: np.ndarray,
              seconds: np.ndarray) -> dict:
    """The summary.json layout of one solver/modality: overall block + seconds_per_query + splits."""
    err_m, err_deg = np.asarray(err_m, np.float64), np.asarray(err_deg, np.float64)
    split = difficulty(closest_m, closest_deg)
    out = metrics_block(err_m, err_deg)
    sec = np.asarray(seconds, np.float64)
    out["seconds_per_query"] = round(float(sec.mean()), 4) if sec.size else None
    out["splits"] = {s: metrics_block(err_m[split == s], err_deg[split == s]) for s in SPLITS}
    return out
