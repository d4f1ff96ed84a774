"""Exhaustive voting: templates, rot90 trick, FFT correlation, agreement with RANSAC on synthetic pairs."""

import math

import pytest
import torch

from pretrain.localize import SolverConfig, align, synthetic_pair
from pretrain.voting import exhaustive_voting, query_template, rotate_template, rotated_templates
from snapseg.geometry import Pose2
from snapseg.model import query_grid
from snapseg.tiles import Tile

from score_ref import reference_score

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


# Accuracy bounds of a refined pose, derived from the refinement lattice (xy_step 0.2 m, deg_step 0.25 deg):
# the lattice holds a pose within e = xy_step / sqrt(2) in translation and deg_step / 2 in angle of the truth;
# a translation off by e is best compensated (least squares over the query points p) by a rotation of at
# most e |mean p| / mean |p|^2, and an angle off by deg_step / 2 by a translation of at most that angle
# times |mean p|. Margins on top for the estimation noise (noise=0.2, 10 % invalid cells), chosen over the
# pair seeds 0-19 (RANSAC seed 0): the largest errors were 0.118 m and 1.117 deg (voting: 0.063 m, 0.97
# deg), at most 0.08 deg above the lattice bound; the margins (0.1 m, 0.5 deg) are 6x that excess. The
# coarse voting pose (5 deg bins) is 1.78 deg off, so a skipped refinement fails the angle bound.
XY_STEP, DEG_STEP = 0.2, 0.25
_P = POINTS.double()
_LEVER = float(_P.mean(0).norm() / (_P ** 2).sum(1).mean())  # |mean p| / mean |p|^2 (1/m)
T_BOUND = XY_STEP / math.sqrt(2) + math.radians(DEG_STEP / 2) * float(_P.mean(0).norm()) + 0.1
R_BOUND = DEG_STEP / 2 + math.degrees(XY_STEP / math.sqrt(2) * _LEVER) + 0.5


def test_voting_and_ransac_agree_on_an_easy_pair():
    g = torch.Generator().manual_seed(1)
    T = Pose2.from_xy_angle(5.13, -0.71, -2.3)  # off both grids
    pair = synthetic_pair(TILE, T, dim=8, noise=0.2, query_points=POINTS, map_invalid=0.1, generator=g)
    steps = dict(xy_range=1.0, deg_range=3.0, xy_step=XY_STEP, deg_step=DEG_STEP)
    vote = align(pair.query, pair.nmap, SolverConfig("voting", num_rotations=72, refine=True, **steps))
    ransac = align(pair.query, pair.nmap, SolverConfig("ransac", num_poses=2000, log_temperature=3.0, **steps),
                   torch.Generator().manual_seed(0))
    assert 1.0 < R_BOUND < 1.78 and 0.2 < T_BOUND < 0.3  # the derivation above, evaluated
    for res in (vote, ransac):
        dt, dr = res.pose.error(T)
        assert dt < T_BOUND and dr < R_BOUND
    dt, dr = vote.pose.error(ransac.pose)
    assert dt < 2 * T_BOUND and dr < 2 * R_BOUND  # triangle inequality
    for res in (vote, ransac):
        # the returned score is E of the returned pose (recomputed from its definition), and refinement
        # never lowers the score of the coarse pose
        assert res.score == pytest.approx(reference_score(pair.query, pair.nmap, res.pose), abs=2e-6)
        assert res.score >= reference_score(pair.query, pair.nmap, res.coarse) - 2e-6
    # voting refined away from its 5-degree bin: the score rose strictly
    assert vote.score > reference_score(pair.query, pair.nmap, vote.coarse) + 1e-4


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
