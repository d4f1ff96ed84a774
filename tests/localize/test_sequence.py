"""Sequence queries (localize.sequences): frame selection, fusion of query BEVs by max pooling in the last
frame's gravity frame, and `snapseg localize --sequence N` end to end."""

import csv
import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from helpers.localize_fakes import (
    CELL,
    DAY,
    TILE,
    Field,
    FieldMapper,
    cam_pose,
    one_tile_dataset,
    query_view,
    snapseg_cli,
    tiny_city,
)
from localize.sequences import fuse_queries, relative_poses, sequence_frames
from localize.solvers import SolverConfig, estimate_pose
from snapseg.data.dataset import CameraSpec, Query, View
from snapseg.geo.geometry import Pose2, Pose3, gravity_frame
from snapseg.geo.tiles import Tile
from snapseg.model import NeuralMap, QueryBEV, query_grid


def _world_T_grav(T: np.ndarray) -> Pose2:
    return gravity_frame(Pose3.from_matrix(torch.as_tensor(T))).to_pose2()


def _frame_bev(features_of_world, T: np.ndarray, depth: float = 6.0, invalid: torch.Tensor | None = None) -> QueryBEV:
    """A frame's query BEV on SNAP's frustum lattice, reading ``features_of_world(world xy)``."""
    pts = query_grid(depth, 72.0, CELL)
    f = features_of_world(_world_T_grav(T).transform(pts.double()))
    valid = torch.ones(len(pts), dtype=torch.bool) if invalid is None else ~invalid
    return QueryBEV(pts, f * valid[:, None], valid, f * valid[:, None])


# ---------------------------------------------------------------------------------------------------
# (a) N copies of one frame
# ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("with_head", [False, True], ids=["pooled-matching", "matching-head"])
def test_copies_of_one_frame_fuse_to_exactly_that_frame(with_head):
    T = cam_pose(3.0, -1.0, 0.4)
    invalid = torch.rand(len(query_grid(6.0, 72.0, CELL)), generator=torch.Generator().manual_seed(0)) < 0.2
    single = _frame_bev(Field(), T, invalid=invalid)
    head = nn.Linear(8, 8).requires_grad_(False)

    def match(f, valid):
        return F.normalize(head(f), dim=-1) * valid[:, None]

    if with_head:
        single = QueryBEV(single.points, single.features, single.valid, match(single.features, single.valid))
    rel = relative_poses(Pose3.from_matrix(torch.as_tensor(np.stack([T] * 4))))
    assert torch.equal(rel.angle, torch.zeros(4, dtype=torch.float64))
    assert torch.equal(rel.t, torch.zeros(4, 2, dtype=torch.float64))
    fused = fuse_queries([single] * 4, rel, CELL, match if with_head else None)
    for name in ("points", "features", "valid", "matching"):
        assert torch.equal(getattr(fused, name), getattr(single, name)), name
    # and the same localization: same query, same map, same seed
    tile = Tile(3.0, 2.0, 0.4, length=16.0, width=8.0, cell=CELL)
    field = Field()
    f = field(torch.from_numpy(tile.cell_centers("world"))).permute(2, 0, 1)
    nmap = NeuralMap(f, torch.ones(tile.shape, dtype=torch.bool), f, tile)
    cfg = SolverConfig(num_poses=300, log_temperature=3.0, xy_range=0.4, deg_range=1.0)
    a = estimate_pose(single, nmap, cfg, torch.Generator().manual_seed(5))
    b = estimate_pose(fused, nmap, cfg, torch.Generator().manual_seed(5))
    assert torch.equal(a.pose.t, b.pose.t) and torch.equal(a.pose.angle, b.pose.angle) and a.score == b.score


def test_one_frame_is_its_own_sequence():
    bev = _frame_bev(Field(), cam_pose(0.0, 0.0, 1.0))
    fused = fuse_queries([bev], Pose2.identity(1, dtype=torch.float64))  # cell inferred: 0.2
    assert torch.equal(fused.points, bev.points) and torch.equal(fused.features, bev.features)


# ---------------------------------------------------------------------------------------------------
# (b) known relative motion
# ---------------------------------------------------------------------------------------------------
def _lattice_world_field(dim: int = 6, seed: int = 0):
    """Independent random features per WORLD lattice cell (cell CELL, axes aligned with world x, y)."""
    table: dict[tuple[int, int], torch.Tensor] = {}
    g = torch.Generator().manual_seed(seed)

    def features(xy: torch.Tensor) -> torch.Tensor:
        k = torch.floor(xy / CELL).long()
        out = []
        for kx, ky in k.tolist():
            if (kx, ky) not in table:
                table[(kx, ky)] = torch.randn(dim, generator=g)
            out.append(table[(kx, ky)])
        return torch.stack(out)

    return features


