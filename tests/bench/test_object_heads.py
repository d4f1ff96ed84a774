"""bench/bench_object_heads.py's plan, head-step timing and table, on hand-made rows."""

from __future__ import annotations

from types import ModuleType

import pytest

from helpers.bench_scripts import load_bench


@pytest.fixture
def heads(monkeypatch) -> ModuleType:
    return load_bench("bench_object_heads.py", monkeypatch)


def test_plan_trains_the_shared_head_once(heads):
    plan = heads.plan([100, 400], 400, ["sqrt", "focal"], [0, 1])
    names = [h.name for h in plan]
    assert len(names) == len(set(names))
    # steps: 100, 400; weights: focal@400 (sqrt@400 is the steps' 400 head); seeds: pretrained subset 1 (subset 0
    # is that head again); two controls x 2 init seeds
    assert len(plan) == 2 + 1 + 1 + 4
    assert {h.features for h in plan} == {
        "features-pretrained",
        "features-imagenet-init0",
        "features-imagenet-init1",
        "features-random-init0",
        "features-random-init1",
    }

    # only the ImageNet-init control: the random-init heads are left out
    only = heads.plan([600], 1200, ["sqrt"], [0], ("imagenet",))
    assert [h.name for h in only] == [
        "pretrained-600steps-sqrt-subset0",
        "pretrained-1200steps-sqrt-subset0",
        "imagenet-1200steps-sqrt-subset0-init0",
    ]


def _row(heads, mode, steps, seconds, f1=0.2, weights="sqrt", subset=0, init=None):
    return {
        "mode": mode,
        "steps": steps,
        "weights": weights,
        "subset_seed": subset,
        "init_seed": init,
        "seconds": seconds,
        "object_f1_1m": f1,
        "object_f1_1m_classes": {c: f1 for c in heads.OBJECT_CLASSES},
        "object_cell_map": 0.1,
        "mean_ap": 0.5,
        "predicting": 5,
        "trivial_object_f1_1m": 0.017,
    }


def test_step_seconds_is_the_slope_after_the_map_building_run(heads):
    rows = [
        _row(heads, "pretrained", 50, 500.0),  # built the maps: left out
        _row(heads, "pretrained", 100, 40.0),
        _row(heads, "pretrained", 300, 50.0),
        _row(heads, "pretrained", 1100, 90.0),
        _row(heads, "random", 300, 400.0, init=0),  # other mappers build their maps too: not in the slope
        _row(heads, "pretrained", 300, 400.0, weights="focal"),  # neither are other weightings
    ]
    assert heads.step_seconds(rows) == pytest.approx((90.0 - 40.0) / 1000)
    assert heads.step_seconds(rows[:2]) is None  # one timed run has no slope


def test_table_lists_the_sweeps_and_the_seed_spread(heads):
    rows = [
        _row(heads, "pretrained", 300, 10.0, f1=0.25),
        _row(heads, "imagenet", 300, 10.0, f1=0.1, init=0),
        _row(heads, "imagenet", 300, 10.0, f1=0.3, init=1),
    ]
    text = heads.table(
        {"cpu": "X", "city": "c", "mapper": "m", "train_fraction": 0.5, "at": 300, "step_s": 0.05, "rows": rows}
    )
    assert "50 ms per head step" in text
    assert "| pretrained | 300 | sqrt | 0.250 |" in text
    assert "| imagenet (init seeds 0,1; 300 steps) | 0.200 ± 0.141 |" in text
