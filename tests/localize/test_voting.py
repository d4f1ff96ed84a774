"""Exhaustive voting: templates, rot90 trick, FFT correlation, agreement with RANSAC on synthetic pairs,
chunked templates equal to the all-at-once algorithm, peak memory independent of the rotation count."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import Tensor

from helpers.score_ref import reference_score
from helpers.synthetic_pairs import synthetic_pair
from helpers.voting_reference import rotated_templates, templates_all_at_once, voting_all_at_once
from localize import voting
from localize.solvers import SolverConfig, estimate_pose
from localize.voting import exhaustive_voting, query_template, rotate_template
from snapseg.geo.geometry import Pose2
from snapseg.geo.tiles import Tile
from snapseg.model import query_grid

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
    res = exhaustive_voting(
        pair.query.points,
        pair.query.matching,
        pair.query.valid,
        pair.nmap.matching,
        pair.nmap.valid,
        TILE,
        num_rotations=72,
    )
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
_LEVER = float(_P.mean(0).norm() / (_P**2).sum(1).mean())  # |mean p| / mean |p|^2 (1/m)
T_BOUND = XY_STEP / math.sqrt(2) + math.radians(DEG_STEP / 2) * float(_P.mean(0).norm()) + 0.1
R_BOUND = DEG_STEP / 2 + math.degrees(XY_STEP / math.sqrt(2) * _LEVER) + 0.5


def test_voting_and_ransac_agree_on_an_easy_pair():
    g = torch.Generator().manual_seed(1)
    T = Pose2.from_xy_angle(5.13, -0.71, -2.3)  # off both grids
    pair = synthetic_pair(TILE, T, dim=8, noise=0.2, query_points=POINTS, map_invalid=0.1, generator=g)
    steps = dict(xy_range=1.0, deg_range=3.0, xy_step=XY_STEP, deg_step=DEG_STEP)
    vote = estimate_pose(pair.query, pair.nmap, SolverConfig("voting", num_rotations=72, refine=True, **steps))
    ransac = estimate_pose(
        pair.query,
        pair.nmap,
        SolverConfig("ransac", num_poses=2000, log_temperature=3.0, **steps),
        torch.Generator().manual_seed(0),
    )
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
    res = exhaustive_voting(
        pair.query.points, pair.query.matching, pair.query.valid, m, valid, TILE, num_rotations=36, min_overlap=0.3
    )
    assert math.isfinite(res.score)
    dt, dr = res.pose.error(T)
    assert dt < 0.3 and dr < 5.1


# --------------------------------------------------------------------------------------------
# chunked templates vs the all-at-once algorithm
# --------------------------------------------------------------------------------------------
SMALL_TILE = Tile(0.3, -1.0, 0.2, length=9.6, width=6.4, cell=0.2)  # 32 x 48 cells
SMALL_POINTS = query_grid(3.0, 72.0, 0.2)  # template 42 x 42


def _small_inputs(seed: int, dim: int = 4) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """(q_points, q_matching, q_valid, m_matching, m_valid): SMALL_POINTS with random features (10 %
    invalid) and a random map on SMALL_TILE (20 % invalid cells)."""
    g = torch.Generator().manual_seed(seed)
    rows, cols = SMALL_TILE.shape
    return (
        SMALL_POINTS,
        torch.randn(len(SMALL_POINTS), dim, generator=g),
        torch.rand(len(SMALL_POINTS), generator=g) > 0.1,
        torch.randn(dim, rows, cols, generator=g),
        torch.rand(rows, cols, generator=g) > 0.2,
    )


@pytest.mark.parametrize("num_rotations", [4, 10, 12, 13, 36])
def test_rotated_templates_equal_the_all_at_once_templates(num_rotations):
    t = query_template(*_small_inputs(0)[:3], 0.2)
    for a, b in zip(rotated_templates(t, num_rotations), templates_all_at_once(t, num_rotations)):
        assert torch.equal(a, b)


# (R, chunk): R divisible by 4 or not, chunk dividing R / 4 or not, chunk 1, chunk > R, the default chunk
@pytest.mark.parametrize(
    "num_rotations,chunk",
    [(36, 3), (36, 8), (64, 16), (64, 5), (40, 1), (30, 4), (13, 5), (4, 8), (3, 2), (360, 8), (1440, 8)],
)
def test_chunked_voting_equals_the_all_at_once_algorithm(num_rotations, chunk):
    for seed in range(2):
        inputs = _small_inputs(seed)
        new = exhaustive_voting(*inputs, SMALL_TILE, num_rotations, chunk=chunk)
        ref = voting_all_at_once(*inputs, SMALL_TILE, num_rotations, chunk=chunk)
        assert torch.equal(new.pose.angle, ref.pose.angle) and torch.equal(new.pose.t, ref.pose.t)
        assert new.rotation_scores.shape == (num_rotations,) and torch.isfinite(new.rotation_scores).all()
        if num_rotations % 4 or (num_rotations // 4) % chunk == 0:
            # the same templates in the same FFT batches as the reference: bit for bit
            assert torch.equal(new.rotation_scores, ref.rotation_scores) and new.score == ref.score
        else:
            # the batches differ (a quarter's tail chunk vs a chunk straddling two quarters); MKL's batched
            # FFT rounds a transform differently depending on its batch, by ~1 float32 ulp of the score, as
            # the reference does with another ``chunk``; a wrong template or order would be off by O(0.1)
            scale = float(ref.rotation_scores.abs().max())
            torch.testing.assert_close(new.rotation_scores, ref.rotation_scores, rtol=0, atol=1e-6 * scale)


def test_voting_resamples_each_quarter_angle_once_at_most_chunk_at_a_time(monkeypatch):
    calls = []

    def spy(t, angles):
        calls.append(angles.clone())
        return rotate_template(t, angles)

    monkeypatch.setattr(voting, "rotate_template", spy)
    inputs = _small_inputs(0)
    for num_rotations, chunk, resampled in [(1440, 8, 360), (1440, 7, 360), (90, 8, 90)]:
        calls.clear()
        exhaustive_voting(*inputs, SMALL_TILE, num_rotations, chunk=chunk)
        assert max(len(a) for a in calls) <= chunk
        angles = torch.cat(calls)
        expected = torch.arange(resampled, dtype=torch.float64) * (2 * math.pi / num_rotations)
        assert torch.equal(angles, expected)  # each angle once, in order, nothing beyond the first quarter


_PEAK_SCRIPT = """
import json, re, sys
import torch
from helpers.voting_reference import rotated_templates
from localize.voting import exhaustive_voting, query_template
from snapseg.model import query_grid
from snapseg.geo.tiles import Tile
tile = Tile(0.3, -1.0, 0.2, length=9.6, width=6.4, cell=0.2)
g = torch.Generator().manual_seed(0)
pts = query_grid(3.0, 72.0, 0.2)  # template 42 x 42
q, qv = torch.randn(len(pts), 8, generator=g), torch.rand(len(pts), generator=g) > 0.1
m, mv = torch.randn(8, *tile.shape, generator=g), torch.rand(tile.shape, generator=g) > 0.2
if sys.argv[1] == "templates":
    run = lambda r: rotated_templates(query_template(pts, q, qv, tile.cell), r)
