"""Pretraining: config, map/query examples, GT poses, objective pieces, schedule, resume checks (fast)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from helpers.pretrain_scene import write_dataset
from pretrain.config import PretrainConfig
from pretrain.datamodule import MapDataModule, MapDataset, photometric_jitter
from pretrain.module import lr_factor
from pretrain.objective import PoseObjective, point_loss, pose_metrics
from snapseg.geo.geometry import Pose2
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError
from snapseg.model import NeuralMap, NeuralMapper, QueryBEV
from snapseg.model.pose_search import info_nce, sample_correspondences, score_poses, similarity_maps


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("pt") / "ds")


def test_config_presets_round_trip():
    for name in ("tiny", "cpu", "paper"):
        cfg = PretrainConfig.preset(name)
        assert PretrainConfig.from_dict(cfg.to_dict()) == cfg
        assert PretrainConfig.from_dict(__import__("json").loads(cfg.to_json())) == cfg
    paper = PretrainConfig.preset("paper")
    assert (paper.num_poses, paper.retries, paper.init_log_temperature, paper.lr) == (10_000, 8, 2.0, 5e-5)
    # the paper preset keeps the paper's objective: every departure is off
    assert (
        paper.point_loss_weight,
        paper.exclude_near_gt,
        paper.curriculum_radius,
        paper.queries_per_map,
        paper.view_queries,
        paper.train_cell,
        paper.off_map,
        paper.lr_schedule,
        paper.warmup_steps,
        paper.clip_negative_scores,
    ) == (0.0, None, None, 1, 0, None, "border", "half-cosine", 0, True)
    with pytest.raises(InputError):
        PretrainConfig.from_dict({"nope": 1})
    with pytest.raises(InputError, match="lr_schedule"):
        PretrainConfig.from_dict({"lr_schedule": "step"})


def test_lr_schedules():
    # paper: constant for the first half, then cosine to 0
    assert lr_factor(0, 100) == 1.0 and lr_factor(49, 100) == 1.0
    assert lr_factor(75, 100) == pytest.approx(0.5)
    assert lr_factor(100, 100) == pytest.approx(0.0, abs=1e-12)
    # warm-up then cosine over the rest of the run
    assert [lr_factor(s, 110, "cosine", warmup=10) for s in (0, 4, 9)] == [0.1, 0.5, 1.0]
    assert lr_factor(10, 110, "cosine", warmup=10) == pytest.approx(1.0)
    assert lr_factor(60, 110, "cosine", warmup=10) == pytest.approx(0.5)
    assert lr_factor(110, 110, "cosine", warmup=10) == pytest.approx(0.0, abs=1e-12)


def test_gt_pose_maps_the_camera_and_its_heading_into_the_tile(dataset):
    cfg = PretrainConfig.preset("tiny")
    ex = MapDataset(dataset, "train", cfg, train=False)[0]
    for q in ex.queries:
        T = q.tile_T_q
        cam = q.view.world_T_cam.to(torch.float64)[0]
        expect = ex.tile.world_to_tile(cam.t[:2].numpy())
        torch.testing.assert_close(T.t.double(), torch.as_tensor(expect), atol=1e-5, rtol=0)
        # the query's +y (optical axis on the ground) points along the camera heading in the tile frame
        fwd = cam.R[:2, 2] / cam.R[:2, 2].norm()
        heading_tile = math.atan2(float(fwd[1]), float(fwd[0])) - ex.tile.yaw
        assert abs(math.remainder(float(T.angle) + math.pi / 2 - heading_tile, 2 * math.pi)) < 1e-5


def test_maps_group_their_tile_queries(dataset):
    """4 queries per segment and 2 per map: 2 maps per train segment; every query appears exactly once."""
    cfg = PretrainConfig.preset("tiny", map_views=3, query_z_jitter=2.0, queries_per_map=2)
    train = MapDataset(dataset, "train", cfg, train=True)
    val = MapDataset(dataset, "val", cfg, train=False)
    assert (len(train), len(val), train.num_queries, val.num_queries) == (4, 2, 8, 4)
    ids = [q.id for i in range(len(train)) for q in train[i].queries]
    assert sorted(ids) == sorted(f"{s}-q{k}" for s in ("s0", "s1") for k in range(4))
    assert {train[i].map_id for i in range(len(train))} == {"s0/t0", "s1/t0"}
    zs = [q.z_offset for i in range(len(train)) for _ in range(4) for q in train[i].queries]
    assert all(-2 <= z <= 2 for z in zs) and len(set(zs)) > 1
    assert all(len(train[0].views) == 3 for _ in range(3))
    assert all(q.z_offset == 0.0 for q in val[0].queries)
    a, b = val[1], val[1]
    assert torch.equal(a.views.images, b.views.images)  # deterministic at validation
    dm = MapDataModule(dataset, PretrainConfig.preset("tiny", val_examples=1, train_eval_examples=2))
    dm.setup()
    assert [len(v) for v in dm.val_sets] == [1, 2] and dm.has_val


def test_view_queries_are_held_out_map_views_and_train_cell_coarsens_the_map(dataset):
    cfg = PretrainConfig.preset("tiny", map_views=4, view_queries=2, queries_per_map=4, train_cell=1.0)
    ds = MapDataset(dataset, "train", cfg, train=True)
    for _ in range(3):
        ex = ds[0]
        held = [q for q in ex.queries if q.source == "map_view"]
        assert len(held) == 2 and len(ex.queries) == 6
        map_xy = ex.views.world_T_cam.t[:, :2]
        for q in held:  # a held-out view is none of the map's views
            assert (map_xy - q.view.world_T_cam.t[0, :2]).norm(dim=-1).min() > 1e-3
        assert ex.tile.cell == 1.0 and ex.tile.shape == (8, 16)
    # validation: no held-out views, no jitter
    val = MapDataset(dataset, "val", cfg, train=False)
    assert all(q.source == "query" for q in val[0].queries)


def test_photometric_jitter_changes_appearance_within_range():
    torch.manual_seed(0)
    x = torch.rand(4, 3, 8, 8)
    assert photometric_jitter(x, 0.0) is x
    y = photometric_jitter(x, 0.3)
    assert y.shape == x.shape and float(y.min()) >= 0 and float(y.max()) <= 1
    assert not torch.allclose(x, y)
    # one draw per image: a constant image stays constant
    c = photometric_jitter(torch.full((2, 3, 4, 4), 0.5), 0.3)
    assert torch.allclose(c, c[:, :, :1, :1].expand_as(c))


def test_pose_metrics_thresholds():
    gt = Pose2(torch.tensor(0.0), torch.tensor([0.0, 0.0]))
    pred = Pose2(torch.tensor(math.radians(3.0)), torch.tensor([1.5, 0.0]))
    samples = Pose2(
        torch.tensor([0.0, math.radians(8.0), 1.0, 0.0]),
        torch.tensor([[0.5, 0.0], [3.0, 0.0], [0.0, 0.0], [10.0, 0.0]]),
    )
    m = pose_metrics(pred, samples, gt)
    assert (float(m["recall_1m_2deg"]), float(m["recall_2m_5deg"]), float(m["recall_5m_10deg"])) == (0, 1, 1)
    assert float(m["samples_near_1m_2deg"]) == 0.25
    assert float(m["samples_near_5m_10deg"]) == 0.5
    assert float(m["err_t"]) == pytest.approx(1.5) and float(m["err_r"]) == pytest.approx(3.0, abs=1e-4)


TILE = Tile(0.0, 0.0, 0.0, length=2.0, width=1.0, cell=0.5)  # 2 x 4 cells


def test_point_loss_is_the_nll_at_the_gt_cells():
    """Query points that the GT pose puts exactly on cell centres read -log softmax at those cells;
    points the GT puts off the map and invalid points are left out of the mean."""
    torch.manual_seed(0)
    sim = torch.randn(4, 2, 4)
    gt = Pose2.from_xy_angle(0.25, -0.25, 0.0)  # query (0, 0) -> tile (0.25, -0.25): cell (row 0, col 2)
    q = torch.tensor([[0.0, 0.0], [-0.5, 0.5], [5.0, 0.0], [0.5, 0.0]])  # -> (0,2), (1,1), off map, (0,3)
    valid = torch.tensor([True, True, True, False])
    logp = torch.log_softmax(sim.reshape(4, -1), 1).reshape(4, 2, 4)
    expected = -(logp[0, 0, 2] + logp[1, 1, 1]) / 2
    assert point_loss(sim, q, valid, gt, TILE) == pytest.approx(float(expected), abs=1e-5)
    # with unobserved cells: the softmax runs over the observed ones, points touching unobserved cells drop out
    observed = torch.ones(2, 4, dtype=torch.bool)
    observed[1, 1] = False  # the GT cell of point 1
    masked = sim.masked_fill(~observed, -math.inf)
    logp = torch.log_softmax(masked.reshape(4, -1), 1).reshape(4, 2, 4)
    assert point_loss(sim, q, valid, gt, TILE, observed) == pytest.approx(float(-logp[0, 0, 2]), abs=1e-5)


def test_unobserved_cells_never_win_the_sampler_and_read_the_mean_in_the_score():
    """The official code gives unobserved cells similarity 0, which beats every learnt negative similarity
    when scores are not clipped. Here they are never sampled, and in E they read each point's mean over
    the observed cells: a pose gains nothing by moving points onto them."""
    g = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(5, 8, generator=g), dim=-1)
    m = torch.nn.functional.normalize(torch.randn(8, 2, 4, generator=g), dim=0)
    m = -q[0].reshape(8, 1, 1).expand(8, 2, 4) * 0.5 + 0.1 * m  # every observed similarity of point 0 < 0
    observed = torch.tensor([[True, True, False, True], [False, True, True, True]])
    m = torch.nn.functional.normalize(m, dim=0) * observed
    raw = torch.einsum("nc,chw->nhw", q, m)
    sim = similarity_maps(q, m, clip_negative=False, map_valid=observed)
    mean = (raw * observed).sum((1, 2)) / observed.sum()
    torch.testing.assert_close(sim[:, ~observed], mean[:, None].expand(5, 2))
    torch.testing.assert_close(sim[:, observed], raw[:, observed])
    assert float(raw[0, observed].max()) < 0 and float(sim[0, 0, 2]) < 0  # not the official 0
    # a point on an unobserved cell scores below the best observed cell of its own map
    assert bool((sim[:, ~observed].amax(1) < sim[:, observed].amax(1)).all())
    # the sampler, fed logits with unobserved cells at -inf, never draws them
    logits = (sim * 5).masked_fill(~observed, -math.inf)
    n, cell = sample_correspondences(logits, torch.ones(5, dtype=torch.bool), 4000, g)
    assert bool(observed.reshape(-1)[cell].all())
    # a pose putting the (single) query point on an unobserved cell scores its mean, one on the best cell more
    p = torch.zeros(1, 2)
    on_hole = Pose2.from_xy_angle(0.25, -0.25, 0.0)  # cell (0, 2), unobserved
    best = int(sim[3].reshape(-1).argmax())
    r, c = divmod(best, 4)
    on_best = Pose2.from_xy_angle(-1.0 + 0.25 + 0.5 * c, -0.5 + 0.25 + 0.5 * r, 0.0)
    s_hole = score_poses(sim[3:4], p, torch.tensor([True]), on_hole, TILE)
    s_best = score_poses(sim[3:4], p, torch.tensor([True]), on_best, TILE)
    assert float(s_hole) == pytest.approx(float(mean[3]), abs=1e-6) and float(s_best) > float(s_hole)


def test_off_map_points_read_the_given_value_instead_of_the_border():
    sim = torch.arange(8.0).reshape(1, 2, 4)
    p = torch.zeros(1, 2)
    far = Pose2.from_xy_angle(5.0, 0.0, 0.0)  # off the map, beyond the last column
    valid = torch.tensor([True])
    assert float(score_poses(sim, p, valid, far, TILE)) == pytest.approx(5.0)  # border: between rows of col 3
    assert float(score_poses(sim, p, valid, far, TILE, off_map=torch.tensor([-2.0]))) == pytest.approx(-2.0)
    inside = Pose2.from_xy_angle(-0.75, -0.25, 0.0)  # cell (0, 0) centre
    assert float(score_poses(sim, p, valid, inside, TILE, off_map=torch.tensor([-2.0]))) == pytest.approx(0.0)


def _toy_mapper():
    torch.manual_seed(0)
    return NeuralMapper(PretrainConfig.preset("tiny").mapper)


def test_multi_query_loss_is_the_mean_of_single_query_losses(dataset):
    """One map scored against all of its queries gives the mean of the losses of the same queries scored one
    at a time (the RANSAC draws continue from the same generator)."""
    cfg = PretrainConfig.preset("tiny", queries_per_map=4, num_poses=64, point_loss_weight=0.5)
    ex = MapDataset(dataset, "val", cfg, train=False)[0]
    assert len(ex.queries) == 4
    mapper, objective = _toy_mapper().eval(), PoseObjective(cfg)
    with torch.no_grad():
        multi, metrics = objective(mapper, ex, train=False, generator=torch.Generator().manual_seed(3))
        g = torch.Generator().manual_seed(3)
        singles = [objective(mapper, replace(ex, queries=[q]), train=False, generator=g)[0] for q in ex.queries]
    assert float(multi) == pytest.approx(float(torch.stack(singles).mean()), rel=1e-5)
    assert float(metrics["loss"]) == pytest.approx(float(multi), rel=1e-5)  # all four are real queries


def _pair(n: int = 40, seed: int = 0):
    """A random query BEV and neural map on a 4 x 2 m tile at 0.25 m, with the GT pose."""
    g = torch.Generator().manual_seed(seed)
    tile = Tile(0.0, 0.0, 0.0, length=4.0, width=2.0, cell=0.25)
    rows, cols = tile.shape
    pts = torch.rand(n, 2, generator=g) * torch.tensor([2.0, 1.0]) - torch.tensor([1.0, 0.5])
    gt = Pose2.from_xy_angle(0.3, -0.2, 0.4)
    m = torch.nn.functional.normalize(torch.randn(8, rows, cols, generator=g), dim=0)
    q = torch.nn.functional.normalize(torch.randn(n, 8, generator=g), dim=-1)
    valid = torch.ones(rows, cols, dtype=torch.bool)
    return QueryBEV(pts, q, torch.ones(n, dtype=torch.bool), q), NeuralMap(m, valid, m, tile), gt


def test_curriculum_draws_correspondences_near_the_gt_then_widens(monkeypatch):
    cfg = PretrainConfig.preset("tiny", curriculum_radius=0.5, curriculum_steps=100, num_poses=50)
    obj = PoseObjective(cfg)
    qb, nm, gt = _pair()
    assert obj.curriculum_radius(0, nm.tile) == 0.5
    assert obj.curriculum_radius(50, nm.tile) == pytest.approx(0.5 + (math.hypot(4, 2) - 0.5) / 2)
    assert obj.curriculum_radius(100, nm.tile) is None
    seen = {}

    def spy(logits, *args, **kw):
        seen["logits"] = logits
        return Pose2(torch.zeros(kw.get("num_poses", 50)), torch.zeros(50, 2))

    import pretrain.objective as objective_module

    monkeypatch.setattr(objective_module, "sample_poses_ransac", lambda logits, *a: spy(logits))
    obj.query_loss(nm, qb, gt, train=True, step=0)
    allowed = torch.isfinite(seen["logits"])
    centres = torch.as_tensor(nm.tile.cell_centers("tile", dtype="float32"))
    dist = (centres[None] - gt.transform(qb.points)[:, None, None]).norm(dim=-1)
    assert bool((dist[allowed] <= 0.5 + 1e-5).all()) and bool(allowed.any())
    obj.query_loss(nm, qb, gt, train=False, step=0)  # never at validation
    assert bool(torch.isfinite(seen["logits"]).all())


def test_negatives_near_the_gt_are_left_out_of_the_infonce(monkeypatch):
    cfg = PretrainConfig.preset("tiny", exclude_near_gt=(0.5, 1.0), num_poses=4, point_loss_weight=0.0)
    qb, nm, gt = _pair()
    near = Pose2(gt.angle + math.radians(0.5), gt.t + torch.tensor([0.2, 0.0]))
    far = Pose2(gt.angle + 1.0, gt.t + torch.tensor([1.0, 0.0]))
    samples = Pose2(
        torch.stack([near.angle, far.angle, far.angle, near.angle]), torch.stack([near.t, far.t, far.t + 0.3, near.t])
    )
    import pretrain.objective as objective_module

    monkeypatch.setattr(objective_module, "sample_poses_ransac", lambda *a, **k: samples)
    obj = PoseObjective(cfg)
    loss, metrics = obj.query_loss(nm, qb, gt, train=True)
    sim = similarity_maps(qb.matching, nm.matching, cfg.clip_negative_scores, nm.valid) * math.exp(2.0)
    cands = Pose2(torch.cat([gt.angle[None], samples.angle]), torch.cat([gt.t[None], samples.t]))
    scores = score_poses(sim, qb.points, qb.valid, cands, nm.tile)
    assert float(loss.detach()) == pytest.approx(float(info_nce(scores[[0, 2, 3]]).detach()), rel=1e-5)
    assert float(metrics["loss_chance"]) == pytest.approx(math.log(3))
    # the prediction still considers every sample, the excluded ones included
    best = samples[int(scores[1:].argmax())]
    assert float(metrics["err_t"]) == pytest.approx(float(best.error(gt)[0]), abs=1e-5)


def test_fresh_mapper_is_seeded_and_leaves_the_global_rng_alone():
    cfg = PretrainConfig.preset("tiny").mapper
    torch.manual_seed(123)
    state = torch.random.get_rng_state()
    a, b, c = NeuralMapper.fresh(cfg, 7), NeuralMapper.fresh(cfg, 7), NeuralMapper.fresh(cfg, 8)
    assert torch.equal(torch.random.get_rng_state(), state)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(not torch.equal(sa[k], sc[k]) for k in sa if sa[k].dtype.is_floating_point and sa[k].numel() > 1)
    assert a.config == cfg


def test_a_time_budget_drives_the_schedule_when_it_runs_out_first():
    from pretrain.module import PretrainModule

    cfg = PretrainConfig.preset("tiny", max_steps=1000, lr_schedule="cosine", warmup_steps=0)
    module = PretrainModule(cfg, time_budget_s=100.0)
    module._elapsed_before = 50.0  # half the time budget spent, 1% of the steps
    assert module.progress(10) == pytest.approx(0.5, abs=1e-3)
    assert lr_factor(10, 1000, "cosine", 0, module.progress(10)) == pytest.approx(0.5, abs=1e-2)
    assert PretrainModule(cfg).progress(10) == pytest.approx(0.01)
    module._elapsed_before = 500.0
    assert module.progress(10) == 1.0 and lr_factor(10, 1000, "cosine", 0, 1.0) == pytest.approx(0.0, abs=1e-12)
