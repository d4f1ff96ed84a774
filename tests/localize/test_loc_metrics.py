"""Localization metrics against hand-computed cases."""

import numpy as np
import pytest

from localize.metrics import auc, difficulty, recall, recall_curve, summarize, threshold_key


def test_recall_needs_both_errors_under_threshold():
    dt = np.array([0.5, 0.5, 3.0, 0.9, 1.0])
    dr = np.array([1.0, 3.0, 1.0, 1.9, 0.1])
    assert recall(dt, dr, 1.0, 2.0) == pytest.approx(40.0)  # queries 0 and 3; 1.0 m is not < 1.0 m
    assert recall(dt, dr, 5.0, 10.0) == pytest.approx(100.0)
    assert np.isnan(recall([], [], 1, 2))


def test_auc_hand_computed():
    # e = max(dt/2.5, dr/5): 0 -> 1, (1.25, 0) -> 0.5, (0, 2.5) -> 0.5, (2.5, 0) -> 1 (area 0), far -> 0
    dt = np.array([0.0, 1.25, 0.0, 2.5, 9.0])
    dr = np.array([0.0, 0.0, 2.5, 0.0, 0.0])
    assert auc(dt, dr, 2.5, 5.0) == pytest.approx(100 * (1 + 0.5 + 0.5 + 0 + 0) / 5)
    # the same under the (5 m, 10 deg) curve: e = 0, .25, .25, .5, 1
    assert auc(dt, dr, 5.0, 10.0) == pytest.approx(100 * (1 + 0.75 + 0.75 + 0.5 + 0) / 5)


def test_auc_equals_fine_trapezoid_of_recall_curve():
    rng = np.random.default_rng(0)
    dt, dr = rng.exponential(2.0, 300), rng.exponential(4.0, 300)
    s, r = recall_curve(dt, dr, 5.0, 10.0, steps=20001)
    trapezoid = float(np.sum((r[1:] + r[:-1]) / 2 * np.diff(s)))
    assert auc(dt, dr, 5.0, 10.0) == pytest.approx(trapezoid, abs=0.02)


def test_difficulty_splits():
    m = np.array([5.0, 5.0, 15.0, 15.0, 10.0, 15.0])
    d = np.array([30.0, 50.0, 70.0, 50.0, 30.0, 60.0])
    assert difficulty(m, d).tolist() == ["easy", "medium", "hard", "medium", "medium", "medium"]


def test_summary_layout_and_split_values():
    dt = np.array([0.5, 2.0, 20.0, 0.1])
    dr = np.array([1.0, 4.0, 50.0, 0.1])
    closest_m = np.array([1.0, 12.0, 30.0, 2.0])
    closest_deg = np.array([10.0, 20.0, 90.0, 5.0])
    s = summarize(dt, dr, closest_m, closest_deg, np.array([1.0, 2.0, 3.0, 2.0]))
    assert set(s) == {"queries", "seconds_per_query", "recall", "auc", "splits"}
    assert s["queries"] == 4 and s["seconds_per_query"] == 2.0
    assert set(s["recall"]) == {"1m_2deg", "2.5m_5deg", "5m_10deg"}
    assert set(s["auc"]) == {"2.5m_5deg", "5m_10deg"}
    assert s["recall"]["1m_2deg"] == 50.0 and s["recall"]["2.5m_5deg"] == 75.0
    assert s["splits"]["easy"]["queries"] == 2 and s["splits"]["easy"]["recall"]["1m_2deg"] == 100.0
    assert s["splits"]["medium"]["recall"]["2.5m_5deg"] == 100.0
    assert s["splits"]["hard"]["recall"]["5m_10deg"] == 0.0
    # medium query: e = max(2/2.5, 4/5) = 0.8 -> AUC 20 %
    assert s["splits"]["medium"]["auc"]["2.5m_5deg"] == pytest.approx(20.0)
    empty = summarize(dt[:0], dr[:0], closest_m[:0], closest_deg[:0], np.array([]))
    assert empty["recall"]["1m_2deg"] is None and empty["seconds_per_query"] is None


def test_threshold_key():
    assert threshold_key(2.5, 5.0) == "2.5m_5deg" and threshold_key(1, 2) == "1m_2deg"
