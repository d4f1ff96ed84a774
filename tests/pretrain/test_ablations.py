"""Ablations of the ground-level encoder (MapperConfig): the defaults reproduce the map of before the options
existed, every variant builds maps and queries of the usual shapes, and each one does what it says (and is not a
no-op). tests/data/ablation_default_map.npz was written by the code before the options were added (tiny preset,
streetview only, NeuralMapper.fresh(seed 0), the scene and query of _scene_and_query)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers.model_scene import aerial_for, look_pose, make_views, scene
from snapseg.model import MapperConfig, NeuralMapper
from snapseg.model.config import ABLATIONS

FIXTURE = Path(__file__).parents[1] / "data" / "ablation_default_map.npz"
VARIANTS = [k for k in ABLATIONS if k != "snap"]
DEFAULTS = dict(fixed_plane_below=None, monocular_prior="occupancy", fusion_variance=True, column_pooling="max")


def _scene_and_query():
    tile, views = scene(0)
    c = tile.tile_to_world(np.array([1.0, -4.0]))
    qv = make_views([look_pose([c[0], c[1], 1.5], 0.3 + math.pi / 2 + 0.1, pitch=0.15)], seed=5)
    return tile, views, qv


def _cfg(**over) -> MapperConfig:
    return MapperConfig.preset("tiny", modalities=["streetview"], **over)


@torch.no_grad()
def _maps(mapper: NeuralMapper):
    tile, views, qv = _scene_and_query()
    return mapper.eval().build_map(tile, views, None), mapper.build_query(qv)


def _transplant(src: NeuralMapper, cfg: MapperConfig) -> NeuralMapper:
    """A mapper of ``cfg`` with ``src``'s weights wherever they mean the same: everything but the fusion MLP's
    first layer, whose input columns [mean (C), variance (C), max score (1)] are kept where cfg has them; the
    ray MLP (if any) keeps its fresh weights."""
    dst = NeuralMapper.fresh(cfg, 1)
    c = cfg.feature_dim
    state = dst.state_dict()
    for k, v in src.state_dict().items():
        if k == "lifter.mlp.0.weight":
            cols = list(range(c))
            if cfg.fusion_variance:
                cols += list(range(c, 2 * c))
            if cfg.monocular_prior == "occupancy":
                cols.append(2 * c)
            v = v[:, cols]
        assert state[k].shape == v.shape, k
        state[k] = v.clone()
    dst.load_state_dict(state)
    return dst


# --- defaults --------------------------------------------------------------------------------------------------
def test_defaults_reproduce_the_map_of_before_the_options():
    ref = np.load(FIXTURE)
    nm, q = _maps(NeuralMapper.fresh(_cfg(), 0))
    # bit-for-bit on the machine that wrote the fixture; the tolerance allows for another BLAS build or CPU (a
    # different float32 summation order: up to 1.3e-6 seen), far below what any change of the model moves
    for got, key in ((nm.features, "features"), (nm.matching, "matching"), (q.features, "query_features")):
        np.testing.assert_allclose(got.numpy(), ref[key], rtol=0, atol=1e-5, err_msg=key)
    assert np.array_equal(nm.valid.numpy(), ref["valid"]) and np.array_equal(q.valid.numpy(), ref["query_valid"])


def test_explicit_defaults_equal_omitted_options_bit_for_bit():
    a, qa = _maps(NeuralMapper.fresh(_cfg(), 0))
    b, qb = _maps(NeuralMapper.fresh(_cfg(**DEFAULTS, **ABLATIONS["snap"]), 0))
    assert torch.equal(a.features, b.features) and torch.equal(a.valid, b.valid) and torch.equal(a.matching, b.matching)
    assert torch.equal(qa.features, qb.features) and torch.equal(qa.valid, qb.valid)
    assert MapperConfig.preset("paper").to_dict() | DEFAULTS == MapperConfig.preset("paper").to_dict()


def test_default_state_dict_is_unchanged():
    """Runs saved before the options load: same parameter names and shapes."""
    names = {k: tuple(v.shape) for k, v in NeuralMapper(_cfg()).state_dict().items()}
    c = _cfg().feature_dim
    assert names["lifter.mlp.0.weight"] == (_cfg().fusion_hidden, 2 * c + 1)
    assert not any(k.startswith("lifter.ray_mlp") for k in names)


# --- every variant ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", VARIANTS)
def test_every_variant_builds_maps_and_queries_of_the_usual_shape(name):
    cfg = MapperConfig.preset("tiny", **ABLATIONS[name])
    base = MapperConfig.preset("tiny")
    tile, views, qv = _scene_and_query()
    with torch.no_grad():
        got = NeuralMapper.fresh(cfg, 0).eval()
        want = NeuralMapper.fresh(base, 0).eval()
        for aerial in (None, aerial_for(tile)):
            a, b = got.build_map(tile, views, aerial), want.build_map(tile, views, aerial)
            assert a.features.shape == b.features.shape == (cfg.feature_dim, *tile.shape)
            assert a.valid.shape == b.valid.shape == tile.shape and a.valid.dtype == torch.bool
            assert a.matching.shape == b.matching.shape and torch.isfinite(a.features).all()
            assert a.valid.any()
        qa, qb = got.build_query(qv), want.build_query(qv)
        assert qa.features.shape == qb.features.shape and qa.valid.shape == qb.valid.shape
        assert torch.equal(qa.points, qb.points) and qa.valid.any()


@pytest.mark.parametrize("name", VARIANTS)
def test_every_variant_changes_the_map_with_the_same_weights(name):
    snap = NeuralMapper.fresh(_cfg(), 0)
    variant = _transplant(snap, _cfg(**ABLATIONS[name]))
    a, qa = _maps(snap)
    b, qb = _maps(variant)
    assert (a.features - b.features).abs().max() > 1e-3
    assert (qa.features - qb.features).abs().max() > 1e-3


@pytest.mark.parametrize("name", VARIANTS)
def test_every_variant_trains(name):
    """Gradients reach the fusion MLP (and the ray MLP) from a map built at train time."""
    m = NeuralMapper.fresh(_cfg(**ABLATIONS[name]), 0).train()
    tile, views, _ = _scene_and_query()
    m.build_map(tile, views, None, train=True).features.square().sum().backward()
    for p in m.lifter.parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


@pytest.mark.parametrize("name", VARIANTS)
def test_variant_configs_round_trip_through_json(tmp_path, name):
    m = NeuralMapper.fresh(_cfg(**ABLATIONS[name]), 0)
    m.save(tmp_path)
    back = NeuralMapper.load(tmp_path)
    assert back.config == m.config
    a, _ = _maps(m)
    b, _ = _maps(back)
    assert torch.equal(a.features, b.features)


# --- what each variant does ------------------------------------------------------------------------------------
def test_fixed_plane_lifts_one_plane_under_the_camera_and_ignores_the_jitter():
    m = NeuralMapper(_cfg(fixed_plane_below=2.5))
    assert m.config.lifted_planes == 1
    assert torch.allclose(m._planes(torch.tensor(1.7)), torch.tensor([-0.8]))
    assert torch.equal(m._planes(0.0, z_offset=1.3), torch.tensor([-2.5]))
    # the same as a one-plane column centred at the same height, with the same weights
    snap = NeuralMapper.fresh(_cfg(), 0)
    plane = _transplant(snap, _cfg(fixed_plane_below=2.5))
    column = _transplant(snap, _cfg(height_planes=1, z_height=1.0, z_below=3.0))
    (a, qa), (b, qb) = _maps(plane), _maps(column)
    torch.testing.assert_close(a.features, b.features, rtol=0, atol=1e-5)
    torch.testing.assert_close(qa.features, qb.features, rtol=0, atol=1e-5)


def _lift(mapper: NeuralMapper, z: torch.Tensor, scores_seed: int | None = None):
    """The lifter on the scene's tile cells at heights ``z`` (tile frame); optionally with random depth scores."""
    tile, views, _ = _scene_and_query()
    with torch.no_grad():
        feats, scores, cams = mapper.encode_views(views)
        if scores_seed is not None:
            scores = torch.randn(scores.shape, generator=torch.Generator().manual_seed(scores_seed))
        F_T_cam = (tile.world_T_tile(torch.float64).to_pose3().inverse() @ views.world_T_cam.to(torch.float64)).to(
            torch.float32
        )
        xy = torch.as_tensor(tile.cell_centers("tile", dtype="float32")).reshape(-1, 2)
        return mapper.lifter(xy, z, feats, scores, cams, F_T_cam)


