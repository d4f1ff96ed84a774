"""Per-class semantic metrics accumulated over a whole split (micro aggregation, not per tile).

Three families, from one pass over the split's prediction arrays:

- **the paper's protocol** (top level of the report): surfaces scored on ``valid`` cells (surface label
  present, observed, map valid) with the argmax prediction; objects (multi-label) on ``valid_objects``
  cells with probability > 0.5. Confusion counts (TP, FP, FN) of every class are summed over all scored
  cells of all tiles with torchmetrics stat scores, then turned into ratios once: recall = TP / (TP + FN),
  precision = TP / (TP + FP), IoU = TP / (TP + FP + FN), F1 = 2 TP / (2 TP + FP + FN), support = TP + FN;
- **average precision** (``ap`` of each class, threshold-free): torchmetrics ``MultilabelAveragePrecision``
  for objects on ``valid_objects`` cells and one-vs-rest ``MulticlassAveragePrecision`` for surfaces (softmax
  probabilities) on ``valid`` cells, exact (``thresholds=None``: every score is kept; a test split is ~16
  tiles x 25,600 cells, ~8 MB of scores). AP = sum_n (R_n - R_{n-1}) P_n over the distinct scores (sklearn's
  ``average_precision_score``); a constant score gets the class's positive rate;
- **calibrated** (``calibrated``): objects at their per-class thresholds (:mod:`finetune.thresholds`, fitted
  on the val split), surfaces argmax as above; ``calibrated.mean_f1`` is the mean F1 of the 10 classes so
  scored ("calibrated mean F1").

Rules shared by all: a class with no support has recall, IoU, F1 and AP ``None`` (JSON null), never 0;
precision is ``None`` when nothing was predicted as that class. Means are over the classes with support > 0
(of all 10, and of each group); in a mean precision a class with support but nothing predicted counts 0.
Surface accuracy is the share of surface-scored cells whose argmax is right.

Beside the cell families, given each tile's :class:`snapseg.geo.tiles.Tile`, the object instances found within
a distance (``objects_within``, :mod:`finetune.instances`) at the same calibrated thresholds.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
from torch import Tensor
from torchmetrics.classification import (
    MulticlassAveragePrecision,
    MulticlassStatScores,
    MultilabelAveragePrecision,
    MultilabelStatScores,
)

from snapseg.data.classes import CLASSES, NUM_OBJECT, NUM_SURFACE, OBJECT_CLASSES, SURFACE_CLASSES
from snapseg.geo.tiles import Tile

from .instances import HEADLINE_RADIUS_M, ObjectInstances, radius_key
from .thresholds import ObjectThresholds

AGGREGATION = (
    "micro over the split: TP/FP/FN of each class summed over all scored cells of all tiles, AP over all scored "
    "cells' scores; classes with no support are null and excluded from the means"
)
PAPER_THRESHOLD = 0.5  # the paper's (and official code's) object rule: sigmoid > 0.5


def _t(a) -> Tensor:
    return a if isinstance(a, Tensor) else torch.from_numpy(np.asarray(a))


class SemanticMetrics:
    """Accumulates confusion counts and scores tile by tile; :meth:`compute` gives the report's metrics.

    ``thresholds``: the calibrated object thresholds (None: the default 0.5 for every class)."""

    def __init__(self, thresholds: ObjectThresholds | None = None):
        self.thresholds = thresholds or ObjectThresholds.default()
        # validate_args=False: the inputs are our own checked arrays; torchmetrics' checks (unique values of every
        # batch) took more than half of the update time
        self.surface = MulticlassStatScores(num_classes=NUM_SURFACE, average=None, validate_args=False)
        self.objects = MultilabelStatScores(
            num_labels=NUM_OBJECT, average=None, threshold=PAPER_THRESHOLD, validate_args=False
        )
        self.objects_calibrated = MultilabelStatScores(
            num_labels=NUM_OBJECT, average=None, threshold=0.5, validate_args=False
        )
        self.surface_ap = MulticlassAveragePrecision(
            num_classes=NUM_SURFACE, average=None, thresholds=None, validate_args=False
        )
        self.object_ap = MultilabelAveragePrecision(
            num_labels=NUM_OBJECT, average=None, thresholds=None, validate_args=False
        )
        self.instances = ObjectInstances(self.thresholds)

    def update(
        self,
        pred_surface,
        surface_probs,
        gt_surface,
        valid,
        object_probs,
        gt_objects,
        valid_objects,
        tile: Tile | None = None,
    ) -> None:
        """One tile (or a batch) in raster layout: ``pred_surface`` (..., R, W) argmax ids, ``surface_probs``
        (..., R, W, 5) softmax probabilities, ``gt_surface`` (..., R, W) with ``valid`` (..., R, W) bool;
        ``object_probs`` (..., R, W, 5) sigmoid probabilities, ``gt_objects`` (..., R, W, 5) bool with
        ``valid_objects`` (..., R, W) bool. Objects are thresholded here (> 0.5, and at the calibrated
        thresholds). ``tile``: the one tile of these (R, W) rasters; given, its object instances are matched
        too (:class:`finetune.instances.ObjectInstances`)."""
        if tile is not None:
            self.instances.update(object_probs, gt_objects, valid_objects, tile)
        valid, valid_objects = _t(valid).bool(), _t(valid_objects).bool()
        if valid.any():
            gt = _t(gt_surface)[valid].long()
            self.surface.update(_t(pred_surface)[valid].long(), gt)
            self.surface_ap.update(_t(surface_probs)[valid].double(), gt)
        if valid_objects.any():
            probs = _t(object_probs)[valid_objects].double()
            gt = _t(gt_objects)[valid_objects].long()
            self.objects.update(probs, gt)
            self.object_ap.update(probs, gt)
            calibrated = torch.from_numpy(self.thresholds.apply(probs.numpy()))
            self.objects_calibrated.update(calibrated.double(), gt)

    def counts(self, calibrated: bool = False) -> dict[str, dict[str, int]]:
        """class -> {"tp", "fp", "fn"} (ints; zeros for a group with no scored cell); objects at 0.5, or at
        the calibrated thresholds."""
        out = {}
        objects = self.objects_calibrated if calibrated else self.objects
        for names, metric, n in ((SURFACE_CLASSES, self.surface, NUM_SURFACE), (OBJECT_CLASSES, objects, NUM_OBJECT)):
            stats = metric.compute() if metric.update_called else torch.zeros(n, 5, dtype=torch.long)
            for name, row in zip(names, stats.tolist()):
                out[name] = {"tp": int(row[0]), "fp": int(row[1]), "fn": int(row[3])}
        return out

    def average_precision(self) -> dict[str, float | None]:
        """class -> AP (None without support)."""
        out: dict[str, float | None] = dict.fromkeys(CLASSES)
        with warnings.catch_warnings():  # torchmetrics warns about classes without positives; they are None
            warnings.simplefilter("ignore")
            for names, metric in ((SURFACE_CLASSES, self.surface_ap), (OBJECT_CLASSES, self.object_ap)):
                if metric.update_called:
                    for name, v in zip(names, metric.compute().tolist()):
                        out[name] = None if math.isnan(v) else v
        return out

    def compute(self) -> dict:
        """The metric summary (:func:`summarize_semantics`), with ``objects_within`` when tiles were given."""
        out = summarize_semantics(
            self.counts(), self.average_precision(), self.counts(calibrated=True), self.thresholds
        )
        if self.instances.tiles:
            out["objects_within"] = self.instances.compute()
        return out


def _ratio(num: int, den: int) -> float | None:
    return num / den if den > 0 else None


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def class_entry(tp: int, fp: int, fn: int, kind: str) -> dict:
    support = tp + fn
    return {
        "kind": kind,
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "support": support,
        "recall": _ratio(tp, support),
        "precision": _ratio(tp, tp + fp),
        "iou": _ratio(tp, tp + fp + fn) if support > 0 else None,
        "f1": _ratio(2 * tp, 2 * tp + fp + fn) if support > 0 else None,
    }


def group_means(classes: dict[str, dict], names: tuple[str, ...]) -> dict[str, float | None]:
    """Means over the ``names`` with support: recall, IoU, F1, precision (nothing predicted counts 0), AP."""
    sup = [classes[n] for n in names if classes[n]["support"] > 0]
    out = {f"mean_{k}": _mean([c[k] for c in sup]) for k in ("recall", "iou", "f1")}
    out["mean_precision"] = _mean([c["precision"] or 0.0 for c in sup])
    if all("ap" in classes[n] for n in names):
        out["mean_ap"] = _mean([c["ap"] for c in sup])
    return out


def summarize_semantics(
    counts: dict[str, dict[str, int]],
    ap: dict[str, float | None] | None = None,
    calibrated_counts: dict[str, dict[str, int]] | None = None,
    thresholds: ObjectThresholds | None = None,
) -> dict:
    """Confusion counts (and APs, and calibrated counts) per class -> the report's metrics: {"classes",
    "mean_recall", "mean_iou", "mean_f1", "mean_precision", "mean_ap", "surface": {...}, "object": {...},
    "calibrated": {...}} with all 10 classes present (see the module docstring for the rules)."""
    ap = ap or dict.fromkeys(CLASSES)
    classes = {}
    for kind, names in (("surface", SURFACE_CLASSES), ("object", OBJECT_CLASSES)):
        for name in names:
            c = counts[name]
            classes[name] = {**class_entry(c["tp"], c["fp"], c["fn"], kind), "ap": ap[name]}
            if classes[name]["support"] == 0:
                classes[name]["ap"] = None
    out = {"classes": classes, **group_means(classes, CLASSES)}
    for kind, names in (("surface", SURFACE_CLASSES), ("object", OBJECT_CLASSES)):
        out[kind] = group_means(classes, names)
    surf = [classes[n] for n in SURFACE_CLASSES]
    out["surface"]["accuracy"] = _ratio(sum(c["tp"] for c in surf), sum(c["support"] for c in surf))
    thresholds = thresholds or ObjectThresholds.default()
    cal_counts = calibrated_counts or counts
    cal = {n: {k: v for k, v in classes[n].items() if k != "ap"} for n in SURFACE_CLASSES}
    for k, name in enumerate(OBJECT_CLASSES):
        c = cal_counts[name]
        cal[name] = {**class_entry(c["tp"], c["fp"], c["fn"], "object"), "threshold": thresholds.values[k]}
    out["calibrated"] = {
        "thresholds": dict(zip(OBJECT_CLASSES, thresholds.values)),
        "calibrated": thresholds.calibrated,
        "classes": cal,
        **group_means(cal, CLASSES),
        "surface": group_means(cal, SURFACE_CLASSES),
        "object": group_means(cal, OBJECT_CLASSES),
    }
    return out


def headline(metrics: dict) -> dict[str, float | None]:
    """The numbers a report leads with: mean AP, calibrated mean F1, the paper's mean recall and, with
    ``objects_within``, the object F1 @ 1 m (``object_f1_1m``: the objects' mean instance F1 within 1 m)."""
    out = {
        "mean_ap": metrics.get("mean_ap"),
        "calibrated_mean_f1": (metrics.get("calibrated") or {}).get("mean_f1"),
        "mean_recall": metrics.get("mean_recall"),
    }
    if "objects_within" in metrics:
        out["object_f1_1m"] = metrics["objects_within"][radius_key(HEADLINE_RADIUS_M)]["mean_f1"]
    return out


def trivial_metrics(gt_tiles: list[tuple], majority_surface: int) -> dict:
    """The trivial row: the metrics of the best constant prediction, on a split's GT.

    ``gt_tiles``: [(gt_surface (R, W), valid (R, W), gt_objects (R, W, 5), valid_objects (R, W), tile)] (``tile``:
    the tile of the rasters, for the object instances);
    ``majority_surface``: the train labels' most frequent surface. The constant: that surface everywhere
    (softmax one-hot) and every object class everywhere (probability 1). It is the best constant for each
    metric: recall (all objects; the majority surface maximises a one-class surface predictor's mean recall,
    and its mean F1, 2p / (1 + p) growing with p), F1 (per object class, all-positive gives 2p / (1 + p) > 0
    against all-negative's 0) and AP (any constant score gets exactly the positive rate). Calibrating the
    constant's thresholds on val keeps it all-positive, so the calibrated block equals the 0.5 one. Its object
    instances are the components of each tile's scored cells: a painting baseline there, not a best constant."""
    m = SemanticMetrics()
    onehot = np.eye(NUM_SURFACE, dtype=np.float32)[majority_surface]
    for gt_surface, valid, gt_objects, valid_objects, tile in gt_tiles:
        shape = np.shape(gt_surface)
        m.update(
            np.full(shape, majority_surface, np.uint8),
            np.tile(onehot, shape + (1,)),
            gt_surface,
            valid,
            np.ones(shape + (NUM_OBJECT,), np.float32),
            gt_objects,
            valid_objects,
            tile,
        )
    return {"majority_surface": SURFACE_CLASSES[majority_surface], **m.compute()}
