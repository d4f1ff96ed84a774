"""The demo's time plan: fixed costs priced from the city's counts, the maps and a localization query timed on
this machine, and stage_minutes splitting what is left after them by share."""

import pytest

from localize.run import QuerySeconds
from snapseg.app.demo_plan import (
    OVERHEAD_MAPS,
    STAGE_MAP_SHARE,
    CityWork,
    MapTimes,
    fixed_seconds,
    fixed_total,
    stage_minutes,
)
from snapseg.app.demo_stages import Stage
from snapseg.app.demo_stages import stages as all_stages

# the project machine (2-core AMD EPYC VM): a map 1.5 s cold, 0.7 s from the frozen-prefix cache; a localization
# map (6 views) 1.05 s, a query's BEV and RANSAC solve 0.39 s
PROJECT = (MapTimes(1.5, 0.7), QuerySeconds(1.05, 0.39))


def _stage(name, share, fixed_s, at_least=None):
    return Stage(name, lambda o: False, lambda a, o, m: None, share, at_least, fixed_s=fixed_s)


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
    """A machine where a map takes 3 s cold and 0.75 s warm (frozen units read from the cache), a localization map
    2 s and a query 0.5 s: the overheads are ratios of the cold map (twice the project machine's 1.5 s: twice its
    22, 9, 25 and 41 s), a stage's map 0.8 of a timed one."""
    work = CityWork(train_tiles=10, val_tiles=4, test_tiles=6, query_tiles=3, queries=12, controls=2)
    f = fixed_seconds(work, MapTimes(3.0, 0.75), QuerySeconds(map=2.0, query=0.5))
    assert STAGE_MAP_SHARE == 0.8 and OVERHEAD_MAPS["pretrain"] * 1.5 == pytest.approx(22.0)
    cold, warm = 0.8 * 3.0, 0.8 * 0.75
    assert f["finetune-pretrained"] == pytest.approx((10 + 4 + 6) * warm + 2 * 25.0)
    assert f["finetune-imagenet"] == f["finetune-pretrained"]
    assert f["finetune-random"] == pytest.approx((10 + 4 + 6) * cold + 2 * 25.0)  # other frozen units
    assert f["finetune-scratch"] == pytest.approx((4 + 6) * warm + 2 * 41.0)  # its train maps are its training
    # 3 tiles x (1 map of 2 s for the 3 variants + the random control's, cold; the ImageNet control's at the warm
    # share 0.25); 12 queries x (3 variants + 2 controls) x 0.5 s
    assert f["localize"] == pytest.approx(3 * 2.0 * (2 + 0.25) + 12 * 5 * 0.5 + 2 * 9.0)
    assert f["pretrain"] == pytest.approx(2 * 22.0)
    one_control = fixed_seconds(CityWork(10, 4, 6, 3, 12, 1), MapTimes(3.0, 0.75), QuerySeconds(2.0, 0.5))
    assert one_control["localize"] == pytest.approx(3 * 2.0 * 2 + 12 * 4 * 0.5 + 2 * 9.0)  # no ImageNet control


@pytest.mark.parametrize("minutes", [20.0, 30.0])
def test_priced_plan_spends_a_budget_that_holds_it(minutes):
    """Every stage at its priced cost (the default city's counts, maps at the reference speed): the plan
    spends the budget and no more, and the scratch baseline gets at least the pretrained head's wall time."""
    stages = all_stages()
    fixed = fixed_seconds(CityWork(28, 8, 16, 12, 48, 2), *PROJECT)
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
    """With the counts and the timings given (a machine twice as slow as the project machine), the planned stages
    carry fixed_seconds' values; a 14-minute budget below fixed work + the 0.5-minute floors is said in one line
    with the budget that would hold it; a mapper without backbone weights drops the ImageNet-init stage from the
    plan."""
    import argparse

    from snapseg.app import demo_plan

    work = CityWork(28, 8, 16, 15, 48, 2)
    slow = (MapTimes(2 * 1.5, 2 * 0.7), QuerySeconds(2 * 1.05, 2 * 0.39))
    monkeypatch.setattr(demo_plan, "city_work", lambda *a, **k: work)
    monkeypatch.setattr(demo_plan, "time_work", lambda *a, **k: slow)
    args = argparse.Namespace(
        backbone=None, pretrain_preset="cpu", train_fraction=0.5, max_queries=48, budget_minutes=14, solvers="ransac"
    )
    stages = all_stages()
    plan = demo_plan.price_fixed_work(args, tmp_path, stages, left_s=13 * 60.0)
    expected = fixed_seconds(work, *slow)
    assert plan["fixed_seconds"] == {k: round(v, 1) for k, v in expected.items()} and plan["work"]["queries"] == 48
    assert (plan["map_seconds"], plan["query_seconds"]) == (3.0, 0.78)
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
    stages = all_stages()
    demo_plan.price_fixed_work(no_weights, tmp_path, stages, left_s=60 * 60.0)
    assert "finetune-imagenet" not in {s.name for s in stages}
    assert len(capsys.readouterr().out.splitlines()) == 1  # an hour holds it: no second line
