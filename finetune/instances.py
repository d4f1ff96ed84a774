"""Object instances found within a distance: the reference object-level evaluation beside the cell metrics.

Per object class and tile (rasters in the tile layout, (R, W) per class):

- **instances** are the 8-connected components (``scipy.ndimage.label``, 3 x 3 structure of ones: cells
  touching only at a corner are one instance) of the GT object raster and of the prediction at the class's
  calibrated threshold (``p >= threshold``, :meth:`finetune.thresholds.ObjectThresholds.apply`), both
  restricted to the scored cells (``valid_objects``: observed and map-valid);
- an instance's **centroid** is the mean of its cells' centres, in the tile frame (metres, x along the columns,
  y along the rows; :meth:`snapseg.geo.tiles.Tile.grid_to_tile`); a predicted instance's **score** is the mean
  of its cells' probabilities;
- **matching** is one to one and greedy by score: the predicted instances in descending score order (ties:
  raster order of their components), each takes the nearest still-unmatched true instance whose centroid lies
  within the radius (distance <= radius + :data:`TOLERANCE_M`); a matched prediction is a TP, an unmatched one
  an FP, an unmatched true instance an FN. Radii: :data:`RADII_M`, each reported.

Aggregation is micro over the split: TP/FP/FN summed over tiles; precision = TP / (TP + FP), recall =
TP / (TP + FN), F1 = 2 TP / (2 TP + FP + FN). **AP** ranks the split's pooled predicted instances by score
(:func:`average_precision`): AP = sum_n (R_n - R_{n-1}) P_n over the distinct scores in descending order,
P_n and R_n the precision and recall of the instances scoring >= the n-th score, recall normalised by all
true instances (those no prediction reached included, so AP <= the recall at the threshold); no
interpolation, the rule of the cell AP (sklearn's ``average_precision_score``). A class without a true
instance has recall, F1 and AP ``None`` (JSON null), never 0; precision is ``None`` when nothing was
predicted. Means are over the classes with a true instance (a class with some but nothing predicted counts
precision 0). The mean F1 at 1 m is the headline object number, **object F1 @ 1 m**.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from snapseg.data.classes import NUM_OBJECT, OBJECT_CLASSES
from snapseg.geo.tiles import Tile

from .thresholds import ObjectThresholds

RADII_M: tuple[float, ...] = (1.0, 0.5)  # matching radii in metres, the headline radius first
HEADLINE_RADIUS_M = 1.0  # "object F1 @ 1 m"
TOLERANCE_M = 1e-6  # a centroid exactly at the radius matches whatever the float rounding of the distance
EIGHT_CONNECTED = np.ones((3, 3), bool)
RULE = (
    "per object class: 8-connected components of the GT and of the objects at the calibrated thresholds (p >= t), "
    "both within valid_objects; score = mean probability; centroids (metres) matched one to one, greedily by "
    "descending score to the nearest unmatched true instance within the radius; counts summed over tiles, AP "
    "over the pooled ranked instances (no interpolation, recall over all true instances); classes without a "
    "true instance are null and excluded from the means"
)


def radius_key(radius: float) -> str:
    """The report key of a radius: 1.0 -> "1m", 0.5 -> "0.5m"."""
    return f"{radius:g}m"


def label_instances(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """(R, W) bool -> (labels (R, W) int32, 0 = background and 1..n the 8-connected components; n)."""
    labels, n = ndimage.label(mask, structure=EIGHT_CONNECTED)
    return labels, int(n)


def centroids(labels: np.ndarray, n: int, tile: Tile) -> np.ndarray:
    """(n, 2) tile-frame xy in metres of components 1..n of ``labels``: the mean of their cells' centres."""
    if n == 0:
        return np.zeros((0, 2))
    rc = np.asarray(ndimage.center_of_mass(np.ones(labels.shape), labels, np.arange(1, n + 1)), np.float64)
    return tile.grid_to_tile(rc.reshape(n, 2)[:, ::-1] + 0.5)  # (row, col) indices -> (u, v) of the centre


def mean_scores(labels: np.ndarray, n: int, probs: np.ndarray) -> np.ndarray:
    """(n,) float64: the mean of ``probs`` (R, W) over each of components 1..n of ``labels``."""
    if n == 0:
        return np.zeros(0)
    return np.asarray(ndimage.mean(np.asarray(probs, np.float64), labels, np.arange(1, n + 1)), np.float64)


def match(pred_xy: np.ndarray, scores: np.ndarray, true_xy: np.ndarray, radius: float) -> np.ndarray:
    """Greedy one-to-one matching of one tile and class: predicted centroids (P, 2) with ``scores`` (P,), true
    centroids (T, 2), all in metres -> (P,) bool, True where the prediction took a true instance (a TP)."""
    hit = np.zeros(len(pred_xy), bool)
    free = np.ones(len(true_xy), bool)
    if not len(true_xy):
        return hit
    dist = np.linalg.norm(pred_xy[:, None, :] - true_xy[None, :, :], axis=-1)  # (P, T)
    for p in np.argsort(-scores, kind="stable"):
        d = np.where(free & (dist[p] <= radius + TOLERANCE_M), dist[p], np.inf)
        t = int(np.argmin(d))  # the nearest free one (the first on a tie)
        if np.isfinite(d[t]):
            hit[p], free[t] = True, False
    return hit


