"""Per-class metrics against hand-computed confusion counts (absent classes, ignored cells, micro sums), average
precision against sklearn's, the calibrated thresholds against a brute-force search, and the trivial row."""

import json

import numpy as np
import pytest
import torch
from sklearn.metrics import average_precision_score

from finetune.instances import label_instances
from finetune.metrics import SemanticMetrics, summarize_semantics, trivial_metrics
from finetune.thresholds import DEFAULT_THRESHOLD, ObjectThresholds, best_f1_threshold, read_thresholds
from snapseg.data.classes import CLASSES, NUM_OBJECT, NUM_SURFACE, OBJECT_CLASSES, SURFACE_CLASSES
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError

N = 255


def _onehot(ids: np.ndarray) -> np.ndarray:
    """(..., ) surface ids (255 allowed) -> (..., 5) one-hot float32 "probabilities"."""
    return np.eye(NUM_SURFACE, dtype=np.float32)[np.minimum(ids, NUM_SURFACE - 1)]


def _update(m: SemanticMetrics, pred, gt, valid, opred, ogt, ovalid) -> None:
    """Hard predictions as scores: one-hot surfaces, objects 1.0 / 0.0."""
    m.update(pred, _onehot(pred), gt, valid, opred.astype(np.float32), ogt, ovalid)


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
    _update(m, pred, gt, valid, opred, ogt, ovalid)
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
        "f1": None,
        "ap": None,
    }
    assert c["sidewalk"]["f1"] == pytest.approx(2 / 4) and c["pole"]["f1"] == 0.0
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
    # mean precision over the classes with support; pole (support, nothing predicted) counts 0
    assert r["object"]["mean_precision"] == pytest.approx((0.5 + 0.0) / 2)
    assert set(c) == set(CLASSES)
    assert "null" in json.dumps(r)
    # without calibrated thresholds the calibrated block is the 0.5 one
    assert r["calibrated"]["calibrated"] is False
    assert {k: r["calibrated"]["classes"]["fence"][k] for k in ("tp", "fp", "fn")} == {"tp": 1, "fp": 1, "fn": 1}


def test_micro_aggregation_over_tiles():
    """Counts are summed over tiles: a tile with 1 of 1 right and one with 0 of 3 give 1/4, not 1/2."""
    m = SemanticMetrics()
    z = np.zeros((1, 3, NUM_OBJECT), bool)
    ones = np.ones((1, 3), bool)
    _update(
        m,
        np.array([[0, 1, 1]], np.uint8),
        np.array([[0, N, N]], np.uint8),
        np.array([[True, False, False]]),
        z,
        z,
        ones,
    )
    _update(m, np.array([[1, 1, 1]], np.uint8), np.array([[0, 0, 0]], np.uint8), ones, z, z, ones)
    assert m.compute()["classes"]["road"]["recall"] == pytest.approx(0.25)


def test_empty_metrics_are_null():
    r = SemanticMetrics().compute()
    assert r["mean_recall"] is None and r["mean_iou"] is None
    assert all(r["classes"][k]["support"] == 0 and r["classes"][k]["recall"] is None for k in CLASSES)


def test_summarize_exact_ratios():
    counts = {k: {"tp": 0, "fp": 0, "fn": 0} for k in CLASSES}
    counts["road"] = {"tp": 7, "fp": 2, "fn": 3}
    r = summarize_semantics(counts)
    assert r["classes"]["road"]["recall"] == 7 / 10
    assert r["classes"]["road"]["precision"] == 7 / 9
    assert r["classes"]["road"]["iou"] == 7 / 12
    assert r["mean_recall"] == 7 / 10


