"""Localization loop, map-to-map alignment and the `snapseg localize` CLI, with a field mapper
(helpers.localize_fakes.FieldMapper: features of one fixed smooth random field of WORLD xy, so frames and
bookkeeping are tested independently of the learned mapper).
"""

import csv
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from helpers.figure_check import colours, has_colour, legend_pixels, panel_pixels, tab_colour
from helpers.localize_fakes import (
    DAY,
    TILE,
    FieldMapper,
    cam_pose,
    one_tile_dataset,
    query_view,
    snapseg_cli,
    tiny_city,
)
from helpers.score_ref import reference_score
from localize.evaluate import EvalPlan, evaluate
from localize.records import closest_view
from localize.solvers import SolverConfig, estimate_pose, map_as_query, map_to_map_gt
from snapseg.geo.geometry import Pose3
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError
from snapseg.model import query_grid


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    rng = np.random.default_rng(0)
    queries = []
    for i in range(3):  # cameras near either end of the tile, looking inwards (most of the frustum on the map)
        side = 1 if i % 2 else -1
        xy = TILE.tile_to_world(np.array([side * rng.uniform(4, 6), rng.uniform(-2, 2)]))
        heading = TILE.yaw + (math.pi if side > 0 else 0.0) + rng.uniform(-0.35, 0.35)
        queries.append(query_view(f"q{i}", xy, heading, 130 * DAY, "backpack", "s1", "c1"))
    return one_tile_dataset(tmp_path_factory.mktemp("locdata"), "loc", queries)


def test_evaluate_localizes_every_query_with_both_solvers_and_variants(dataset):
    from snapseg.data.dataset import DatasetReader

    mapper = FieldMapper()
    plan = EvalPlan(
        [
            SolverConfig("ransac", num_poses=500, log_temperature=3.0, xy_range=0.6, deg_range=5.0),
            SolverConfig("voting", num_rotations=36, xy_range=0.6, deg_range=5.0),
        ],
        ["multi", "streetview", "aerial"],
        "test",
        map_views=20,
        view_margin=16.0,
    )
    recs = list(evaluate(DatasetReader(dataset), mapper, plan))
    assert len(recs) == 3 * 2 * 3
    assert mapper.calls == [(True, True)]  # the shared tile's map is built once, from both inputs
    assert mapper.derived == [("streetview",), ("aerial",)]  # the single-input variants are fused from its planes
    for r in recs:
        assert r.err_m < 0.3 and r.err_deg < 2.5, r  # within the 0.2 m / 0.25 deg grid quantisation
        assert r.platform == "backpack" and r.gap_days == pytest.approx(30.0, abs=1e-3)
        assert r.closest_view_m > 0 and 0 <= r.closest_view_deg <= 180


