"""Calibrated object thresholds: per object class, the probability threshold of maximum F1 on the val split.

An object class is predicted at a cell when its (float16-rounded) sigmoid probability is ``>= threshold``.
The rule (:func:`best_f1_thresholds`): every distinct val score of the class is a candidate threshold; the one
with the highest F1 = 2 TP / (2 TP + FP + FN) over the val split's scored cells wins; on a tie the highest
threshold (the fewest cells predicted) wins. A class with no positive val cell keeps :data:`DEFAULT_THRESHOLD`.

The thresholds travel with the head in ``head.json`` under ``object_thresholds`` (see docs/finetune.md); a
head written before them loads with :data:`DEFAULT_THRESHOLD` for every class (and a one-line note).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from snapseg.data.classes import NUM_OBJECT, OBJECT_CLASSES
from snapseg.infra.errors import InputError

DEFAULT_THRESHOLD = 0.5  # classes without val support, and heads saved without thresholds
THRESHOLDS_FORMAT = "snapseg.finetune.thresholds"
THRESHOLDS_VERSION = 1
RULE = (
    "per object class, the val-split score threshold (predict p >= t) of maximum F1; ties: the highest threshold; "
    f"no val positives: {DEFAULT_THRESHOLD}"
)


def best_f1_threshold(scores: Tensor, labels: Tensor) -> tuple[float, float | None]:
    """One class: scores (N,) float, labels (N,) bool -> (threshold, its F1), by the module's rule.
    Without a positive label: (DEFAULT_THRESHOLD, None)."""
    labels = labels.bool()
    pos = int(labels.sum())
    if pos == 0:
        return DEFAULT_THRESHOLD, None
    order = torch.argsort(scores.double(), descending=True, stable=True)
    s, y = scores.double()[order], labels[order]
    tp = torch.cumsum(y, 0, dtype=torch.float64)
    fp = torch.cumsum(~y, 0, dtype=torch.float64)
    last = torch.ones_like(y)  # the last cell of each run of equal scores: thresholding there takes the whole run
    last[:-1] = s[1:] != s[:-1]
    tp, fp, s = tp[last], fp[last], s[last]
    f1 = 2 * tp / (2 * tp + fp + (pos - tp))
    i = int(torch.argmax(f1))  # the first maximum in descending score order: the highest threshold
    return float(s[i]), float(f1[i])


@dataclass
class ObjectThresholds:
    """One threshold per object class (in OBJECT_CLASSES order), with where it came from."""

    values: tuple[float, ...]  # (5,) predict class k where p_k >= values[k]
    val_f1: tuple[float | None, ...] = (None,) * NUM_OBJECT  # F1 at the threshold on the val split (None: no support)
    val_support: tuple[int, ...] = (0,) * NUM_OBJECT  # positive val cells per class
    calibrated: bool = True  # False: DEFAULT_THRESHOLD everywhere (a head saved without thresholds)

    @classmethod
    def default(cls) -> ObjectThresholds:
        return cls((DEFAULT_THRESHOLD,) * NUM_OBJECT, calibrated=False)

    @classmethod
    def fit(cls, scores: Tensor, labels: Tensor) -> ObjectThresholds:
        """scores (N, 5) float probabilities, labels (N, 5) {0, 1} of the val split's scored cells."""
        fits = [best_f1_threshold(scores[:, k], labels[:, k]) for k in range(NUM_OBJECT)]
        return cls(
            tuple(t for t, _ in fits),
            tuple(f for _, f in fits),
            tuple(int(v) for v in labels.bool().sum(0).tolist()),
        )

    def apply(self, probs: np.ndarray) -> np.ndarray:
        """probs (..., 5) -> (..., 5) bool: p >= threshold (compared in float32; the stored float16 values
        convert exactly)."""
        return np.asarray(probs, np.float32) >= np.asarray(self.values, np.float32)

    def to_dict(self) -> dict:
        return {
            "format": THRESHOLDS_FORMAT,
            "version": THRESHOLDS_VERSION,
            "rule": RULE if self.calibrated else f"not calibrated: {DEFAULT_THRESHOLD} for every class",
            "split": "val" if self.calibrated else None,
            "classes": list(OBJECT_CLASSES),
            "values": list(self.values),
            "val_f1": list(self.val_f1),
            "val_support": list(self.val_support),
        }

    @classmethod
    def from_dict(cls, d: dict, where: object) -> ObjectThresholds:
        """Read a ``to_dict`` document; InputError (one line, naming ``where``) if it does not match the head's
        object classes or holds a value outside [0, 1]."""
        if not isinstance(d, dict) or d.get("format") != THRESHOLDS_FORMAT:
            raise InputError(where, f"object_thresholds is not a {THRESHOLDS_FORMAT} document")
        if d.get("version") != THRESHOLDS_VERSION:
            raise InputError(where, f"object_thresholds version {d.get('version')!r} is not {THRESHOLDS_VERSION}")
        classes, values = d.get("classes"), d.get("values")
        if classes != list(OBJECT_CLASSES):
            raise InputError(
                where, f"object_thresholds classes {classes} differ from the head's {list(OBJECT_CLASSES)}"
            )
        ok = isinstance(values, list) and len(values) == NUM_OBJECT
        if not ok or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1 for v in values):
            raise InputError(where, f"object_thresholds values must be {NUM_OBJECT} numbers in [0, 1], got {values}")
        f1 = d.get("val_f1") or [None] * NUM_OBJECT
        support = d.get("val_support") or [0] * NUM_OBJECT
        return cls(tuple(float(v) for v in values), tuple(f1), tuple(int(s) for s in support))


def read_thresholds(head_doc: dict, where: object) -> ObjectThresholds:
    """The thresholds of a head.json document; a head saved without them gets DEFAULT_THRESHOLD for every
    class and a one-line note on stderr."""
    if "object_thresholds" not in head_doc:
        print(
            f"note: {where} has no object_thresholds (written before calibration): objects at {DEFAULT_THRESHOLD}",
            file=sys.stderr,
            flush=True,
        )
        return ObjectThresholds.default()
    return ObjectThresholds.from_dict(head_doc["object_thresholds"], where)