def _random_split(seed: int, tiles: int = 3, shape=(6, 9)):
    """Hand-made scores with ties (rounded to 0.1), partly invalid cells and a class without support."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(tiles):
        gt = rng.integers(0, 4, shape).astype(np.uint8)  # tree (4) never occurs
        gt[rng.random(shape) < 0.1] = N
        valid = (gt != N) & (rng.random(shape) > 0.1)
        logits = rng.normal(size=shape + (NUM_SURFACE,)) + 2 * _onehot(gt)
        probs = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
        ogt = rng.random(shape + (NUM_OBJECT,)) < [0.3, 0.1, 0.05, 0.2, 0.0]  # traffic_light: no support
        oprobs = np.round(np.clip(0.3 * ogt + rng.random(ogt.shape) * 0.7, 0, 1), 1).astype(np.float32)
        ovalid = rng.random(shape) > 0.15
        out.append((probs.argmax(-1).astype(np.uint8), probs.astype(np.float32), gt, valid, oprobs, ogt, ovalid))
    return out


def test_average_precision_equals_sklearn():
    split = _random_split(0)
    m = SemanticMetrics()
    for t in split:
        m.update(*t)
    ap = m.compute()
    probs = np.concatenate([t[1][t[3]] for t in split])
    gt = np.concatenate([t[2][t[3]] for t in split])
    oprobs = np.concatenate([t[4][t[6]] for t in split])
    ogt = np.concatenate([t[5][t[6]] for t in split])
    for k, name in enumerate(SURFACE_CLASSES):
        if (gt == k).any():
            assert ap["classes"][name]["ap"] == pytest.approx(average_precision_score(gt == k, probs[:, k]), abs=1e-6)
        else:
            assert ap["classes"][name]["ap"] is None
    for k, name in enumerate(OBJECT_CLASSES):
        if ogt[:, k].any():
            want = average_precision_score(ogt[:, k], oprobs[:, k])
            assert ap["classes"][name]["ap"] == pytest.approx(want, abs=1e-6), name
        else:
            assert ap["classes"][name]["ap"] is None
    with_support = [ap["classes"][n]["ap"] for n in CLASSES if ap["classes"][n]["support"] > 0]
    assert len(with_support) == 8 and ap["mean_ap"] == pytest.approx(np.mean(with_support))


def test_constant_scores_get_the_positive_rate():
    split = _random_split(1)
    m = SemanticMetrics()
    for pred, probs, gt, valid, oprobs, ogt, ovalid in split:
        m.update(pred, np.full_like(probs, 0.2), gt, valid, np.full_like(oprobs, 0.7), ogt, ovalid)
    r = m.compute()
    gt = np.concatenate([t[2][t[3]] for t in split])
    ogt = np.concatenate([t[5][t[6]] for t in split])
    for k in range(4):
        assert r["classes"][SURFACE_CLASSES[k]]["ap"] == pytest.approx((gt == k).mean(), abs=1e-7)
    for k in range(4):
        assert r["classes"][OBJECT_CLASSES[k]]["ap"] == pytest.approx(ogt[:, k].mean(), abs=1e-7)


def _brute_best(scores: np.ndarray, labels: np.ndarray) -> tuple[float, float]:
    """Every distinct score as the threshold (predict >=), F1 from counts; the highest of the best."""
    best = (-1.0, None)
    for t in sorted(set(scores.tolist()), reverse=True):
        q = scores >= t
        tp, fp, fn = (q & labels).sum(), (q & ~labels).sum(), (~q & labels).sum()
        f1 = 2 * tp / (2 * tp + fp + fn)
        if f1 > best[0]:
            best = (f1, t)
    return best[1], best[0]


@pytest.mark.parametrize("seed", range(5))
def test_best_f1_threshold_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    labels = rng.random(300) < 0.1
    scores = np.round(np.clip(rng.random(300) * 0.6 + 0.4 * labels, 0, 1), 2).astype(np.float32)
    t, f1 = best_f1_threshold(torch.from_numpy(scores), torch.from_numpy(labels))
    bt, bf1 = _brute_best(scores, labels)
    assert t == bt and f1 == pytest.approx(bf1)


def test_best_f1_threshold_ties_and_no_support():
    # thresholds 0.9 (tp 1, fp 0, fn 1: F1 2/3) and 0.2 (tp 2, fp 2: F1 2/3) tie: the highest wins
    scores, labels = torch.tensor([0.9, 0.2, 0.2, 0.2]), torch.tensor([True, True, False, False])
    assert best_f1_threshold(scores, labels) == (pytest.approx(0.9), pytest.approx(2 / 3))
    assert best_f1_threshold(scores, torch.zeros(4, dtype=torch.bool)) == (DEFAULT_THRESHOLD, None)
    th = ObjectThresholds.fit(torch.rand(10, 5), torch.zeros(10, 5))
    assert th.values == (DEFAULT_THRESHOLD,) * 5 and th.val_support == (0,) * 5


def test_calibrated_counts_use_the_thresholds():
    split = _random_split(2)
    th = ObjectThresholds((0.3, 0.5, 0.7, 0.9, 0.1))
    m = SemanticMetrics(th)
    for t in split:
        m.update(*t)
    cal = m.compute()["calibrated"]
    oprobs = np.concatenate([t[4][t[6]] for t in split])
    ogt = np.concatenate([t[5][t[6]] for t in split])
    for k, name in enumerate(OBJECT_CLASSES):
        q, g = oprobs[:, k] >= th.values[k], ogt[:, k]
        c = cal["classes"][name]
        assert (c["tp"], c["fp"], c["fn"], c["threshold"]) == (
            (q & g).sum(),
            (q & ~g).sum(),
            (~q & g).sum(),
            th.values[k],
        )
    f1 = [cal["classes"][n]["f1"] for n in CLASSES if cal["classes"][n]["support"] > 0]
    assert cal["mean_f1"] == pytest.approx(np.mean(f1)) and len(f1) == 8


def test_trivial_row_by_hand():
    split = _random_split(3)
    tile = Tile(0.0, 0.0, 0.0, 9 * 0.2, 6 * 0.2, 0.2)
    gts = [(gt, valid, ogt, ovalid, tile) for _, _, gt, valid, _, ogt, ovalid in split]
    r = trivial_metrics(gts, majority_surface=2)
    gt = np.concatenate([t[2][t[3]] for t in split])
    ogt = np.concatenate([t[5][t[6]] for t in split])
    assert r["majority_surface"] == "crosswalk"
    assert r["classes"]["crosswalk"]["recall"] == 1.0 and r["classes"]["road"]["recall"] == 0.0
    for k, name in enumerate(OBJECT_CLASSES[:4]):
        p = ogt[:, k].mean()
        c = r["classes"][name]
        assert c["recall"] == 1.0 and c["precision"] == pytest.approx(p) and c["f1"] == pytest.approx(2 * p / (1 + p))
        assert c["ap"] == pytest.approx(p, abs=1e-7)
    assert r["classes"]["traffic_light"]["recall"] is None
    p = (gt == 2).mean()
    assert r["classes"]["crosswalk"]["f1"] == pytest.approx(2 * p / (1 + p))
    # 3 surfaces with support at recall 0, 1 at 1, 4 objects at 1
    assert r["mean_recall"] == pytest.approx(5 / 8)
    assert r["calibrated"]["mean_f1"] == pytest.approx(r["mean_f1"])
    # the constant's object instances: the components of each tile's scored cells, against the true ones
    predicted = sum(label_instances(t[6])[1] for t in split)
    for k, name in enumerate(OBJECT_CLASSES):
        c = r["objects_within"]["1m"]["classes"][name]
        assert c["tp"] + c["fp"] == predicted
        assert c["support"] == sum(label_instances(t[5][..., k] & t[6])[1] for t in split)


def test_thresholds_documents_round_trip_and_refuse_other_classes(capsys):
    th = ObjectThresholds((0.1, 0.2, 0.3, 0.4, 0.5), (0.5, None, 0.1, 0.2, 0.3), (3, 0, 1, 2, 3))
    assert ObjectThresholds.from_dict(json.loads(json.dumps(th.to_dict())), "x") == th
    assert read_thresholds({"object_thresholds": th.to_dict()}, "head.json") == th
    assert read_thresholds({}, "old/head.json") == ObjectThresholds.default()
    assert capsys.readouterr().err.count("\n") == 1  # one line, on stderr
    bad = {**th.to_dict(), "classes": ["fence", "pole", "street_light", "traffic_sign", "bench"]}
    with pytest.raises(InputError, match="head.json: object_thresholds classes .* differ"):
        read_thresholds({"object_thresholds": bad}, "head.json")
    with pytest.raises(InputError, match="values must be 5 numbers"):
        ObjectThresholds.from_dict({**th.to_dict(), "values": [0.5] * 4}, "head.json")
    with pytest.raises(InputError, match="values must be 5 numbers"):
        ObjectThresholds.from_dict({**th.to_dict(), "values": [0.5, 0.5, 0.5, 0.5, 2.0]}, "head.json")