else:
    run = lambda r: exhaustive_voting(pts, q, qv, m, mv, tile, r, chunk=8)
# this process's peak RSS (ru_maxrss would start at the forking parent's RSS: Linux keeps it across exec)
peak = lambda: int(re.search(r"VmHWM:\\s*(\\d+) kB", open("/proc/self/status").read()).group(1)) * 1024
run(96)  # warm-up: allocator, FFT plans, the chunk working set
before = peak()
run(1440)
print(json.dumps({"growth": peak() - before}))
"""


def _rss_growth(mode: str) -> int:
    """Bytes by which a fresh process's peak RSS grows from 96 rotations to 1440 (``mode``: "voting", or
    "templates" = materialising all rotated templates, as the former algorithm did)."""
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, "-c", _PEAK_SCRIPT, mode],
        capture_output=True,
        text=True,
        cwd=root,
        env={"PYTHONPATH": os.pathsep.join([str(root), str(root / "tests")]), "OMP_NUM_THREADS": "1"},
        timeout=120,
        check=True,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])["growth"]


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the peak RSS from Linux /proc")
def test_voting_peak_memory_does_not_grow_with_the_rotation_count():
    """Real process memory: 1440 templates of 8 x 42 x 42 float32 take 81 MB (the former algorithm also
    held their rot90 copies); the chunked working set is the same at 96 and 1440 rotations."""
    control = _rss_growth("templates")
    assert control > 60e6, control  # the measurement sees a stack of all templates
    growth = _rss_growth("voting")
    assert growth < 16e6, growth
