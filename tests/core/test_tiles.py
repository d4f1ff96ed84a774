"""Tiles: hand-computed cells of a rotated tile, frame and cell round trips, and the tile_T_q contract."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from snapseg.geo.geometry import Pose3, gravity_frame, rotation_z
from snapseg.geo.tiles import Tile


@st.composite
def tiles(draw) -> Tile:
    cell = draw(st.sampled_from([0.1, 0.2, 0.25, 0.5, 1.0]))
    return Tile(
        draw(st.floats(-1e4, 1e4)),
        draw(st.floats(-1e4, 1e4)),
        draw(st.floats(-math.pi, math.pi)),
        cell * draw(st.integers(1, 400)),
        cell * draw(st.integers(1, 100)),
        cell,
    )


def hand_cell(tile_xy: tuple[float, float, float], L: float, W: float, cell: float, x: float, y: float):
    """The DESIGN.md formulas, written out: world (x, y) -> (row, col)."""
    cx, cy, yaw = tile_xy
    xt = math.cos(yaw) * (x - cx) + math.sin(yaw) * (y - cy)
    yt = -math.sin(yaw) * (x - cx) + math.cos(yaw) * (y - cy)
    return math.floor((yt + W / 2) / cell), math.floor((xt + L / 2) / cell)


# --- hand-computed cases --------------------------------------------------------------------------
def test_known_cells_of_a_rotated_tile():
    # centre (10, -5), yaw 30 deg, 8 m x 4 m at 0.5 m: 8 rows x 16 cols
    yaw = math.radians(30)
    tile = Tile(10.0, -5.0, yaw, 8.0, 4.0, 0.5)
    assert tile.shape == (8, 16)
    ex, ey = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])  # tile axes
    c = np.array([10.0, -5.0])
    pts = np.array(
        [  # (x_t, y_t) kept off cell borders
            c + 0.1 * ex + 0.1 * ey,  # col floor((0.1 + 4) / 0.5) = 8, row floor((0.1 + 2) / 0.5) = 4
            c + 1.2 * ex + 0.1 * ey,  # col floor(5.2 / 0.5) = 10, row 4
            c + 0.1 * ex - 1.9 * ey,  # col 8, row floor(0.1 / 0.5) = 0
            c - 3.9 * ex + 1.8 * ey,  # col floor(0.1 / 0.5) = 0, row floor(3.8 / 0.5) = 7
            c + 3.99 * ex - 0.26 * ey,  # col floor(7.99 / 0.5) = 15, row floor(1.74 / 0.5) = 3
            c + 4.1 * ex + 0.1 * ey,  # x_t = 4.1 > L/2: outside (col 16)
            c + 0.1 * ex + 2.1 * ey,  # y_t = 2.1 > W/2: outside (row 8)
            c - 0.1 * ex - 0.1 * ey,  # col 7, row 3
            c - 4.1 * ex - 2.1 * ey,  # below both lower edges: col -1, row -1, outside
        ]
    )
    expected = [
        (4, 8, True),
        (4, 10, True),
        (0, 8, True),
        (7, 0, True),
        (3, 15, True),
        (4, 16, False),
        (8, 8, False),
        (3, 7, True),
        (-1, -1, False),
    ]
    row, col, inside = tile.world_to_cell(pts)
    assert list(zip(row.tolist(), col.tolist(), inside.tolist())) == expected
    for (r, cl, _), (x, y) in zip(expected, pts):
        assert hand_cell((10.0, -5.0, yaw), 8.0, 4.0, 0.5, x, y) == (r, cl)


def test_quarter_turn_tile_axes():
    # yaw 90 deg: tile +x is world +y, tile +y is world -x
    tile = Tile(0.0, 0.0, math.pi / 2, 4.0, 2.0, 1.0)
    np.testing.assert_allclose(
        tile.world_to_tile(np.array([[0.0, 1.5], [-0.5, 0.0]])), [[1.5, 0.0], [0.0, 0.5]], atol=1e-12
    )
    row, col, inside = tile.world_to_cell(np.array([[0.0, 1.5], [-0.5, 0.0], [0.9, -1.9]]))
    assert row.tolist() == [1, 1, 0] and col.tolist() == [3, 2, 0] and inside.all()


def test_grid_coordinates_and_centres():
    tile = Tile(3.0, 4.0, 0.0, 6.4, 1.6, 0.2)
    assert tile.shape == (8, 32)
    np.testing.assert_allclose(
        tile.tile_to_grid(np.array([[-3.2, -0.8], [0.0, 0.0], [3.2, 0.8]])), [[0, 0], [16, 4], [32, 8]], atol=1e-12
    )
    centres = tile.cell_centers()
    assert centres.shape == (8, 32, 2)
    np.testing.assert_allclose(centres[0, 0], [-3.1, -0.7])
    np.testing.assert_allclose(centres[2, 5], [-3.2 + 5.5 * 0.2, -0.8 + 2.5 * 0.2])  # row = y, col = x
    np.testing.assert_allclose(tile.cell_centers("world")[0, 0], [3.0 - 3.1, 4.0 - 0.7])
    np.testing.assert_allclose(tile.tile_to_grid(centres) % 1, 0.5, atol=1e-9)  # half-integers
    with pytest.raises(ValueError, match="frame"):
        tile.cell_centers("map")


def test_paper_default_shape_and_array_round_trip():
    tile = Tile(1.0, 2.0, 0.3)
    assert tile.shape == (80, 320)
    arr = tile.to_array()
    assert arr.dtype == np.float64 and arr.tolist() == [1.0, 2.0, 0.3, 64.0, 16.0, 0.2]
    assert Tile.from_array(arr) == tile


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(length=6.3, cell=0.2), "whole number"),
        (dict(width=-1.0), "positive"),
        (dict(cell=0.0), "positive"),
        (dict(yaw=float("nan")), "finite"),
        (dict(z_min=2.0, z_max=1.0), "z_min"),
    ],
)
def test_invalid_tiles(kw, match):
    args = dict(cx=0.0, cy=0.0, yaw=0.0, length=6.4, width=1.6, cell=0.2) | kw
    with pytest.raises(ValueError, match=match):
        Tile(**args)


# --- properties -----------------------------------------------------------------------------------
@given(tiles(), st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1)), min_size=1, max_size=20))
def test_world_cell_centre_round_trip(tile, rel):
    # points spread over the tile and a margin around it
    ext = np.array([tile.length, tile.width]) * 0.6
    pts = tile.tile_to_world(np.array(rel) * ext)
    np.testing.assert_allclose(
        tile.world_to_tile(tile.tile_to_world(np.array(rel) * ext)), np.array(rel) * ext, atol=1e-8
    )
    row, col, inside = tile.world_to_cell(pts)
    for r, c, p in zip(row, col, pts):
        assert (r, c) == hand_cell(
            (tile.cx, tile.cy, tile.yaw), tile.length, tile.width, tile.cell, *p
        ) or _on_cell_border(tile, p)
    centres = tile.cell_centers("world")
    rows, cols = tile.shape
    assert inside.tolist() == ((row >= 0) & (row < rows) & (col >= 0) & (col < cols)).tolist()
    near = centres[row[inside], col[inside]]
    assert (np.linalg.norm(near - pts[inside], axis=-1) <= tile.cell * math.sqrt(2) / 2 + 1e-9).all()


def _on_cell_border(tile: Tile, p) -> bool:
    """True where rounding may legitimately put a point on either side of a cell border."""
    uv = tile.tile_to_grid(tile.world_to_tile(np.asarray(p)))
    return bool((np.abs(uv - np.round(uv)) < 1e-9).any())


@given(tiles())
def test_cell_centres_map_back_to_their_cells(tile):
    rows, cols = tile.shape
    if rows * cols > 20000:  # keep examples fast; the geometry does not depend on the size
        tile = Tile(tile.cx, tile.cy, tile.yaw, tile.cell * min(cols, 200), tile.cell * min(rows, 100), tile.cell)
        rows, cols = tile.shape
    row, col, inside = tile.world_to_cell(tile.cell_centers("world"))
    assert inside.all()
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    assert np.array_equal(row, r) and np.array_equal(col, c)


@given(tiles(), st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=1, max_size=10))
def test_numpy_torch_and_pose2_agree(tile, rel):
    xy_t = np.array(rel)
    world = tile.tile_to_world(xy_t)
    via_pose = tile.world_T_tile().transform(torch.tensor(xy_t)).numpy()
    np.testing.assert_allclose(world, via_pose, atol=1e-8)
    np.testing.assert_allclose(tile.world_to_tile(torch.tensor(world)).numpy(), xy_t, atol=1e-7)
    uv = tile.tile_to_grid(xy_t)
    np.testing.assert_allclose(tile.grid_to_tile(uv), xy_t, atol=1e-9)
    r_np, c_np, in_np = tile.world_to_cell(world)
    r_t, c_t, in_t = tile.world_to_cell(torch.tensor(world))
    assert r_t.dtype == torch.int64
    ok = ~np.array([_on_cell_border(tile, p) for p in world])
    assert np.array_equal(r_np[ok], r_t.numpy()[ok]) and np.array_equal(c_np[ok], c_t.numpy()[ok])
    assert np.array_equal(in_np[ok], in_t.numpy()[ok])


# --- the tile_T_q contract (docs/conventions.md) ----------------------------------------------------
@given(tiles(), st.floats(-math.pi, math.pi), st.floats(-0.5, 0.5), st.floats(-30, 30), st.floats(-30, 30))
def test_tile_T_q_maps_query_bev_points_into_the_tile(tile, heading, pitch, dx, dy):
    F64 = torch.float64
    look_x = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=F64)
    c, s = math.cos(pitch), math.sin(pitch)
    tilt = torch.tensor([[1.0, 0, 0], [0, c, -s], [0, s, c]], dtype=F64)
    R = rotation_z(torch.tensor(heading, dtype=F64)) @ look_x @ tilt
    world_T_cam = Pose3(R, torch.tensor([tile.cx + dx, tile.cy + dy, 1.7], dtype=F64))
    world_T_grav = gravity_frame(world_T_cam)
    tile_T_q = tile.world_T_tile().inverse() @ world_T_grav.to_pose2()
    p_q = torch.tensor([[0.0, 5.0], [2.0, 10.0], [-3.0, 1.0]], dtype=F64)  # query BEV points (gravity frame)
    p_world = world_T_grav.transform(torch.cat([p_q, torch.zeros(3, 1, dtype=F64)], 1))[:, :2]
    torch.testing.assert_close(tile_T_q.transform(p_q), tile.world_to_tile(p_world), atol=1e-7, rtol=0)
