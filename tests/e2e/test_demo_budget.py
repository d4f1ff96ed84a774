"""The demo's time plan: fixed costs priced from the city's counts and one timed map, and stage_minutes
splitting what is left after them by share."""

import pytest

from snapseg.app.demo import Stage, _stages, fixed_total, stage_minutes
from snapseg.app.demo_plan import REF_MAP_S, CityWork, MapTimes, fixed_seconds


def _stage(name, share, fixed_s, at_least=None):
    return Stage(name, lambda o: False, lambda a, o, m: [], share, at_least, fixed_s=fixed_s)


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


def test_fixed_seconds_count_maps_solves_and_overheads():
    """Maps on a machine twice as slow as the project machine: 2 x every reference time; warm maps (frozen units
    read from the cache) take a quarter of that."""
    work = CityWork(train_tiles=10, val_tiles=4, test_tiles=6, query_tiles=3, queries=12, controls=2)
    f = fixed_seconds(work, MapTimes(2 * REF_MAP_S, 0.5 * REF_MAP_S))
    cold, warm = 0.8 * 2 * REF_MAP_S, 0.8 * 0.5 * REF_MAP_S  # a map inside a stage: 0.8 of a timed one
    assert f["finetune-pretrained"] == pytest.approx((10 + 4 + 6) * warm + 2 * 25.0)
    assert f["finetune-imagenet"] == f["finetune-pretrained"]
    assert f["finetune-random"] == pytest.approx((10 + 4 + 6) * cold + 2 * 25.0)  # other frozen units
    assert f["finetune-scratch"] == pytest.approx((4 + 6) * warm + 2 * 41.0)  # its train maps are its training
    # 3 tiles x (1 map for the 3 variants + the random control: cold; the ImageNet control: warm) of 0.7 (fewer
    # views); 12 queries x 5 solves of 2 x 0.39 s
    assert f["localize"] == pytest.approx(3 * 0.7 * (2 * cold + warm) + 12 * 5 * 0.78 + 2 * 9.0)
    assert f["pretrain"] == pytest.approx(2 * 22.0)


@pytest.mark.parametrize("minutes", [20.0, 30.0])
def test_priced_plan_spends_a_budget_that_holds_it(minutes):
    """Every stage at its priced cost (the default city's counts, maps at the reference speed): the plan
    spends the budget and no more, and the scratch baseline gets at least the pretrained head's wall time."""
    stages = _stages()
    fixed = fixed_seconds(CityWork(28, 8, 16, 12, 48, 2), MapTimes(REF_MAP_S, REF_MAP_S))
    for st in stages:
        st.fixed_s = fixed.get(st.name, st.fixed_s)
    left, times = minutes * 60.0, {}
    assert fixed_total(stages) < left
    for i, st in enumerate(stages):
        train = stage_minutes(stages, i, left, times) * 60 if st.share else 0.0
        if st.name in ("finetune-random", "finetune-imagenet"):  # the pretrained head's steps: about its time
            train = times["finetune-pretrained"] - fixed["finetune-pretrained"]
        times[st.name] = st.fixed_s + train
        left -= times[st.name]
    assert sum(times.values()) == pytest.approx(minutes * 60, abs=1.0)
    assert times["finetune-scratch"] >= times["finetune-pretrained"] + fixed["finetune-scratch"] - 1e-6
    assert times["pretrain"] - fixed["pretrain"] > 0.5 * (minutes * 60 - fixed_total(stages))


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


def test_price_fixed_work_sets_the_stages_costs_and_says_when_the_budget_is_too_small(monkeypatch, capsys, tmp_path):
    """With the counts and the map time given, the planned stages carry fixed_seconds' values; a 14-minute
    budget below fixed work + the 0.5-minute floors is said in one line with the budget that would hold it;
    a mapper without backbone weights drops the ImageNet-init stage from the plan."""
    import argparse

    from snapseg.app import demo, demo_plan

    work = CityWork(28, 8, 16, 15, 48, 2)
    monkeypatch.setattr(demo_plan, "city_work", lambda *a, **k: work)
    monkeypatch.setattr(demo_plan, "time_maps", lambda *a, **k: MapTimes(2 * REF_MAP_S, REF_MAP_S))
    args = argparse.Namespace(
        backbone=None, pretrain_preset="cpu", train_fraction=0.5, max_queries=48, budget_minutes=14
    )
    stages = _stages()
    plan = demo.price_fixed_work(args, tmp_path, stages, left_s=13 * 60.0)
    expected = fixed_seconds(work, MapTimes(2 * REF_MAP_S, REF_MAP_S))
    assert plan["fixed_seconds"] == {k: round(v, 1) for k, v in expected.items()} and plan["work"]["queries"] == 48
    assert {s.name: s.fixed_s for s in stages if s.name in expected} == expected
    out = capsys.readouterr().out.splitlines()
    total = fixed_total(stages)
    assert out[0].startswith(f"plan: {total / 60:.1f} min of fixed work") and total > 13 * 60
    need = (60 + total + 5 * 30) / 60  # 1 minute spent before, the fixed work, 5 training stages at 0.5 min
    assert out[1] == (
        f"plan: the 14-minute budget is too small for this city here: expect about {need:.0f} min "
        f"(`--minutes {need:.0f}` plans for it; --max-queries fewer queries)"
    )
    no_weights = argparse.Namespace(**{**vars(args), "pretrain_preset": "tiny"})  # BiT from scratch, both encoders
    stages = _stages()
    demo.price_fixed_work(no_weights, tmp_path, stages, left_s=60 * 60.0)
    assert "finetune-imagenet" not in {s.name for s in stages}
    assert len(capsys.readouterr().out.splitlines()) == 1  # an hour holds it: no second line