@pytest.mark.parametrize(
    "first", [(1, -2, math.pi / 2), (-15, 25, 0.0), (25, 25, math.pi)], ids=["shift", "shift+90deg", "shift-90deg"]
)
def test_shifted_frames_put_every_feature_at_its_world_point(first):
    """Two frames whose gravity frames differ by a whole number of cells (and quarter turns): every
    feature either frame saw at world point X sits at X in the fused grid, the overlap is the cell-wise
    max, and the fused cells are exactly the union of the world cells the frames saw."""
    world = _lattice_world_field()
    last_T = cam_pose(4 * CELL, 10 * CELL, math.pi / 2)  # gravity frame = world axes, origin on a lattice corner
    # (cells x, cells y, heading): 0.6 m left and 2.4 m behind it looking the same way, or 3 m ahead of it
    # looking across its frustum from its left (+90 deg) or right (-90 deg)
    first_T = cam_pose(first[0] * CELL, first[1] * CELL, first[2])
    invalid = torch.zeros(len(query_grid(6.0, 72.0, CELL)), dtype=torch.bool)
    invalid[::7] = True
    b0 = _frame_bev(world, first_T, invalid=invalid)
    b1 = _frame_bev(world, last_T)
    noisy = QueryBEV(b0.points, b0.features + 0.5, b0.valid, b0.matching)  # frame 0 reads brighter: max = it
    rel = relative_poses(Pose3.from_matrix(torch.as_tensor(np.stack([first_T, last_T]))))
    fused = fuse_queries([noisy, b1], rel, CELL)
    assert torch.equal(fused.points[: len(b1.points)], b1.points)  # the last frame's grid first, in order
    assert bool(fused.valid.all())  # extension cells are kept only where a frame sees them

    def world_cells(bev_points: torch.Tensor, world_T_grav: Pose2) -> list[tuple[int, int]]:
        return [tuple(k) for k in torch.floor(world_T_grav.transform(bev_points.double()) / CELL).long().tolist()]

    fused_cells = world_cells(fused.points, _world_T_grav(last_T))
    seen0 = set(world_cells(b0.points[b0.valid], _world_T_grav(first_T)))
    seen1 = set(world_cells(b1.points, _world_T_grav(last_T)))
    assert len(set(fused_cells)) == len(fused_cells) and set(fused_cells) == seen0 | seen1
    assert len(seen0 - seen1) > 100 and len(seen0 & seen1) > 50  # the first frame adds ground and overlaps
    expected = world(torch.tensor(fused_cells, dtype=torch.float64) * CELL + CELL / 2)
    in0 = torch.tensor([c in seen0 for c in fused_cells])
    assert torch.equal(fused.features[~in0], expected[~in0])  # seen by the last frame only
    assert torch.equal(fused.features[in0], expected[in0] + 0.5)  # seen by frame 0: max(f + 0.5, f)


def test_rotated_frames_fuse_at_the_nearest_cell_and_localize_as_one_body():
    """Frames with arbitrary relative yaw: each fused cell reads each frame's cell containing its centre
    (so within half a cell diagonal of the same world point); the fused query localizes at the last pose."""
    field = Field(seed=2)
    tile = Tile(2.0, 1.0, 0.25, length=24.0, width=12.0, cell=CELL)
    poses = [
        cam_pose(*tile.tile_to_world(np.array(xy)), tile.yaw + h)
        for xy, h in (([-7.0, -2.5], 0.1), ([-4.5, -1.0], 0.5), ([-2.0, 0.5], 0.8))
    ]
    bevs = [_frame_bev(field, T) for T in poses]
    rel = relative_poses(Pose3.from_matrix(torch.as_tensor(np.stack(poses))))
    fused = fuse_queries(bevs, rel, CELL)
    assert len(fused.points) > 1.5 * len(bevs[-1].points)
    # every fused feature is the max over the frames of their cell containing the fused cell's centre
    world_last = _world_T_grav(poses[-1])
    w = world_last.transform(fused.points.double())
    cands = []
    for T, b in zip(poses, bevs):
        p = _world_T_grav(T).inverse().transform(w)  # fused cell centres in this frame's gravity frame
        j = torch.cdist(p, b.points.double()).argmin(1)
        inside = (p - b.points.double()[j]).abs().amax(1) <= CELL / 2 + 1e-9  # its cell contains the centre
        cands.append(torch.where(inside[:, None], b.features[j], torch.full_like(b.features[j], -math.inf)))
    assert torch.allclose(fused.features, torch.stack(cands).amax(0), atol=1e-6)
    # localized as one rigid body, at the last frame's pose
    f = field(torch.from_numpy(tile.cell_centers("world"))).permute(2, 0, 1)
    nmap = NeuralMap(f, torch.ones(tile.shape, dtype=torch.bool), f, tile)
    gt = (tile.world_T_tile(torch.float64).inverse() @ world_last).to(torch.float32)
    res = estimate_pose(
        fused,
        nmap,
        SolverConfig(num_poses=1000, log_temperature=3.0, xy_range=0.6, deg_range=2.0),
        torch.Generator().manual_seed(0),
    )
    dt, dr = res.pose.error(gt)
    assert float(dt) < 0.25 and float(dr) < 1.0


