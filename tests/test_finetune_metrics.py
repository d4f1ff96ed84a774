"""Per-class metrics against hand-computed confusion counts (absent classes, ignored cells, micro sums)."""

import json

import numpy as np
import pytest

from finetune.metrics import SemanticMetrics, summarize
from snapseg.classes import CLASSES, NUM_OBJECT

N = 255


def _tile_a():
    gt = np.array([[0, 0, 1, N], [2, 1, 0, 0]], np.uint8)
    pred = np.array([[0, 1, 1, 3], [2, 2, 4, 0]], np.uint8)
    valid = gt != N
    valid[1, 3] = False  # an unobserved labelled cell: its (correct) prediction must not count
    return gt, pred, valid


def _objects_a():
    gt = np.zeros((2, 4, NUM_OBJECT), bool)
    pred = np.zeros_like(gt)
    gt[0, 0, 0] = gt[0, 1, 0] = True  # fence x2
    pred[0, 0, 0] = True  # one hit
    pred[1, 1, 0] = True  # a false positive
    gt[1, 2, 1] = True  # pole, missed
    pred[0, 3, 1] = True  # pole FP at an ignored cell
    gt[0, 3, 2] = True  # street_light only at an ignored cell
    valid = np.ones((2, 4), bool)
    valid[0, 3] = False
    return gt, pred, valid


def test_counts_by_hand():
    m = SemanticMetrics()
    gt, pred, valid = _tile_a()
    ogt, opred, ovalid = _objects_a()
    m.update(pred, gt, valid, opred, ogt, ovalid)
    r = m.compute()
    c = r["classes"]
    # road (0): gt cells (0,0),(0,1),(1,2) [(1,3) ignored]; predicted 0 at (0,0) -> tp 1, fn 2, fp 0
    assert (c["road"]["tp"], c["road"]["fp"], c["road"]["fn"]) == (1, 0, 2)
    assert c["road"]["recall"] == pytest.approx(1 / 3) and c["road"]["precision"] == 1.0
    assert c["road"]["iou"] == pytest.approx(1 / 3)
    # sidewalk (1): gt (0,2),(1,1); pred 1 at (0,1),(0,2) -> tp 1, fp 1, fn 1
    assert (c["sidewalk"]["tp"], c["sidewalk"]["fp"], c["sidewalk"]["fn"]) == (1, 1, 1)
    assert c["sidewalk"]["iou"] == pytest.approx(1 / 3)
    # crosswalk (2): gt (1,0); pred 2 at (1,0),(1,1) -> tp 1, fp 1
    assert c["crosswalk"]["recall"] == 1.0 and c["crosswalk"]["precision"] == 0.5
    # building (3): predicted only at the ignored 255 cell -> nothing at all; tree (4): 1 FP, no support
    assert c["building"] == {
        "kind": "surface",
        "tp": 0,
        "fp": 0,
        "fn": 0,
        "support": 0,
        "recall": None,
        "precision": None,
        "iou": None,
    }
    assert c["tree"]["support"] == 0 and c["tree"]["recall"] is None and c["tree"]["iou"] is None
    assert c["tree"]["precision"] == 0.0
    # objects
    assert (c["fence"]["tp"], c["fence"]["fp"], c["fence"]["fn"]) == (1, 1, 1)
    assert (c["pole"]["tp"], c["pole"]["fp"], c["pole"]["fn"]) == (0, 0, 1)
    assert c["pole"]["recall"] == 0.0 and c["pole"]["precision"] is None
    assert c["street_light"]["support"] == 0 and c["street_light"]["recall"] is None
    # means over classes with support only
    sup = [c[k]["recall"] for k in CLASSES if c[k]["support"] > 0]
    assert len(sup) == 5 and r["mean_recall"] == pytest.approx(sum(sup) / 5)
    assert r["surface"]["mean_recall"] == pytest.approx((1 / 3 + 0.5 + 1.0) / 3)
    assert r["object"]["mean_recall"] == pytest.approx((0.5 + 0.0) / 2)
    assert r["surface"]["accuracy"] == pytest.approx(3 / 6)
    assert set(c) == set(CLASSES)
    assert "null" in json.dumps(r)


def test_micro_aggregation_over_tiles():
    """Counts are summed over tiles: a tile with 1 of 1 right and one with 0 of 3 give 1/4, not 1/2."""
    m = SemanticMetrics()
    z = np.zeros((1, 3, NUM_OBJECT), bool)
    ones = np.ones((1, 3), bool)
    m.update(
        np.array([[0, 1, 1]], np.uint8), np.array([[0, N, N]], np.uint8), np.array([[True, False, False]]), z, z, ones
    )
    m.update(np.array([[1, 1, 1]], np.uint8), np.array([[0, 0, 0]], np.uint8), ones, z, z, ones)
    assert m.compute()["classes"]["road"]["recall"] == pytest.approx(0.25)


def test_empty_metrics_are_null():
    r = SemanticMetrics().compute()
    assert r["mean_recall"] is None and r["mean_iou"] is None
    assert all(r["classes"][k]["support"] == 0 and r["classes"][k]["recall"] is None for k in CLASSES)


def test_summarize_exact_ratios():
    counts = {k: {"tp": 0, "fp": 0, "fn": 0} for k in CLASSES}
    counts["road"] = {"tp": 7, "fp": 2, "fn": 3}
    r = summarize(counts)
    assert r["classes"]["road"]["recall"] == 7 / 10
    assert r["classes"]["road"]["precision"] == 7 / 9
    assert r["classes"]["road"]["iou"] == 7 / 12
    assert r["mean_recall"] == 7 / 10