def test_maps_on_another_cell_still_localize(dataset):
    """--map-cell: every map is built on that grid of the same tile, and the poses come out in the same frame."""
    from snapseg.data.dataset import DatasetReader

    cells = []
    solver = SolverConfig("ransac", num_poses=500, log_temperature=3.0, xy_range=0.8, deg_range=5.0)
    plan = EvalPlan([solver], ["multi"], "test", map_views=20, map_cell=2 * TILE.cell)
    recs = list(evaluate(DatasetReader(dataset), FieldMapper(), plan, on_map=lambda *a: cells.append(a[-1].tile)))
    assert [(t.cell, t.shape, t.cx, t.yaw) for t in cells] == [
        (2 * TILE.cell, (TILE.shape[0] // 2, TILE.shape[1] // 2), TILE.cx, TILE.yaw)
    ]
    assert len(recs) == 3 and all(r.err_m < 0.5 and r.err_deg < 2.5 for r in recs)
    with pytest.raises(InputError, match="--map-cell"):
        list(evaluate(DatasetReader(dataset), FieldMapper(), replace(plan, map_cell=0.37)))


def test_variant_maps_equal_maps_built_from_their_inputs_alone(tmp_path):
    """One build from views and aerial, the streetview and aerial maps fused again from its planes: the same
    features, validity and matching features as ``build_map`` given that variant's inputs only."""
    from localize.evaluate import VARIANTS, variant_maps, view_selection
    from snapseg.data.dataset import DatasetReader
    from snapseg.data.tile_inputs import tile_inputs
    from snapseg.model import MapperConfig, NeuralMapper

    data, _, split = tiny_city(tmp_path / "city", tmp_path / "run", segments=1)
    reader = DatasetReader(data)
    seg = reader.segments(split)[0]
    plan = EvalPlan(variants=list(VARIANTS), split=split, map_views=3)
    inputs = tile_inputs(reader, seg.id, seg.tiles[0].id, view_selection(plan), ("streetview", "aerial"))
    mapper = NeuralMapper.fresh(MapperConfig.preset("tiny"), 3).eval()
    maps = variant_maps(mapper, inputs, plan.variants, torch.device("cpu"))
    assert list(maps) == ["multi", "streetview", "aerial"]
    with torch.no_grad():
        for v, need in VARIANTS.items():
            ref = mapper.build_map(
                inputs.tile, inputs.views if "streetview" in need else None, inputs.aerial if "aerial" in need else None
            )
            got = maps[v][0]
            assert torch.equal(got.valid, ref.valid) and set(got.planes) == set(need), v
            torch.testing.assert_close(got.features, ref.features, rtol=0, atol=1e-5, msg=v)
            torch.testing.assert_close(got.matching, ref.matching, rtol=0, atol=1e-5, msg=v)
    assert not torch.equal(maps["streetview"][0].features, maps["multi"][0].features)


def test_closest_view_distance_and_axis_angle():
    q = Pose3.from_matrix(torch.as_tensor(cam_pose(0, 0, 0.0)))
    views = Pose3.from_matrix(torch.as_tensor(np.stack([cam_pose(3, 4, math.pi / 2), cam_pose(10, 0, 0.0)])))
    d, a = closest_view(q, views)
    assert d == pytest.approx(5.0) and a == pytest.approx(90.0)


def test_map_to_map_alignment_recovers_relative_tile_pose():
    mapper = FieldMapper(seed=3)
    tile2 = Tile(11.3, 4.2, 0.3 + math.radians(7), length=9.6, width=6.4, cell=0.2)
    query = map_as_query(
        mapper.build_map(tile2, None, None), stride=2, max_points=300, generator=torch.Generator().manual_seed(0)
    )
    assert query.points.shape == (300, 2)  # 16 x 24 cells at stride 2, capped at 300
    nmap = mapper.build_map(TILE, None, None)
    res = estimate_pose(
        query,
        nmap,
        SolverConfig(num_poses=1000, log_temperature=3.0, xy_range=1.0, deg_range=2.0),
        torch.Generator().manual_seed(0),
    )
    dt, dr = res.pose.error(map_to_map_gt(TILE, tile2))
    assert dt < 0.15 and dr < 0.3


@pytest.mark.parametrize(
    "cfg",
    [
        SolverConfig(num_poses=300, xy_range=0.6, deg_range=1.0),
        SolverConfig(num_poses=300, xy_range=0.6, deg_range=1.0, coarse_to_fine=True, xy_step=0.1, deg_step=0.125),
        SolverConfig(num_poses=300, xy_range=0.6, deg_range=1.0, clip_negative_scores=False),
        SolverConfig(num_poses=300, refine=False),
        SolverConfig("voting", num_rotations=36, xy_range=0.6, deg_range=1.0, mask_invalid_cells=False),
    ],
    ids=["grid", "coarse-to-fine", "no-clip", "no-refine", "voting-unmasked"],
)
def test_align_returns_the_score_of_its_pose_and_refinement_does_not_lower_it(cfg):
    """res.score is E(res.pose), recomputed from its definition (tests/score_ref.py) with the config's clip
    and masking settings; refinement never lowers E of the coarse pose; without refinement pose = coarse."""
    from helpers.synthetic_pairs import synthetic_pair
    from snapseg.geo.geometry import Pose2

    pair = synthetic_pair(
        TILE,
        Pose2.from_xy_angle(1.0, 0.5, 0.7),
        dim=8,
        noise=0.3,
        map_invalid=0.2,
        query_points=query_grid(8.0, 72.0, 0.2),
        generator=torch.Generator().manual_seed(0),
    )
    res = estimate_pose(pair.query, pair.nmap, cfg, torch.Generator().manual_seed(1))
    kw = dict(clip_negative=cfg.clip_negative_scores, mask_invalid_cells=cfg.mask_invalid_cells)
    assert res.score == pytest.approx(reference_score(pair.query, pair.nmap, res.pose, **kw), abs=2e-6)
    coarse = reference_score(pair.query, pair.nmap, res.coarse, **kw)
    assert res.score >= coarse - 2e-6
    if not cfg.refine:
        assert torch.equal(res.pose.angle, res.coarse.angle) and torch.equal(res.pose.t, res.coarse.t)
    dt, dr = res.pose.error(pair.tile_T_q)
    assert dt < 0.5 and dr < 3.0  # an easy pair: the score is of a pose near the truth, not of any pose


class _Spy:
    """Wraps a figure factory: every figure it returns is kept, in call order."""

    def __init__(self, make):
        self.make, self.figures = make, []

    def __call__(self, *args, **kwargs):
        fig = self.make(*args, **kwargs)
        self.figures.append(fig)
        return fig


def test_cli_writes_errors_summaries_and_figures(dataset, tmp_path, monkeypatch):
    import localize.figures as cli
    import snapseg.model

    monkeypatch.setattr(snapseg.model.NeuralMapper, "load", classmethod(lambda cls, path: FieldMapper()))
    recall_spy, map_spy = _Spy(cli.recall_figure), _Spy(cli.map_figure)
    monkeypatch.setattr(cli, "recall_figure", recall_spy)
    monkeypatch.setattr(cli, "map_figure", map_spy)
    out = tmp_path / "loc"
    rc = snapseg_cli(
        "localize",
        dataset,
        tmp_path,
        out,
        "--solver",
        "ransac,voting",
        "--modalities",
        "multi,aerial",
        "--num-poses",
        "500",
        "--num-rotations",
        "72",
        "--refine-range",
        "0.6,5",
        "--log-temperature",
        "3",
        "--figures",
        "1",
    )
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"ransac-multi", "voting-multi", "ransac-aerial", "voting-aerial", "chance"}
    assert summary["chance"]["queries"] == 3 and summary["chance"]["recall"]["1m_2deg"] < 1.0
    one = json.loads((out / "voting-aerial" / "summary.json").read_text())
    assert one == summary["voting-aerial"]
    assert set(one) == {"queries", "seconds_per_query", "recall", "auc", "splits", "slices", "mb_per_tile"}
    assert set(one["splits"]) == {"easy", "medium", "hard"}
    assert sum(s["queries"] for s in one["splits"].values()) == one["queries"] == 3
    assert one["recall"]["1m_2deg"] == 100.0
    rows = list(csv.DictReader((out / "errors.csv").open()))
    assert len(rows) == 12 and {"err_m", "err_deg", "closest_view_m", "gap_days", "platform"} <= set(rows[0])
    # figures: one recall figure per AUC threshold pair, one map (--figures 1), each drawn with its data
    from localize.metrics import AUC_THRESHOLDS, threshold_key

    names = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert names == sorted([f"recall_{threshold_key(m, d)}.png" for m, d in AUC_THRESHOLDS] + ["map_seg0_t0.png"])
    assert len(recall_spy.figures) == len(AUC_THRESHOLDS) and len(map_spy.figures) == 1
    for (m, d), fig in zip(AUC_THRESHOLDS, recall_spy.figures):
        assert len(fig.axes) == 1
        ax = fig.axes[0]
        assert [t.get_text() for t in ax.get_legend().get_texts()] == [
            "ransac-multi",
            "voting-multi",
            "ransac-aerial",
            "voting-aerial",
        ]
        (plot,) = panel_pixels(out / "figures" / f"recall_{threshold_key(m, d)}.png", fig, dpi=120, inset=0.02)
        # every localization here is right, so the 4 curves coincide at 100 %: the last one drawn (C3) covers
        # the others; it must be drawn outside the legend, and every curve's colour shows in the legend
        assert has_colour(plot, tab_colour(3), min_pixels=50)
        legend = legend_pixels(out / "figures" / f"recall_{threshold_key(m, d)}.png", ax)
        assert all(has_colour(legend, tab_colour(i)) for i in range(4))
    fig = map_spy.figures[0]
    assert len(fig.axes) == 1 and len(fig.axes[0].images) == 1
    (panel,) = panel_pixels(out / "figures" / "map_seg0_t0.png", fig, dpi=110, inset=0.1)
    assert colours(panel) > 200  # the PCA-to-RGB map of a smooth random field: many colours
    assert has_colour(panel, (255, 0, 0)) and has_colour(panel, (0, 255, 0))  # predicted (red), GT (lime) marks


def test_cli_uses_the_runs_clip_setting_and_trained_temperature(dataset, tmp_path, monkeypatch, capsys):
    """A run folder with clip_negative_scores=false and a trained log temperature (pretrain.json +
    objective.json, as `snapseg pretrain` writes them): localize uses both without flags; the random-init
    control uses the run's initial temperature; --log-temperature overrides the trained one."""
    import localize.evaluate as loc
    import snapseg.model
    from pretrain.config import PretrainConfig
    from snapseg.app.cli import main

    run = tmp_path / "run"
    run.mkdir()
    cfg = PretrainConfig.preset("tiny", clip_negative_scores=False, init_log_temperature=1.25)
    (run / "pretrain.json").write_text(cfg.to_json())
    (run / "objective.json").write_text(json.dumps({"log_temperature": 3.5, "clip_negative_scores": False}))
    monkeypatch.setattr(snapseg.model.NeuralMapper, "load", classmethod(lambda cls, path: FieldMapper()))
    monkeypatch.setattr(
        snapseg.model.NeuralMapper,
        "fresh",
        classmethod(lambda cls, config, seed, backbone_weights=True: FieldMapper(seed=9)),
    )
    seen: list[tuple[str, float, bool]] = []
    real_estimate = loc.estimate_pose

    def spy(query, nmap, config, generator=None):
        seen.append((config.solver, config.log_temperature, config.clip_negative_scores))
        res = real_estimate(query, nmap, config, generator)
        # and the score it reports is E of its pose under that setting
        ref = reference_score(query, nmap, res.pose, clip_negative=config.clip_negative_scores)
        assert res.score == pytest.approx(ref, abs=2e-6)
        return res

    monkeypatch.setattr(loc, "estimate_pose", spy)
    base = [
        "localize",
        "--data",
        str(dataset),
        "--mapper",
        str(run),
        "--solver",
        "ransac",
        "--modalities",
        "multi",
        "--num-poses",
        "200",
        "--refine-range",
        "0.4,2",
        "--figures",
        "0",
        "--chance-draws",
        "0",
    ]
    assert main([*base, "--out", str(tmp_path / "a"), "--random-control"]) == 0
    assert "sampling log temperature 3.500" in capsys.readouterr().err
    # 3 queries with the trained mapper, then 3 with the random-init control
    assert seen == [("ransac", 3.5, False)] * 3 + [("ransac", 1.25, False)] * 3
    seen.clear()
    assert main([*base, "--out", str(tmp_path / "b"), "--log-temperature", "2.75"]) == 0
    assert seen == [("ransac", 2.75, False)] * 3
    # without the run's files: the paper's defaults
    (run / "pretrain.json").unlink()
    (run / "objective.json").unlink()
    seen.clear()
    assert main([*base, "--out", str(tmp_path / "c")]) == 0
    assert seen == [("ransac", 2.0, True)] * 3


def test_chance_row_is_the_expected_recall_of_uniform_poses():
    """GT at the centre of a 10 x 10 m tile: P(error < 1 m and < 36 deg) = (pi 1^2 / 100) * (72 / 360)."""
    from localize.metrics import recall
    from localize.records import QueryRecord, chance_errors

    rec = QueryRecord(
        query="q",
        segment="s",
        tile="t",
        solver="ransac",
        modality="multi",
        err_m=0.0,
        err_deg=0.0,
        closest_view_m=3.0,
        closest_view_deg=10.0,
        platform="car",
        gap_days=0.0,
        score=0.0,
        seconds=0.1,
        map_seconds=0.1,
        pred_x=0.0,
        pred_y=0.0,
        pred_yaw_deg=0.0,
        gt_x=0.0,
        gt_y=0.0,
        gt_yaw_deg=20.0,
    )
    tiles = {("s", "t"): Tile(0.0, 0.0, 0.4, length=10.0, width=10.0, cell=0.5)}
    c = chance_errors([rec, rec], tiles, draws=400_000, seed=1)  # one distinct query
    assert len(c["err_m"]) == 400_000 and bool((c["closest_view_m"] == 3.0).all())
    assert recall(c["err_m"], c["err_deg"], 1.0, 36.0) == pytest.approx(100 * math.pi / 100 * 0.2, rel=0.05)
    assert float(c["err_deg"].max()) <= 180.0
    # each mapper's rows have their own summary key
    from dataclasses import replace

    names = [replace(rec, mapper=m).name for m in ("trained", "random", "imagenet")]
    assert names == ["ransac-multi", "random-ransac-multi", "imagenet-ransac-multi"]
    assert replace(rec, mapper="imagenet", sequence=3).name == "imagenet-ransac-multi-seq3"


def test_cli_rejects_unknown_solver(dataset, tmp_path, capsys):

    rc = snapseg_cli("localize", dataset, tmp_path, tmp_path / "o", "--solver", "magic")
    err = capsys.readouterr().err
    assert rc == 2 and "solvers: unknown value(s) ['magic']" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_real_mapper_on_tiny_synthetic_city(tmp_path_factory):
    """End to end with an untrained NeuralMapper (tiny preset) on the synthetic city: bookkeeping only."""
    data, run, split = tiny_city(tmp_path_factory.mktemp("city"), tmp_path_factory.mktemp("run"))
    out = run / "loc"
    rc = snapseg_cli(
        "localize",
        data,
        run,
        out,
        "--split",
        split,
        "--solver",
        "ransac,voting",
        "--num-poses",
        "200",
        "--num-rotations",
        "36",
        "--coarse-to-fine",
        "--max-queries",
        "2",
        "--figures",
        "1",
        "--random-control",
    )
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    variants = ("multi", "streetview", "aerial")
    assert set(summary) == (
        {f"{s}-{v}" for s in ("ransac", "voting") for v in variants} | {"random-ransac-multi", "chance"}
    )
    for k, s in summary.items():
        assert s["queries"] == 2 and (k == "chance" or s["seconds_per_query"] > 0)
    rows = list(csv.DictReader((out / "errors.csv").open()))
    assert all(math.isfinite(float(r["err_m"])) and 0 <= float(r["err_deg"]) <= 180 for r in rows)


def test_controls_are_the_random_init_and_the_pretraining_start():
    """--random-control: every weight fresh from --seed; --imagenet-control: the mapper as pretraining started it
    (the run's seed, the backbone weights loaded); no imagenet row for a mapper whose backbones had no weights."""
    from localize.config import LocalizeConfig
    from localize.run import RunSettings, controls
    from pretrain.config import PretrainConfig
    from snapseg.model import MapperConfig, NeuralMapper

    cfg = MapperConfig.preset("tiny", backbone="efficientnet_lite0", backbone_weights="imagenet")
    run = RunSettings(PretrainConfig.preset("tiny", seed=5, mapper=cfg), 2.0, "test")
    opts = LocalizeConfig(random_control=True, imagenet_control=True, seed=1)
    made = dict(controls(NeuralMapper(cfg, backbone_weights=False), run, opts))
    assert list(made) == ["random", "imagenet"]
    for name, expected in (
        ("random", NeuralMapper.fresh(cfg, 1, backbone_weights=False)),
        ("imagenet", NeuralMapper.fresh(cfg, 5)),
    ):
        got = made[name].state_dict()
        assert all(torch.equal(v, got[k]) for k, v in expected.state_dict().items()), name
    bare = MapperConfig.preset("tiny")
    assert [n for n, _ in controls(NeuralMapper(bare), run, opts)] == ["random"]