def test_sequence_frames_take_the_queries_before_in_time_of_the_same_sequence_and_tile():
    cam = CameraSpec("pinhole", 16, 12, 10.0, 10.0, 8.0, 6.0)

    def q(i, t, seq="s", tile="t0", seg="g"):
        return Query(f"q{i}", seg, tile, View(f"q{i}", "img.png", cam, np.eye(4), t, "car", seq))

    qs = [q(0, 5.0), q(1, 1.0), q(2, 3.0), q(3, 2.0, seq="other"), q(4, 0.5, tile="t1"), q(5, 4.0, seg="h"), q(6, 3.0)]

    def ids(fs):
        return [f.id for f in fs]

    assert ids(sequence_frames(qs, qs[0], 3)) == ["q2", "q6", "q0"]  # q2 and q6 tie on time: by id
    assert ids(sequence_frames(qs, qs[0], 10)) == ["q1", "q2", "q6", "q0"]  # fewer exist: all of them
    assert ids(sequence_frames(qs, qs[1], 4)) == ["q1"]  # the first of its sequence
    assert ids(sequence_frames(qs, qs[0], 1)) == ["q0"]


# ---------------------------------------------------------------------------------------------------
# (c) the CLI
# ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """One tile; four queries of one backpack sequence walking along it, a car query of another sequence."""
    queries = [  # walking along +x of the tile, turning slightly; ids out of time order
        query_view(
            f"w{3 - i}",
            TILE.tile_to_world(np.array([-6.0 + 1.0 * i, -1.0 + 0.3 * i])),
            TILE.yaw + 0.1 * i,
            100.5 * DAY + i,
            "backpack",
            "walk",
            "c1",
        )
        for i in range(4)
    ]
    car = query_view(
        "car0", TILE.tile_to_world(np.array([5.0, 1.0])), TILE.yaw + math.pi, 160 * DAY, "car", "drive", "c2"
    )
    return one_tile_dataset(tmp_path_factory.mktemp("seqdata"), "seq", [*queries, car], map_sequence="map")


def test_cli_sequence_localizes_fused_queries_under_seq_keys(dataset, tmp_path, monkeypatch):
    import snapseg.model

    mappers = []
    monkeypatch.setattr(
        snapseg.model.NeuralMapper,
        "load",
        classmethod(lambda cls, path: mappers.append(FieldMapper(query_depth=6.0)) or mappers[-1]),
    )
    out = tmp_path / "loc"
    rc = snapseg_cli(
        "localize",
        dataset,
        tmp_path,
        out,
        "--sequence",
        "3",
        "--solver",
        "ransac",
        "--modalities",
        "multi",
        "--num-poses",
        "300",
        "--refine-range",
        "0.6,2",
        "--log-temperature",
        "3",
        "--figures",
        "1",
        "--chance-draws",
        "0",
    )
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"ransac-multi-seq3"}
    s = summary["ransac-multi-seq3"]
    assert s["queries"] == 5 and s["recall"]["1m_2deg"] == 100.0
    assert s["slices"]["platform"]["backpack"]["queries"] == 4 and s["slices"]["platform"]["car"]["queries"] == 1
    assert s["slices"]["gap"]["same_day"]["queries"] == 4 and s["slices"]["gap"]["months"]["queries"] == 1
    assert json.loads((out / "ransac-multi-seq3" / "summary.json").read_text()) == s
    rows = {r["query"]: r for r in csv.DictReader((out / "errors.csv").open())}
    # walk in time order: w3, w2, w1, w0 (2 at most before each); the car query is alone in its sequence
    assert {k: int(r["frames"]) for k, r in rows.items()} == {"w3": 1, "w2": 2, "w1": 3, "w0": 3, "car0": 1}
    assert {int(r["sequence"]) for r in rows.values()} == {3}
    assert mappers[0].queries == 5  # each frame's BEV built once per tile, reused by the sequences it is in
    assert (out / "figures" / "map_seg0_t0.png").is_file()


def test_cli_rejects_a_sequence_below_one(dataset, tmp_path, capsys):

    rc = snapseg_cli("localize", dataset, tmp_path, tmp_path / "o", "--sequence", "0")
    assert rc == 2 and "sequence must be >= 1" in capsys.readouterr().err


def test_cli_sequence_on_the_tiny_synthetic_city(tmp_path_factory):
    """End to end with an untrained NeuralMapper (tiny preset): its query cell and matching head (~12 s on a
    shared 2-core machine, so not marked slow)."""
    data, run, split = tiny_city(tmp_path_factory.mktemp("city"), tmp_path_factory.mktemp("run"))
    out = run / "loc"
    rc = snapseg_cli(
        "localize",
        data,
        run,
        out,
        "--split",
        split,
        "--sequence",
        "2",
        "--solver",
        "ransac",
        "--modalities",
        "multi",
        "--num-poses",
        "200",
        "--coarse-to-fine",
        "--figures",
        "0",
        "--chance-draws",
        "0",
    )
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"ransac-multi-seq2"}
    rows = list(csv.DictReader((out / "errors.csv").open()))
    assert rows and all(math.isfinite(float(r["err_m"])) and int(r["sequence"]) == 2 for r in rows)
    assert {int(r["frames"]) for r in rows} <= {1, 2} and any(int(r["frames"]) == 2 for r in rows)