def test_mean_pooling_is_the_mean_of_the_valid_planes():
    m = NeuralMapper.fresh(_cfg(column_pooling="mean", height_planes=6), 0).eval()
    z = torch.linspace(-3.0, 6.0, 6)
    got, valid = _lift(m, z)
    per_plane = [_lift(m, z[i : i + 1]) for i in range(len(z))]  # one point per column: max = mean = the point
    f = torch.stack([p[0] for p in per_plane])  # (K, M, C)
    v = torch.stack([p[1] for p in per_plane])  # (K, M)
    assert (v.sum(0) < len(z)).any(), "the test needs columns with invalid points"
    want = (f * v[..., None]).sum(0) / v.sum(0).clamp_min(1)[:, None]
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
    assert torch.equal(valid, v.any(0))


def test_without_occupancy_the_depth_scores_are_ignored():
    z = torch.linspace(-3.0, 6.0, 4)
    for prior in ("none", "ray_mlp"):
        m = NeuralMapper.fresh(_cfg(monocular_prior=prior), 0).eval()
        assert torch.equal(_lift(m, z, scores_seed=1)[0], _lift(m, z, scores_seed=2)[0])
    m = NeuralMapper.fresh(_cfg(), 0).eval()
    assert (_lift(m, z, scores_seed=1)[0] - _lift(m, z, scores_seed=2)[0]).abs().max() > 1e-3


