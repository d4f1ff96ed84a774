"""The demo's time plan: stage_minutes splits what is left after the fixed costs by share."""

import pytest

from snapseg.app.demo import Stage, _stages, stage_minutes


def _stage(name, share, fixed_s, at_least=None):
    return Stage(name, lambda o: False, lambda a, o, m: [], share, fixed_s, at_least)


def test_share_of_what_is_left_after_fixed_costs():
    stages = [_stage("a", 0.5, 60.0), _stage("b", 0.0, 40.0), _stage("c", 0.25, 20.0)]
    # 600 s left - 120 s fixed = 480 s; "a" holds 0.5 of the 0.75 share left: 320 s
    assert stage_minutes(stages, 0, 600.0, {}) == pytest.approx(320 / 60)
    assert stage_minutes(stages, 1, 300.0, {}) == 0.5  # no share: the floor
    # "a" ran over: 260 s left - 60 s fixed = 200 s, all of it for "c"
    assert stage_minutes(stages, 2, 260.0, {}) == pytest.approx(240 / 60)


def test_a_stage_held_to_another_wall_time():
    stages = [_stage("head", 0.5, 50.0), _stage("scratch", 0.5, 10.0, at_least="head")]
    # scratch will train head's fixed 50 s longer than head trains: 400 - 50 - 10 - 50 = 290 s, half each
    assert stage_minutes(stages, 0, 400.0, {}) == pytest.approx(145 / 60)
    assert stage_minutes(stages, 1, 0.0, {}) == 0.5  # over budget already: the floor
    assert stage_minutes(stages, 1, 0.0, {"head": 150.0}) == pytest.approx(2.5)  # at least head's wall time


def test_default_plan_fits_the_budget():
    """With every stage at its planned cost, the default 14-minute plan spends the budget and no more."""
    stages, left, times = _stages(), 14 * 60.0, {}
    for i, st in enumerate(stages):
        train = stage_minutes(stages, i, left, times) * 60 if st.share else 0.0
        if st.name in ("finetune-random", "finetune-imagenet"):  # the pretrained head's steps: about its time
            train = times["finetune-pretrained"] - next(s for s in stages if s.name == "finetune-pretrained").fixed_s
        times[st.name] = st.fixed_s + train
        left -= times[st.name]
    assert sum(times.values()) == pytest.approx(14 * 60, abs=1.0)
    assert times["finetune-scratch"] >= times["finetune-pretrained"] + stages[-1].fixed_s - 1e-6
    assert times["pretrain"] > 0.4 * 14 * 60


def test_pretrain_curve_joins_attempts_later_wins_and_skips_cut_rows(tmp_path):
    """Attempt 0 was killed after logging step 4 (past its step-2 checkpoint) and mid-row; attempt 1
    resumed at step 2 and logged steps 4 and 6 again: one row per step, attempt 1's where both logged."""
    from snapseg.app.demo import _pretrain_curve

    for version, text in (
        (0, "step,train/loss,val/loss,val/point_rank\n2,,5.0,0.4\n4,,4.0,0.3\n8,,3."),
        (1, "step,train/loss,val/loss,val/point_rank\n3,1.0,,\n4,,4.5,0.35\n6,,3.5,0.2\n"),
    ):
        d = tmp_path / "logs" / f"version_{version}"
        d.mkdir(parents=True)
        (d / "metrics.csv").write_text(text)
    assert _pretrain_curve(tmp_path) == [
        {"step": 2, "loss": 5.0, "point_rank": 0.4},
        {"step": 4, "loss": 4.5, "point_rank": 0.35},
        {"step": 6, "loss": 3.5, "point_rank": 0.2},
    ]
