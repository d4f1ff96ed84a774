"""Pose algorithms: Kabsch, RANSAC sampling, bilinear scoring (vs grid_sample), InfoNCE, grid refinement."""

import math

import pytest
import torch
import torch.nn.functional as F

from snapseg.geo.geometry import Pose2
from snapseg.geo.tiles import Tile
from snapseg.model.pose_search import (
    grid_offsets,
    info_nce,
    kabsch_2d,
    refine_on_grid,
    sample_correspondences,
    sample_poses_ransac,
    score_poses,
    similarity_maps,
)

TILE = Tile(0.0, 0.0, 0.3, length=6.4, width=4.0, cell=0.2)  # 20 rows x 32 cols


def _random_poses(n: int, g: torch.Generator, spread: float = 2.0) -> Pose2:
    return Pose2((torch.rand(n, generator=g) * 2 - 1) * math.pi, (torch.rand(n, 2, generator=g) * 2 - 1) * spread)


def _grid_sample_scores(sim, q_points, q_valid, poses, tile, map_valid=None):
    """Brute force: grid_sample every point's own map at its transformed location, per pose."""
    rows, cols = sim.shape[1:]
    uv = tile.tile_to_grid(poses.transform(q_points))  # (S, N, 2)
    norm = torch.stack([uv[..., 0] / cols * 2 - 1, uv[..., 1] / rows * 2 - 1], -1)  # (S, N, 2)
    grid = norm.permute(1, 0, 2)[:, :, None, :]  # (N, S, 1, 2)
    e = F.grid_sample(sim[:, None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    e = e[:, 0, :, 0].T  # (S, N)
    w = q_valid.float().expand_as(e)
    if map_valid is not None:
        m = F.grid_sample(
            map_valid.float()[None, None].expand(len(sim), 1, rows, cols),
            grid,
            mode="bilinear",
            padding_mode="border",
            align_corners=False,
        )[:, 0, :, 0].T
        inside = (uv[..., 0] >= 0) & (uv[..., 0] < cols) & (uv[..., 1] >= 0) & (uv[..., 1] < rows)
        w = w * (inside & (m >= 1 - 1e-4))
    return (e * w).sum(-1) / q_valid.sum().clamp(min=1)


# --- Kabsch --------------------------------------------------------------------------------------
def test_kabsch_recovers_random_poses_exactly():
    g = torch.Generator().manual_seed(0)
    T = Pose2(
        (torch.rand(100, generator=g) * 2 - 1) * math.pi, torch.randn(100, 2, generator=g, dtype=torch.float64) * 20
    )
    T = Pose2(T.angle.double(), T.t)
    for k in (2, 3, 7):
        q = torch.randn(100, k, 2, generator=g, dtype=torch.float64) * 5
        est = kabsch_2d(q, T.transform(q))
        dt, dr = est.error(T)
        assert dt.max() < 1e-9 and dr.max() < 1e-9


def test_kabsch_least_squares_with_noise_beats_perturbations():
    g = torch.Generator().manual_seed(1)
    q = torch.randn(20, 2, generator=g, dtype=torch.float64)
    m = Pose2.from_xy_angle(1.0, -2.0, 0.7, dtype=torch.float64).transform(q) + 0.05 * torch.randn(
        20, 2, generator=g, dtype=torch.float64
    )
    est = kabsch_2d(q, m)
    cost = lambda T: ((T.transform(q) - m) ** 2).sum()  # noqa: E731
    for d in ((1e-3, 0, 0), (0, 1e-3, 0), (0, 0, 1e-3), (-1e-3, 0, 0), (0, 0, -1e-3)):
        pert = Pose2(est.angle + d[2], est.t + torch.tensor(d[:2], dtype=torch.float64))
        assert cost(est) <= cost(pert)


def test_kabsch_near_degenerate_pairs_are_finite():
    q = torch.tensor([[[1.0, 2.0], [1.0, 2.0]], [[0.0, 0.0], [1e-7, 0.0]], [[3.0, 3.0], [3.0, 3.0 + 1e-3]]])
    m = torch.tensor([[[5.0, 5.0], [5.0, 5.0]], [[0.0, 0.0], [0.0, 1e-7]], [[0.0, 0.0], [-1e-3, 0.0]]])
    est = kabsch_2d(q, m)
    assert torch.isfinite(est.angle).all() and torch.isfinite(est.t).all()
    assert est.angle[0] == 0  # coincident points: identity rotation, translation between the centroids
    assert torch.allclose(est.t[0], torch.tensor([4.0, 3.0]))
    assert torch.allclose(est.angle[1], torch.tensor(math.pi / 2), atol=1e-3)
    assert torch.allclose(est.angle[2], torch.tensor(math.pi / 2), atol=1e-3)


# --- sampling ------------------------------------------------------------------------------------
def test_sampler_matches_joint_distribution_and_skips_invalid_points():
    g = torch.Generator().manual_seed(0)
    sim = torch.randn(3, 2, 3, generator=g) * 1.5
    sim[1] = 30.0  # an invalid point with a huge similarity must never be drawn
    valid = torch.tensor([True, False, True])
    num = 200_000
    n, cell = sample_correspondences(sim, valid, num, generator=g)
    assert not (n == 1).any()
    counts = torch.bincount(n * 6 + cell, minlength=18).double().view(3, 6)
    expected = torch.softmax(sim.view(3, 6).double(), -1) * valid[:, None] / valid.sum()
    emp = counts / num
    tv = 0.5 * (emp - expected).abs().sum()
    assert tv < 0.01
    chi2 = ((counts - num * expected) ** 2 / (num * expected).clamp(min=1e-12))[valid].sum()
    assert chi2 < 35  # 11 degrees of freedom: p(chi2 > 35) < 3e-4


def test_sampler_draws_of_one_row_are_independent_of_draw_order():
    g = torch.Generator().manual_seed(3)
    sim = torch.zeros(1, 1, 2)
    sim[0, 0, 1] = math.log(3.0)  # p(cell 1) = 0.75
    n, cell = sample_correspondences(sim, torch.tensor([True]), 40_000, generator=g)
    first, second = cell[0::2].double().mean(), cell[1::2].double().mean()
    assert abs(first - 0.75) < 0.01 and abs(second - 0.75) < 0.01


def test_sampler_rejects_query_without_valid_points():
    with pytest.raises(ValueError, match="no valid points"):
        sample_correspondences(torch.zeros(2, 2, 2), torch.zeros(2, dtype=torch.bool), 4)


def test_ransac_recovers_pose_from_peaked_similarity():
    """Query points that map exactly onto cell centres under T, with one-hot similarities."""
    g = torch.Generator().manual_seed(0)
    rows, cols = TILE.shape
    T = Pose2.from_xy_angle(0.4, -0.3, 0.8)
    cells = torch.randperm(rows * cols, generator=g)[:30]
    m = TILE.grid_to_tile(torch.stack([(cells % cols).float() + 0.5, (cells // cols).float() + 0.5], -1))
    q = T.inverse().transform(m)
    sim = torch.full((30, rows, cols), -50.0)
    sim.view(30, -1)[torch.arange(30), cells] = 50.0
    q = torch.cat([q, torch.zeros(5, 2)])  # invalid extra points with flat rows
    sim = torch.cat([sim, torch.zeros(5, rows, cols)])
    valid = torch.arange(35) < 30
    poses = sample_poses_ransac(sim, q, valid, TILE, num_poses=200, retries=8, generator=g)
    assert poses.shape == (200,)
    dt, dr = poses.error(Pose2(T.angle.expand(200), T.t.expand(200, 2)))
    assert dt.max() < 1e-4 and dr.max() < 1e-3


def test_ransac_keeps_the_most_rigid_pair():
    """Points 0-2 have correct matches, point 3 a wrong one: among 8 retries a rigid (correct) pair wins."""
    g = torch.Generator().manual_seed(5)
    rows, cols = TILE.shape
    cells = torch.tensor([5, 70, 300, 610])
    T = Pose2.from_xy_angle(0.5, 0.2, 1.0)
    m = TILE.grid_to_tile(torch.stack([(cells % cols).float() + 0.5, (cells // cols).float() + 0.5], -1))
    q = T.inverse().transform(m)
    sim = torch.full((4, rows, cols), -60.0)
    sim.view(4, -1)[torch.arange(3), cells[:3]] = 60.0
    sim.view(4, -1)[3, 0] = 60.0
    valid = torch.ones(4, dtype=torch.bool)
    ok = lambda P: ((P.t - T.t).norm(dim=-1) < 1e-4).logical_and((P.angle - T.angle).abs() < 1e-5).float().mean()  # noqa: E731
    # P(a draw pairs two distinct correct points) = 3/8; with 8 retries 1 - (5/8)^8 = 0.977
    assert ok(sample_poses_ransac(sim, q, valid, TILE, 4000, retries=8, generator=g)) > 0.96
    assert ok(sample_poses_ransac(sim, q, valid, TILE, 4000, retries=1, generator=g)) < 0.42


# --- scoring -------------------------------------------------------------------------------------
@pytest.mark.parametrize("masked", [False, True])
def test_score_poses_equals_grid_sample(masked):
    g = torch.Generator().manual_seed(0)
    rows, cols = TILE.shape
    sim = torch.rand(50, rows, cols, generator=g, dtype=torch.float64).float()
    q = torch.randn(50, 2, generator=g) * 2
    valid = torch.rand(50, generator=g) > 0.3
    poses = _random_poses(300, g, spread=4.0)  # many points leave the 6.4 x 4 m map
    map_valid = (torch.rand(rows, cols, generator=g) > 0.2) if masked else None
    ours = score_poses(sim, q, valid, poses, TILE, chunk=64, map_valid=map_valid)
    ref = _grid_sample_scores(sim, q, valid, poses, TILE, map_valid)
    assert ours.shape == (300,)
    assert torch.allclose(ours, ref, atol=1e-5)
    if masked:
        assert (ours < score_poses(sim, q, valid, poses, TILE)).any()  # masking changes scores


def test_score_poses_unbatched_pose_and_out_of_map_border_clamp():
    sim = torch.zeros(1, 2, 3)
    sim[0, 1, 2] = 4.0  # bottom-right cell
    tile = Tile(0.0, 0.0, 0.0, length=0.6, width=0.4, cell=0.2)
    far = Pose2.from_xy_angle(100.0, 100.0, 0.0)  # far beyond the +x, +y corner: reads the corner cell
    assert score_poses(sim, torch.zeros(1, 2), torch.tensor([True]), far, tile).item() == pytest.approx(4.0)
    masked = score_poses(
        sim, torch.zeros(1, 2), torch.tensor([True]), far, tile, map_valid=torch.ones(2, 3, dtype=torch.bool)
    )
    assert masked.item() == 0.0


def test_score_poses_gradient_matches_grid_sample():
    g = torch.Generator().manual_seed(2)
    rows, cols = TILE.shape
    base = torch.rand(20, rows, cols, generator=g)
    q = torch.randn(20, 2, generator=g)
    valid = torch.rand(20, generator=g) > 0.2
    poses = _random_poses(40, g)
    a = base.clone().requires_grad_()
    b = base.clone().requires_grad_()
    (score_poses(a, q, valid, poses, TILE, chunk=16) * torch.arange(40.0)).sum().backward()
    (_grid_sample_scores(b, q, valid, poses, TILE) * torch.arange(40.0)).sum().backward()
    assert a.grad.abs().sum() > 0
    assert torch.allclose(a.grad, b.grad, atol=1e-5)
    assert a.grad[~valid].abs().max() == 0


def test_similarity_maps_relu_dot():
    q = F.normalize(torch.randn(5, 8), dim=-1)
    m = F.normalize(torch.randn(8, 3, 4), dim=0)
    sim = similarity_maps(q, m)
    ref = torch.tensor([[[max(0.0, float(q[n] @ m[:, i, j])) for j in range(4)] for i in range(3)] for n in range(5)])
    assert sim.shape == (5, 3, 4) and sim.dtype == torch.float32
    assert torch.allclose(sim, ref.float(), atol=1e-6)


def test_info_nce():
    s = torch.tensor([[2.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    ref = -torch.tensor([2.0 - math.log(math.exp(2) + math.exp(1) + 1), -math.log(3)])
    assert torch.allclose(info_nce(s), ref)


# --- refinement ----------------------------------------------------------------------------------
def _exact_pair(T: Pose2, tile: Tile, n: int, g: torch.Generator):
    """Unit matching features; query points are T^-1 of random cell centres with the cells' features."""
    rows, cols = tile.shape
    M = F.normalize(torch.randn(16, rows, cols, generator=g), dim=0)
    cells = torch.randperm(rows * cols, generator=g)[:n]
    m = tile.grid_to_tile(torch.stack([(cells % cols).float() + 0.5, (cells // cols).float() + 0.5], -1))
    return similarity_maps(M.view(16, -1)[:, cells].T, M), T.inverse().transform(m)


def test_refine_on_grid_finds_offset_on_the_grid():
    g = torch.Generator().manual_seed(0)
    tile = Tile(0.0, 0.0, 0.0, length=12.8, width=6.4, cell=0.2)
    T = Pose2.from_xy_angle(0.7, -0.4, 0.5)
    sim, q = _exact_pair(T, tile, 200, g)
    offset = Pose2(torch.tensor(math.radians(-0.75)), torch.tensor([0.6, -1.2]))
    init = T @ offset.inverse()
    best, vol = refine_on_grid(
        sim,
        q,
        torch.ones(200, dtype=torch.bool),
        tile,
        init,
        xy_range=2.0,
        xy_step=0.2,
        deg_range=2.0,
        deg_step=0.25,
        chunk=1000,
    )
    assert vol.shape == (17, 21, 21)
    a, x, y = (int(i) for i in torch.unravel_index(vol.argmax(), vol.shape))
    assert (a, x, y) == (8 - 3, 10 + 3, 10 - 6)
    dt, dr = best.error(T)
    assert dt < 1e-4 and dr < 1e-3


def test_grid_offsets_paper_size():
    off = grid_offsets()
    assert off.shape == (41, 41, 41)
    assert torch.isclose(off.angle[0, 0, 0], torch.tensor(math.radians(-5.0)))
    assert torch.allclose(off.t[20, 0, 40], torch.tensor([-4.0, 4.0]))


def test_coarse_to_fine_refinement_reaches_the_fine_grid_optimum():
    from helpers.synthetic_pairs import synthetic_pair
    from snapseg.model import query_grid
    from snapseg.model.pose_search import refine_coarse_to_fine

    tile = Tile(0.0, 0.0, 0.0, length=19.2, width=12.8, cell=0.2)
    T = Pose2.from_xy_angle(-6.0, 0.4, -math.pi / 2)  # frustum cell centres land on map cell centres
    pair = synthetic_pair(
        tile, T, dim=16, smooth=1.0, query_points=query_grid(6.0, 72.0, 0.2), generator=torch.Generator().manual_seed(0)
    )
    q = pair.query
    sim = similarity_maps(q.matching, pair.nmap.matching)
    init = T @ Pose2(torch.tensor(math.radians(1.25)), torch.tensor([-0.8, 0.4])).inverse()
    best, score = refine_coarse_to_fine(sim, q.points, q.valid, tile, init, xy_range=2.0, deg_range=3.0)
    dt, dr = best.error(T)
    assert dt < 1e-4 and dr < 1e-3
    assert score == pytest.approx(float(score_poses(sim, q.points, q.valid, T, tile)), abs=1e-5)


def test_similarity_maps_clip_only_when_asked():
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    m = torch.tensor([[[1.0, -1.0]], [[0.0, 0.0]]])  # (Cm=2, rows=1, cols=2)
    assert similarity_maps(q, m).tolist() == [[[1.0, 0.0]], [[0.0, 0.0]]]
    assert similarity_maps(q, m, clip_negative=False).tolist() == [[[1.0, -1.0]], [[0.0, 0.0]]]