def test_ray_mlp_with_a_zero_output_layer_is_the_uniform_fusion():
    snap = NeuralMapper.fresh(_cfg(), 0)
    ray = _transplant(snap, _cfg(monocular_prior="ray_mlp"))
    with torch.no_grad():
        ray.lifter.ray_mlp[2].weight.zero_()
        ray.lifter.ray_mlp[2].bias.zero_()
    none = _transplant(snap, _cfg(monocular_prior="none"))
    (a, qa), (b, qb) = _maps(ray), _maps(none)
    assert torch.equal(a.features, b.features) and torch.equal(qa.features, qb.features)


def test_no_variance_drops_the_variance_inputs():
    for over, n_in in (
        ({"fusion_variance": False}, 16 + 1),
        (ABLATIONS["no_variance"], 16),
        (ABLATIONS["no_occupancy"], 32),
        ({}, 33),
    ):
        assert NeuralMapper(_cfg(**over)).lifter.mlp[0].in_features == n_in


@pytest.mark.parametrize(
    "bad",
    [
        dict(column_pooling="median"),
        dict(monocular_prior="lidar"),
        dict(column_pooling="depth", monocular_prior="none"),
        dict(fixed_plane_below=float("nan")),
    ],
)
def test_bad_ablation_options_are_refused(bad):
    with pytest.raises(ValueError):
        _cfg(**bad)


def test_ablations_are_mapper_config_overrides():
    base = MapperConfig.preset("cpu")
    for name, over in ABLATIONS.items():
        cfg = replace(base, **over)
        assert MapperConfig.from_dict(cfg.to_dict()) == cfg, name
    assert ABLATIONS["fixed_plane"]["fixed_plane_below"] == 2.5  # the paper's plane, 2.5 m below the camera


def test_training_on_a_map_without_observed_cells_is_a_zero_loss():
    """Found by the ablation bench on the tiny city: a train-time map that no view sees (every cell invalid)
    used to crash RANSAC sampling; it is now a zero loss that keeps the graph, like an empty query."""
    from pretrain.config import PretrainConfig
    from pretrain.objective import PoseObjective
    from snapseg.geo.geometry import Pose2
    from snapseg.model import NeuralMap, QueryBEV

    cfg = PretrainConfig.preset("tiny")
    tile, _, _ = _scene_and_query()
    m = torch.randn(8, *tile.shape, requires_grad=True)
    nm = NeuralMap(m, torch.zeros(tile.shape, dtype=torch.bool), m, tile)
    qb = QueryBEV(
        torch.randn(5, 2),
        torch.randn(5, 16),
        torch.ones(5, dtype=torch.bool),
        torch.nn.functional.normalize(torch.randn(5, 8), dim=-1),
    )
    loss, metrics = PoseObjective(cfg).query_loss(nm, qb, Pose2.from_xy_angle(0.0, 0.0, 0.0), train=True)
    assert float(loss.detach()) == 0.0 and float(metrics["valid_map"]) == 0.0
    loss.backward()
    assert m.grad is not None