def average_precision(scores: np.ndarray, hits: np.ndarray, num_true: int) -> float | None:
    """AP of ranked predicted instances: ``scores`` (N,), ``hits`` (N,) bool (matched), ``num_true`` true
    instances -> sum_n (R_n - R_{n-1}) P_n over the distinct scores, descending (the module's rule); None
    without a true instance, 0.0 with no prediction."""
    if num_true == 0:
        return None
    if not len(scores):
        return 0.0
    order = np.argsort(-scores, kind="stable")
    s, h = scores[order], hits[order]
    last = np.append(s[1:] != s[:-1], True)  # the last instance of each run of equal scores
    tp = np.cumsum(h)[last]
    fp = np.cumsum(~h)[last]
    recall, precision = tp / num_true, tp / (tp + fp)
    return float(np.sum(np.diff(recall, prepend=0.0) * precision))


def class_entry(scores: np.ndarray, hits: np.ndarray, num_true: int) -> dict:
    """One class at one radius over the split: {"tp", "fp", "fn", "support" (true instances), "precision",
    "recall", "f1", "ap"} (None where undefined, see the module docstring)."""
    tp = int(hits.sum())
    fp, fn = len(hits) - tp, num_true - tp
    some = num_true > 0
    return {
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "support": num_true,
        "precision": tp / (tp + fp) if tp + fp else None,
        "recall": tp / num_true if some else None,
        "f1": 2 * tp / (2 * tp + fp + fn) if some else None,
        "ap": average_precision(scores, hits, num_true),
    }


def class_means(classes: dict[str, dict]) -> dict[str, float | None]:
    """mean_f1, mean_ap, mean_precision (None counts 0), mean_recall over the classes with a true instance."""
    sup = [c for c in classes.values() if c["support"] > 0]
    out: dict[str, float | None] = {}
    for k in ("f1", "ap", "precision", "recall"):
        out[f"mean_{k}"] = sum(c[k] or 0.0 for c in sup) / len(sup) if sup else None
    return out


class ObjectInstances:
    """Accumulates the object instances of a split tile by tile; :meth:`compute` gives the report's
    ``objects_within`` block. ``thresholds``: the calibrated object thresholds the predictions are cut at."""

    def __init__(self, thresholds: ObjectThresholds, radii: tuple[float, ...] = RADII_M):
        self.thresholds, self.radii = thresholds, tuple(radii)
        self.tiles = 0
        self.num_true = [0] * NUM_OBJECT
        self.scores: list[list[np.ndarray]] = [[] for _ in range(NUM_OBJECT)]
        self.hits = {r: [[] for _ in range(NUM_OBJECT)] for r in self.radii}  # radius -> class -> per tile (P,)

    def update(self, object_probs: np.ndarray, gt_objects: np.ndarray, valid_objects: np.ndarray, tile: Tile) -> None:
        """One tile: ``object_probs`` (R, W, 5) probabilities, ``gt_objects`` (R, W, 5) bool, ``valid_objects``
        (R, W) bool (the scored cells), ``tile`` the tile these rasters are of (its cell size and frame)."""
        scored = np.asarray(valid_objects, bool)[..., None]
        probs = np.asarray(object_probs)
        pred = self.thresholds.apply(probs) & scored
        true = np.asarray(gt_objects, bool) & scored
        for k in range(NUM_OBJECT):
            true_labels, t = label_instances(true[..., k])
            pred_labels, p = label_instances(pred[..., k])
            scores = mean_scores(pred_labels, p, probs[..., k])
            true_xy, pred_xy = centroids(true_labels, t, tile), centroids(pred_labels, p, tile)
            self.num_true[k] += t
            self.scores[k].append(scores)
            for r in self.radii:
                self.hits[r][k].append(match(pred_xy, scores, true_xy, r))
        self.tiles += 1

    def compute(self) -> dict:
        """{"rule", "radii_m", "<radius>m": {"radius_m", "classes": {object class: :func:`class_entry`},
        "mean_f1", "mean_ap", "mean_precision", "mean_recall"}} (keys by :func:`radius_key`)."""
        out: dict = {"rule": RULE, "radii_m": list(self.radii)}
        for r in self.radii:
            classes = {
                name: class_entry(
                    np.concatenate([np.zeros(0), *self.scores[k]]),
                    np.concatenate([np.zeros(0, bool), *self.hits[r][k]]),
                    self.num_true[k],
                )
                for k, name in enumerate(OBJECT_CLASSES)
            }
            out[radius_key(r)] = {"radius_m": r, "classes": classes, **class_means(classes)}
        return out


def lead_numbers(metrics: dict) -> dict[str, float | None]:
    """The object results a table leads with, from a report (or its trivial row): {"object F1 @ 1 m",
    "object AP @ 1 m", then F1 and AP at each other radius}; None where the report has no ``objects_within``."""
    block = metrics.get("objects_within") or {}
    out = {}
    for r in RADII_M:
        at = block.get(radius_key(r)) or {}
        out[f"object F1 @ {r:g} m"] = at.get("mean_f1")
        out[f"object AP @ {r:g} m"] = at.get("mean_ap")
    return out
