"""Summary slices by platform, time gap and difficulty (localize.metrics.slices), against hand-computed values."""

import numpy as np
import pytest

from localize.metrics import gap_slice, slices, summarize
from localize.records import QueryRecord
from localize.summaries import variant_summary

# six queries: errors, platform, gap (days), closest map view (m, deg)
ERR_M = [0.5, 3.0, 0.2, 10.0, 2.0, 0.9]
ERR_DEG = [1.0, 1.0, 6.0, 1.0, 4.0, 1.9]
PLATFORM = ["car", "car", "backpack", "car", "backpack", "backpack"]
GAP = [0.2, 0.99, 1.0, 29.9, 30.0, 400.0]  # same_day: 0, 1; days: 2, 3; months: 4, 5
CLOSEST_M = [5.0, 5.0, 20.0, 20.0, 10.0, 3.0]  # easy: 0, 5; hard: 2; medium: 1, 3, 4 (10 m is not > 10 m)
CLOSEST_DEG = [10.0, 50.0, 70.0, 30.0, 70.0, 44.0]

# By hand. Recall at (1, 2): queries 0, 5; at (2.5, 5): 0, 4, 5; at (5, 10): all but 3.
# AUC terms 1 - max(dt/M, dr/D), clipped at 0: (2.5, 5): .8 0 0 0 .2 .62; (5, 10): .9 .4 .4 0 .6 .81.
EXPECTED = {
    "platform": {
        "car": (3, [100 / 3, 100 / 3, 200 / 3], [80 / 3, 130 / 3]),
        "backpack": (3, [100 / 3, 200 / 3, 100.0], [82 / 3, 181 / 3]),
    },
    "gap": {
        "same_day": (2, [50.0, 50.0, 100.0], [40.0, 65.0]),
        "days": (2, [0.0, 0.0, 50.0], [0.0, 20.0]),
        "months": (2, [50.0, 100.0, 100.0], [41.0, 70.5]),
    },
    "difficulty": {
        "easy": (2, [100.0, 100.0, 100.0], [71.0, 85.5]),
        "medium": (3, [0.0, 100 / 3, 200 / 3], [20 / 3, 100 / 3]),
        "hard": (1, [0.0, 0.0, 100.0], [0.0, 40.0]),
    },
}
RECALL_KEYS = ["1m_2deg", "2.5m_5deg", "5m_10deg"]
AUC_KEYS = ["2.5m_5deg", "5m_10deg"]


def _check(got: dict, expected: dict) -> None:
    assert set(got) == set(expected)
    for axis, names in expected.items():
        assert list(got[axis]) == list(names), axis
        for name, (n, rec, auc) in names.items():
            block = got[axis][name]
            assert block["queries"] == n, (axis, name)
            assert [block["recall"][k] for k in RECALL_KEYS] == pytest.approx(rec, abs=1e-3), (axis, name)
            assert [block["auc"][k] for k in AUC_KEYS] == pytest.approx(auc, abs=1e-3), (axis, name)


def test_slices_match_hand_computed_recall_and_auc():
    _check(slices(ERR_M, ERR_DEG, PLATFORM, GAP, CLOSEST_M, CLOSEST_DEG), EXPECTED)


def test_gap_boundaries_and_difficulty_reuses_the_splits():
    assert list(gap_slice([0.0, 0.999, 1.0, 29.999, 30.0, 1e4, -0.5, np.nan])) == [
        "same_day",
        "same_day",
        "days",
        "days",
        "months",
        "months",
        "same_day",
        "",
    ]
    s = summarize(np.array(ERR_M), np.array(ERR_DEG), CLOSEST_M, CLOSEST_DEG, np.ones(6))
    assert slices(ERR_M, ERR_DEG, PLATFORM, GAP, CLOSEST_M, CLOSEST_DEG)["difficulty"] == s["splits"]


def test_empty_slices_are_kept_with_zero_queries_and_null_metrics():
    got = slices([0.1, 0.2], [0.1, 0.2], ["car", "car"], [0.5, 0.5], [1.0, 1.0], [1.0, 1.0])
    assert got["platform"]["car"]["queries"] == 2 and got["platform"]["car"]["recall"]["1m_2deg"] == 100.0
    empty = got["platform"]["backpack"]
    assert empty["queries"] == 0 and set(empty["recall"].values()) == {None} and set(empty["auc"].values()) == {None}
    assert got["gap"]["days"]["queries"] == got["gap"]["months"]["queries"] == 0
    none = slices([], [], [], [], [], [])
    assert all(b["queries"] == 0 for axis in none.values() for b in axis.values())


def test_every_variant_summary_carries_the_slices():
    recs = [
        QueryRecord(
            query=f"q{i}",
            segment="s",
            tile="t",
            solver="ransac",
            modality="multi",
            err_m=ERR_M[i],
            err_deg=ERR_DEG[i],
            closest_view_m=CLOSEST_M[i],
            closest_view_deg=CLOSEST_DEG[i],
            platform=PLATFORM[i],
            gap_days=GAP[i],
            score=0.0,
            seconds=0.5,
            map_seconds=1.0,
            pred_x=0.0,
            pred_y=0.0,
            pred_yaw_deg=0.0,
            gt_x=0.0,
            gt_y=0.0,
            gt_yaw_deg=0.0,
        )
        for i in range(6)
    ]
    summary = variant_summary(recs)
    _check(summary["slices"], EXPECTED)
    assert summary["queries"] == 6 and summary["slices"]["difficulty"] == summary["splits"]
    for axis in summary["slices"].values():  # each axis partitions the queries
        assert sum(b["queries"] for b in axis.values()) == 6
