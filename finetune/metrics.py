"""Per-class semantic metrics accumulated over a whole split (micro aggregation, not per tile).

Confusion counts (TP, FP, FN) of every class are summed over all scored cells of all tiles with
torchmetrics stat scores, then turned into ratios once:

- surfaces (one per cell) are scored on ``valid`` cells (surface label present, observed, map valid) with
  the argmax prediction; objects (multi-label) on ``valid_objects`` cells with sigmoid > 0.5;
- recall = TP / (TP + FN), precision = TP / (TP + FP), IoU = TP / (TP + FP + FN), support = TP + FN;
- a class with no support has recall and IoU ``None`` (JSON null), never 0; precision is ``None`` when
  nothing was predicted as that class;
- means are over the classes with support > 0 (of all 10, and of each group); surface accuracy is
  the share of surface-scored cells whose argmax is right.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor
from torchmetrics.classification import MulticlassStatScores, MultilabelStatScores

from snapseg.classes import NUM_OBJECT, NUM_SURFACE, OBJECT_CLASSES, SURFACE_CLASSES

AGGREGATION = (
    "micro over the split: TP/FP/FN of each class summed over all scored cells of all tiles; "
    "classes with no support are null and excluded from the means"
)


def _t(a) -> Tensor:
    return a if isinstance(a, Tensor) else torch.from_numpy(np.asarray(a))


class SemanticMetrics:
    """Accumulates confusion counts tile by tile; :meth:`compute` gives the report's class table."""

    def __init__(self):
        self.surface = MulticlassStatScores(num_classes=NUM_SURFACE, average=None)
        self.objects = MultilabelStatScores(num_labels=NUM_OBJECT, average=None, threshold=0.5)

    def update(self, pred_surface, gt_surface, valid, pred_objects, gt_objects, valid_objects) -> None:
        """One tile (or a batch) in raster layout: surfaces (..., R, W) ints with ``valid`` (..., R, W) bool;
        objects (..., R, W, 5) bool predictions (already thresholded) and GT with ``valid_objects`` (..., R, W)."""
        valid, valid_objects = _t(valid).bool(), _t(valid_objects).bool()
        if valid.any():
            self.surface.update(_t(pred_surface)[valid].long(), _t(gt_surface)[valid].long())
        if valid_objects.any():
            self.objects.update(_t(pred_objects)[valid_objects].float(), _t(gt_objects)[valid_objects].long())

    def counts(self) -> dict[str, dict[str, int]]:
        """class -> {"tp", "fp", "fn"} (ints; zeros for a group with no scored cell)."""
        out = {}
        for names, metric, n in (
            (SURFACE_CLASSES, self.surface, NUM_SURFACE),
            (OBJECT_CLASSES, self.objects, NUM_OBJECT),
        ):
            stats = metric.compute() if metric.update_called else torch.zeros(n, 5, dtype=torch.long)
            for name, row in zip(names, stats.tolist()):
                out[name] = {"tp": int(row[0]), "fp": int(row[1]), "fn": int(row[3])}
        return out

    def compute(self) -> dict:
        return summarize(self.counts())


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
    }


def summarize(counts: dict[str, dict[str, int]]) -> dict:
    """Confusion counts per class -> {"classes": {...}, "mean_recall", "mean_iou", "surface": {...},
    "object": {...}} with all 10 classes present (see the module docstring for the rules)."""
    classes = {}
    for kind, names in (("surface", SURFACE_CLASSES), ("object", OBJECT_CLASSES)):
        for name in names:
            c = counts[name]
            classes[name] = class_entry(c["tp"], c["fp"], c["fn"], kind)
    out = {
        "classes": classes,
        "mean_recall": _mean([c["recall"] for c in classes.values()]),
        "mean_iou": _mean([c["iou"] for c in classes.values()]),
    }
    for kind, names in (("surface", SURFACE_CLASSES), ("object", OBJECT_CLASSES)):
        out[kind] = {
            "mean_recall": _mean([classes[n]["recall"] for n in names]),
            "mean_iou": _mean([classes[n]["iou"] for n in names]),
        }
    surf = [classes[n] for n in SURFACE_CLASSES]
    out["surface"]["accuracy"] = _ratio(sum(c["tp"] for c in surf), sum(c["support"] for c in surf))
    return out
