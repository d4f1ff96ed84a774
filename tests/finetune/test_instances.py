"""Object instances found within a distance (finetune.instances) on hand-made rasters whose expected counts are
worked out by hand: the radii (inside, outside, exactly on), one-to-one greedy matching, 8-connectivity, the
scored mask, the mean-probability score, AP on a hand-ranked example, null classes, and the recomputation of a
predictions folder at each file's own cell size."""

import json

import numpy as np
import pytest

from finetune.instances import (
    RULE,
    ObjectInstances,
    average_precision,
    centroids,
    label_instances,
    match,
    mean_scores,
)
from finetune.metrics import headline
from finetune.scoring import metrics_from_predictions
from finetune.thresholds import ObjectThresholds
from snapseg.data.classes import NUM_OBJECT, NUM_SURFACE, OBJECT_CLASSES
from snapseg.geo.tiles import Tile
from snapseg.infra.atomic import save_npz
from snapseg.infra.errors import InputError

ROWS, COLS, CELL = 16, 64, 0.1
TILE = Tile(10.0, -5.0, 0.3, COLS * CELL, ROWS * CELL, CELL)  # 6.4 x 1.6 m at 0.1 m; the yaw changes nothing
POLE = OBJECT_CLASSES.index("pole")


def _rasters() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Empty (probs (R, W, 5) float32, gt (R, W, 5) bool, scored (R, W) all True)."""
    return (
        np.zeros((ROWS, COLS, NUM_OBJECT), np.float32),
        np.zeros((ROWS, COLS, NUM_OBJECT), bool),
        np.ones((ROWS, COLS), bool),
    )


def _score(tiles: list[tuple], thresholds: ObjectThresholds | None = None) -> dict:
    m = ObjectInstances(thresholds or ObjectThresholds.default())
    for probs, gt, scored in tiles:
        m.update(probs, gt, scored, TILE)
    return m.compute()


def _counts(block: dict, name: str = "pole") -> tuple[int, int, int]:
    c = block["classes"][name]
    return c["tp"], c["fp"], c["fn"]


def test_components_are_8_connected_with_centroids_in_metres():
    mask = np.zeros((ROWS, COLS), bool)
    mask[2, 3] = mask[3, 4] = True  # touching only at a corner: one instance
    mask[2, 10] = mask[2, 12] = True  # a one-cell gap: two instances
    labels, n = label_instances(mask)
    assert n == 3
    xy = centroids(labels, n, TILE)
    # cell (i, j) has its centre at tile x = -3.2 + (j + 0.5) * 0.1, y = -0.8 + (i + 0.5) * 0.1
    assert xy == pytest.approx(
        np.array([[-3.2 + 0.4, -0.8 + 0.3], [-3.2 + 1.05, -0.8 + 0.25], [-3.2 + 1.25, -0.8 + 0.25]])
    )
    probs = np.zeros((ROWS, COLS), np.float16)
    probs[2, 3], probs[3, 4] = 0.5, 0.75
    assert mean_scores(labels, n, probs)[0] == 0.625


def test_radius_inside_outside_and_exactly_on():
    probs, gt, scored = _rasters()
    # true single cells; predicted two-cell runs whose centroid is half a cell off the grid
    gt[4, 5, POLE] = True
    probs[4, 9:11, POLE] = 0.9  # centroid col 9.5: 0.45 m away -> matched at 0.5 m and 1 m
    gt[4, 25, POLE] = True
    probs[4, 34:36, POLE] = 0.9  # col 34.5: 0.95 m -> just inside 1 m, outside 0.5 m
    gt[12, 50, POLE] = True
    probs[12, 60:62, POLE] = 0.9  # col 60.5: 1.05 m -> just outside 1 m
    r = _score([(probs, gt, scored)])
    assert _counts(r["1m"]) == (2, 1, 1) and _counts(r["0.5m"]) == (1, 2, 2)
    c = r["1m"]["classes"]["pole"]
    assert (c["precision"], c["recall"], c["support"]) == (pytest.approx(2 / 3), pytest.approx(2 / 3), 3)
    assert c["f1"] == pytest.approx(2 * 2 / (2 * 2 + 1 + 1))
    # a centroid exactly 1 m away (10 cells) matches whatever the float rounding of the distance
    xy = TILE.grid_to_tile(np.array([[45.5, 8.5], [55.5, 8.5]]))
    assert match(xy[1:], np.ones(1), xy[:1], 1.0).tolist() == [True]
    assert match(xy[1:], np.ones(1), xy[:1], 0.99).tolist() == [False]


def test_one_to_one_greedy_by_score():
    # two true instances within 1 m of one prediction: only one matches (the nearer), the other is missed
    probs, gt, scored = _rasters()
    gt[8, 20, POLE] = gt[8, 28, POLE] = True  # 0.5 m and 0.3 m from the prediction at col 25
    probs[8, 25, POLE] = 0.9
    r = _score([(probs, gt, scored)])
    assert _counts(r["1m"]) == (1, 0, 1) and _counts(r["0.5m"]) == (1, 0, 1)
    hit = match(np.array([[0.0, 0.0]]), np.ones(1), np.array([[0.5, 0.0], [0.3, 0.0]]), 1.0)
    assert hit.tolist() == [True]
    # two predictions near one true instance: the higher-scoring one takes it although the other is nearer
    pred_xy, true_xy = np.array([[0.8, 0.0], [0.1, 0.0]]), np.array([[0.0, 0.0]])
    assert match(pred_xy, np.array([0.9, 0.6]), true_xy, 1.0).tolist() == [True, False]
    assert match(pred_xy, np.array([0.6, 0.9]), true_xy, 1.0).tolist() == [False, True]


def test_the_score_is_the_mean_probability():
    """Two predicted components compete for one true instance: the one of the higher mean probability wins,
    although the other holds the highest single probability."""
    probs, gt, scored = _rasters()
    gt[8, 30, POLE] = True
    probs[8, 26:29, POLE] = [0.5, 0.5, 1.0]  # mean 0.667, nearest cell at 0.2 m, centroid at 0.3 m
    probs[8, 33:35, POLE] = [0.875, 0.875]  # mean 0.875, centroid at 0.35 m
    m = ObjectInstances(ObjectThresholds.default())
    m.update(probs, gt, scored, TILE)
    assert np.concatenate(m.scores[POLE]).tolist() == pytest.approx([2 / 3, 0.875])
    assert [h.tolist() for h in m.hits[1.0][POLE]] == [[False, True]]


def test_instances_outside_the_scored_mask_are_ignored():
    probs, gt, scored = _rasters()
    scored[:, 40:] = False
    gt[3, 50, POLE] = True  # an unscored true instance, and a prediction on it
    probs[3, 50, POLE] = 0.9
    gt[10, 38:43, POLE] = True  # cut by the mask: only cols 38-39 count, centroid col 38.5
    probs[10, 41, POLE] = 0.9  # unscored: not a prediction
    r = _score([(probs, gt, scored)])
    assert _counts(r["1m"]) == (0, 0, 1) and r["1m"]["classes"]["pole"]["precision"] is None
    probs[10, 39, POLE] = 0.9  # scored now, 0.05 m from the cut instance's centroid
    assert _counts(_score([(probs, gt, scored)])["0.5m"]) == (1, 0, 0)


def test_ap_by_hand():
    # distinct scores 0.9, 0.8 (two tied), 0.5 over 3 true instances:
    # (R, P) = (1/3, 1), (2/3, 2/3), (2/3, 1/2) -> AP = 1/3 * 1 + 1/3 * 2/3 + 0 = 5/9
    scores, hits = np.array([0.8, 0.9, 0.5, 0.8]), np.array([False, True, False, True])
    assert average_precision(scores, hits, 3) == pytest.approx(5 / 9)
    assert average_precision(np.zeros(0), np.zeros(0, bool), 2) == 0.0
    assert average_precision(scores, hits, 0) is None


def test_ap_pools_the_ranked_instances_of_all_tiles():
    """Tile A: a TP at 0.875 and an FP at 0.75; tile B: a TP at 0.625, an FP at 0.5 and a missed instance.
    Ranked: TP, FP, TP, FP over 4 true instances -> AP = 1/4 * 1 + 1/4 * 2/3 = 5/12; counts summed (micro)."""
    a, b = _rasters(), _rasters()
    a[1][4, 10, POLE], a[0][4, 10, POLE], a[0][12, 40, POLE] = True, 0.875, 0.75
    a[1][4, 50, POLE] = True  # missed in tile A
    b[1][8, 20, POLE], b[0][8, 21, POLE], b[0][2, 60, POLE] = True, 0.625, 0.5
    b[1][14, 2, POLE] = True  # missed in tile B
    r = _score([a, b])
    c = r["1m"]["classes"]["pole"]
    assert (c["tp"], c["fp"], c["fn"], c["support"]) == (2, 2, 2, 4)
    assert c["ap"] == pytest.approx(5 / 12) and c["recall"] == 0.5 and c["precision"] == 0.5
    # at a pole threshold of 0.7 tile B's predictions are gone: ranked TP, FP over 4 -> AP = 1/4 * 1
    th = ObjectThresholds((0.5, 0.7, 0.5, 0.5, 0.5))
    c = _score([a, b], th)["1m"]["classes"]["pole"]
    assert (c["tp"], c["fp"], c["fn"]) == (1, 1, 3) and c["ap"] == pytest.approx(1 / 4)


def test_a_class_without_true_instances_is_null():
    probs, gt, scored = _rasters()
    gt[5, 5, POLE] = True
    probs[5, 5, POLE] = 0.9
    probs[10, 30, 0] = 0.9  # a fence prediction, no true fence
    r = _score([(probs, gt, scored)])
    for radius in ("1m", "0.5m"):
        fence, light = r[radius]["classes"]["fence"], r[radius]["classes"]["traffic_light"]
        assert (fence["tp"], fence["fp"], fence["fn"], fence["support"]) == (0, 1, 0, 0)
        assert fence["recall"] is None and fence["f1"] is None and fence["ap"] is None and fence["precision"] == 0.0
        assert light["precision"] is None and light["ap"] is None
        # the means are over the classes with a true instance: pole alone
        assert r[radius]["mean_f1"] == r[radius]["mean_ap"] == r[radius]["mean_recall"] == 1.0
    assert "null" in json.dumps(r) and r["rule"] == RULE and r["radii_m"] == [1.0, 0.5]
    assert headline({"objects_within": r})["object_f1_1m"] == 1.0
    assert _score([_rasters()])["1m"]["mean_f1"] is None


def _prediction_file(path, probs, gt, scored, cell: float) -> None:
    rows, cols = scored.shape
    tile = Tile(0.0, 0.0, 0.0, cols * cell, rows * cell, cell)
    surface = np.zeros((rows, cols), np.uint8)
    save_npz(
        path,
        surface=surface,
        surface_probs=np.eye(NUM_SURFACE, dtype=np.float16)[surface],
        object_probs=probs.astype(np.float16),
        gt_surface=surface,
        gt_objects=gt,
        valid=scored,
        valid_objects=scored,
        tile=tile.to_array(),
    )


def test_recomputed_from_prediction_files_at_their_cell_size(tmp_path):
    """The same rasters at 0.1 m and 0.2 m: a prediction 4 cells off its true instance is 0.4 m away in the first
    file (matched at 0.5 m) and 0.8 m in the second (matched at 1 m only)."""
    probs, gt, scored = _rasters()
    gt[8, 20, POLE], probs[8, 24, POLE] = True, 0.9
    _prediction_file(tmp_path / "a.npz", probs, gt, scored, 0.1)
    _prediction_file(tmp_path / "b.npz", probs, gt, scored, 0.2)
    metrics, n, trivial = metrics_from_predictions(tmp_path, majority_surface=0)
    r = metrics.compute()["objects_within"]
    assert n == 2 and _counts(r["1m"]) == (2, 0, 0) and _counts(r["0.5m"]) == (1, 1, 1)
    # the trivial row (every object class everywhere): one predicted instance per tile, centred on the tile
    t = trivial["objects_within"]["1m"]["classes"]["pole"]
    assert (t["tp"], t["fp"], t["fn"]) == (0, 2, 2)
    # a file without its tile is refused in one line naming it
    z = dict(np.load(tmp_path / "b.npz", allow_pickle=False))
    del z["tile"]
    save_npz(tmp_path / "b.npz", **z)
    with pytest.raises(InputError, match="b.npz: prediction file lacks tile"):
        metrics_from_predictions(tmp_path)
