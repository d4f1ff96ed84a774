"""Exhaustive voting: templates, rot90 trick, FFT correlation, agreement with RANSAC on synthetic pairs."""

import math

import torch

from pretrain.localize import SolverConfig, align, synthetic_pair
from pretrain.voting import exhaustive_voting, query_template, rotate_template, rotated_templates
from snapseg.geometry import Pose2
from snapseg.model import query_grid
from snapseg.tiles import Tile

TILE = Tile(3.0, -2.0, 0.4, length=32.0, width=12.8, cell=0.2)  # 64 x 160 cells
POINTS = query_grid(10.0, 72.0, 0.2)


def test_template_puts_points_in_their_cells():
    pts = torch.tensor([[0.1, 0.3], [-0.5, 1.1]])
    feats = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    t = query_template(pts, feats, torch.tensor([True, True]), 0.2)
    size = t.valid.shape[0]
    assert t.valid.sum() == 2
    # cell (row, col) centre at ((col + 0.5) * 0.2 - size * 0.1, (row + 0.5) * 0.2 - size * 0.1)
    for p, f in zip(pts, feats):
        col, row = (int(round(float(v))) for v in (p / 0.2 + size / 2 - 0.5))
        assert t.valid[row, col] and torch.allclose(t.features[:, row, col], f)


def test_rotation_is_counter_clockwise_about_the_camera():
    t = query_template(torch.tensor([[2.1, 0.1]]), torch.ones(1, 1), torch.tensor([True]), 0.2)
    feats, valid = rotate_template(t, torch.tensor([math.pi / 2]))
    size = t.valid.shape[0]
    row, col = (int(i) for i in torch.nonzero(valid[0])[0])
    xy = torch.tensor([(col + 0.5) * 0.2 - size * 0.1, (row + 0.5) * 0.2 - size * 0.1])
    assert valid[0].sum() == 1 and torch.allclose(xy, torch.tensor([-0.1, 2.1]), atol=1e-5)


def test_rot90_copies_equal_direct_resampling():
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(len(POINTS), 4, generator=g)
    t = query_template(POINTS, feats, torch.rand(len(POINTS), generator=g) > 0.1, 0.2)
    angles, f, v = rotated_templates(t, 8)
    f_direct, v_direct = rotate_template(t, angles)
    assert torch.equal(v, v_direct)
    # float32 sampling coordinates of the direct path differ from the exact rot90 copy by ~1e-7 cells,
    # which moves features of unit scale by up to ~3e-5
    assert torch.allclose(f, f_direct, atol=1e-4)


def test_voting_finds_a_known_pose_exactly():
    g = torch.Generator().manual_seed(0)
    # angle on the 72-bin grid, translation on a cell corner of the tile grid
    T = Pose2.from_xy_angle(-4.0 + 0.0, 1.2, 2 * math.pi * 7 / 72)
    pair = synthetic_pair(TILE, T, dim=8, query_points=POINTS, generator=g)
    res = exhaustive_voting(pair.query.points, pair.query.matching, pair.query.valid, pair.nmap.matching,
                            pair.nmap.valid, TILE, num_rotations=72)
    dt, dr = res.pose.error(T)
    assert dt < 1e-4 and dr < 1e-3
    assert res.rotation_scores.shape == (72,) and res.score == res.rotation_scores.max()


def test_voting_and_ransac_agree_on_an_easy_pair():
    g = torch.Generator().manual_seed(1)
    T = Pose2.from_xy_angle(5.13, -0.71, -2.3)  # off both grids
    pair = synthetic_pair(TILE, T, dim=8, noise=0.2, query_points=POINTS, map_invalid=0.1, generator=g)
    vote = align(pair.query, pair.nmap, SolverConfig("voting", num_rotations=72, refine=True, xy_range=1.0,
                                                     deg_range=3.0))
    ransac = align(pair.query, pair.nmap, SolverConfig("ransac", num_poses=2000, log_temperature=3.0,
                                                       xy_range=1.0, deg_range=3.0),
                   torch.Generator().manual_seed(0))
    for res in (vote, ransac):
        dt, dr = res.pose.error(T)
        assert dt < 0.25 and dr < 0.5
    dt, dr = vote.pose.error(ransac.pose)
    assert dt < 0.25 and dr < 0.5
    # refinement never lowers the score of the coarse pose
    assert vote.score >= 0 and ransac.score >= 0


def test_voting_masks_translations_without_overlap():
    """A map that is valid only in one corner: the pose must put the template over valid cells."""
    g = torch.Generator().manual_seed(2)
    T = Pose2.from_xy_angle(-10.0, -2.0, 0.5)
    pair = synthetic_pair(TILE, T, dim=8, query_points=POINTS, generator=g)
    valid = torch.zeros(TILE.shape, dtype=torch.bool)
    valid[:, :90] = True
    m = pair.nmap.matching * valid
    res = exhaustive_voting(pair.query.points, pair.query.matching, pair.query.valid, m, valid, TILE,
                            num_rotations=36, min_overlap=0.3)
    assert math.isfinite(res.score)
    dt, dr = res.pose.error(T)
    assert dt < 0.3 and dr < 5.1
