"""Raster semantics of rasterize.core on hand-made point sets and against a brute-force reference."""

import math

import numpy as np
import pytest

from rasterize import RasterConfig, RasterizeWarning, RasterResult, bin_points, cell_keys, rasterize
from snapseg.data.classes import ClassMap
from snapseg.geo.tiles import Tile

ROAD, SIDEWALK, CROSSWALK, BUILDING, TREE = range(5)
FENCE, POLE, LIGHT, SIGN, TLIGHT = range(5, 10)

SMALL = Tile(0.0, 0.0, 0.0, length=4.0, width=2.0, cell=1.0)  # 2 rows x 4 cols


def cell_centre(tile: Tile, row: int, col: int) -> np.ndarray:
    """World xyz (z = 0) of the centre of a cell, computed from the tile definition."""
    xt = -tile.length / 2 + (col + 0.5) * tile.cell
    yt = -tile.width / 2 + (row + 0.5) * tile.cell
    c, s = math.cos(tile.yaw), math.sin(tile.yaw)
    return np.array([tile.cx + c * xt - s * yt, tile.cy + s * xt + c * yt, 0.0])


def points_in(tile, spec):
    """spec: list of (row, col, class id, count) -> xyz, ids."""
    xyz, ids = [], []
    for row, col, cls, n in spec:
        xyz += [cell_centre(tile, row, col)] * n
        ids += [cls] * n
    return np.array(xyz, np.float64).reshape(-1, 3), np.array(ids, np.int16)


def test_majority_ties_thresholds_and_ignored():
    xyz, ids = points_in(
        SMALL,
        [
            (0, 0, ROAD, 2),
            (0, 0, SIDEWALK, 1),  # majority road
            (0, 1, SIDEWALK, 2),
            (0, 1, BUILDING, 2),  # tie -> the earlier class (sidewalk)
            (0, 2, -1, 3),  # ignored labels only: observed, no surface
            (0, 3, POLE, 1),
            (0, 3, SIGN, 2),  # objects: pole below 2 points, sign present
            (1, 0, TREE, 1),
            (1, 0, FENCE, 5),  # object points do not vote for the surface
        ],
    )
    r = bin_points(xyz, ids, SMALL)
    assert r.surface.shape == (2, 4) and r.surface.dtype == np.uint8
    assert r.surface.tolist() == [[ROAD, SIDEWALK, 255, 255], [TREE, 255, 255, 255]]
    assert r.observed.tolist() == [[True, True, True, True], [True, False, False, False]]
    assert r.objects[0, 3].tolist() == [False, False, False, True, False]
    assert r.objects[1, 0].tolist() == [True, False, False, False, False]
    assert r.objects.sum() == 2
    assert r.counts[0, 0, ROAD] == 2 and r.counts[0, 0, SIDEWALK] == 1 and r.counts[0, 2].sum() == 0
    assert r.counts.dtype == np.uint32 and r.counts.sum() == 2 + 1 + 2 + 2 + 1 + 2 + 1 + 5
    assert r.num_in_tile == len(ids)


def test_min_surface_points_and_object_min_points():
    xyz, ids = points_in(SMALL, [(0, 0, ROAD, 2), (0, 1, CROSSWALK, 1), (0, 1, ROAD, 1), (0, 2, LIGHT, 3)])
    r = bin_points(xyz, ids, SMALL, RasterConfig(min_surface_points=3, object_min_points=3))
    assert r.surface[0, :3].tolist() == [255, 255, 255]  # 2 points < 3
    assert r.objects[0, 2, LIGHT - 5]
    r = bin_points(xyz, ids, SMALL, RasterConfig(min_surface_points=2, object_min_points=4))
    assert r.surface[0, :3].tolist() == [ROAD, ROAD, 255]  # tie crosswalk/road -> road (earlier)
    assert not r.objects.any()
    with pytest.raises(ValueError):
        RasterConfig(min_surface_points=0)


def test_cell_boundaries_are_half_open():
    # tile corner at world (-2, -1); boundaries at integer offsets from it
    pts = np.array(
        [
            [-2.0, -1.0, 0],
            [-1.0, -1.0, 0],
            [2.0, 0.0, 0],
            [-2.0 - 1e-12, 0.5, 0],
            [1.999999, 0.999999, 0],
            [0.5, 1.0, 0],
        ]
    )
    key, keep = cell_keys(pts, SMALL)
    assert keep.tolist() == [True, True, False, False, True, False]
    assert key[:2].tolist() == [0, 1]  # (row 0, col 0), (row 0, col 1)
    assert key[4] == 1 * 4 + 3


def test_rotated_tile():
    tile = Tile(10.0, -5.0, math.radians(30), length=8.0, width=4.0, cell=0.5)
    rng = np.random.default_rng(1)
    spec = [(int(rng.integers(0, 8)), int(rng.integers(0, 16)), int(rng.integers(0, 10)), 1) for _ in range(40)]
    xyz, ids = points_in(tile, spec)
    r = bin_points(xyz, ids, tile)
    for row, col, cls, _ in spec:
        assert r.counts[row, col, cls] >= 1 and r.observed[row, col]
    assert r.counts.sum() == 40
    # 4.5 m along world +x from the centre: inside the 8 x 4 m box if it were axis-aligned, but the
    # 30-degree tile puts it at tile (3.90, -2.25), outside its half width 2
    xt, yt = 4.5 * math.cos(math.radians(30)), -4.5 * math.sin(math.radians(30))
    assert abs(xt) < 4 and abs(yt) > 2
    assert bin_points(np.array([[14.5, -5.0, 0]]), np.array([0]), tile).num_in_tile == 0
    assert (
        bin_points(np.array([[14.5, -5.0, 0]]), np.array([0]), Tile(10.0, -5.0, 0.0, 10.0, 4.0, 0.5)).num_in_tile == 1
    )


def test_z_filter_inclusive():
    tile = Tile(0.0, 0.0, 0.0, 4.0, 2.0, 1.0, z_min=-1.0, z_max=2.0)
    xyz = np.array([[0.5, 0.5, -1.0], [0.5, 0.5, 2.0], [0.5, 0.5, 2.0001], [0.5, 0.5, -1.5], [-0.5, 0.5, 0.0]])
    ids = np.array([ROAD, ROAD, BUILDING, BUILDING, -1])
    r = bin_points(xyz, ids, tile)
    assert r.counts[1, 2].tolist() == [2] + [0] * 9
    assert r.observed.sum() == 2 and r.observed[1, 1]  # the ignored point at z 0 still counts as observed
    # a cell whose only points are filtered out is not observed
    r = bin_points(np.array([[0.5, 0.5, 5.0]]), np.array([ROAD]), tile)
    assert not r.observed.any() and (r.surface == 255).all()


def test_nonfinite_dropped_and_counted():
    xyz = np.array([[0.5, 0.5, 0.0], [np.nan, 0.5, 0.0], [0.5, np.inf, 0.0], [0.5, 0.5, np.nan], [0.5, 0.5, -np.inf]])
    ids = np.zeros(5, np.int16)
    with pytest.warns(RasterizeWarning, match="4 of 5 points with non-finite"):
        r = rasterize(xyz, ids, SMALL, "snapseg")
    assert r.num_nonfinite == 4 and r.num_in_tile == 1 and r.counts.sum() == 1


def test_empty_tile_warns_and_is_all_255():
    with pytest.warns(RasterizeWarning, match="no point falls inside"):
        r = rasterize(np.array([[100.0, 0, 0]]), np.array([0]), SMALL)
    assert (r.surface == 255).all() and not r.observed.any() and not r.objects.any()


def test_api_with_class_map_and_bad_ids():
    cmap = ClassMap.from_names("mine", {7: "road", 9: "pole"})
    xyz, _ = points_in(SMALL, [(0, 0, 0, 1), (0, 0, 0, 2), (1, 1, 0, 1)])
    r = rasterize(xyz, np.array([7, 9, 9, 3]), SMALL, cmap)
    assert r.surface[0, 0] == ROAD and r.objects[0, 0, POLE - 5] and r.observed[1, 1] and r.surface[1, 1] == 255
    with pytest.raises(TypeError):
        rasterize(xyz, np.array([7.0, 9, 9, 3]), SMALL, cmap)
    with pytest.raises(ValueError):
        bin_points(xyz, np.array([0, 1, 2, 10]), SMALL)


def brute_force(xyz, ids, tile, min_surface, min_object):
    """Per-point Python reference of the issue's semantics."""
    rows, cols = tile.shape
    counts = np.zeros((rows, cols, 10), np.int64)
    observed = np.zeros((rows, cols), bool)
    c, s = math.cos(tile.yaw), math.sin(tile.yaw)
    for (x, y, z), k in zip(xyz.tolist(), ids.tolist()):
        if tile.z_min is not None and z < tile.z_min or tile.z_max is not None and z > tile.z_max:
            continue
        xt = c * (x - tile.cx) + s * (y - tile.cy)
        yt = -s * (x - tile.cx) + c * (y - tile.cy)
        col = math.floor((xt + tile.length / 2) / tile.cell)
        row = math.floor((yt + tile.width / 2) / tile.cell)
        if 0 <= col < cols and 0 <= row < rows:
            observed[row, col] = True
            if k >= 0:
                counts[row, col, k] += 1
    surface = np.full((rows, cols), 255, np.uint8)
    for i in range(rows):
        for j in range(cols):
            sc = counts[i, j, :5].tolist()
            if sum(sc) >= min_surface:
                surface[i, j] = sc.index(max(sc))
    return counts, surface, counts[..., 5:] >= min_object, observed


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_brute_force_and_tile_world_to_cell(seed):
    rng = np.random.default_rng(seed)
    tile = Tile(
        *rng.uniform(-50, 50, 2),
        rng.uniform(-math.pi, math.pi),
        6.4,
        3.2,
        0.2,
        z_min=-0.5 if seed else None,
        z_max=2.0 if seed else None,
    )
    n = 5000
    world = tile.tile_to_world(np.stack([rng.uniform(-4, 4, n), rng.uniform(-2, 2, n)], -1))
    # snap a third of the points onto exact cell corners (boundaries) in the tile frame
    corner = tile.tile_to_world(tile.grid_to_tile(rng.integers(0, 33, (n // 3, 2)).astype(np.float64)))
    world[: n // 3] = corner
    xyz = np.column_stack([world, rng.uniform(-1, 3, n)])
    ids = rng.integers(-1, 10, n).astype(np.int16)
    params = RasterConfig(int(rng.integers(1, 3)), int(rng.integers(1, 4)))
    r = bin_points(xyz, ids, tile, params)
    counts, surface, objects, observed = brute_force(
        xyz, ids, tile, params.min_surface_points, params.object_min_points
    )
    np.testing.assert_array_equal(r.counts, counts)
    np.testing.assert_array_equal(r.surface, surface)
    np.testing.assert_array_equal(r.objects, objects)
    np.testing.assert_array_equal(r.observed, observed)
    # the vectorised cell index agrees with Tile.world_to_cell, point for point
    key, keep = cell_keys(xyz, tile)
    row, col, inside = tile.world_to_cell(xyz[:, :2])
    zok = np.ones(n, bool) if tile.z_min is None else (xyz[:, 2] >= tile.z_min) & (xyz[:, 2] <= tile.z_max)
    np.testing.assert_array_equal(keep, inside & zok)
    np.testing.assert_array_equal(key[keep], (row * tile.shape[1] + col)[keep])


def test_save_load_roundtrip(tmp_path):
    tile = Tile(1.0, 2.0, 0.5, 4.0, 2.0, 0.5, z_min=-1.0, z_max=3.0)
    xyz, ids = points_in(tile, [(0, 0, ROAD, 3), (1, 2, POLE, 2), (3, 7, -1, 1)])
    r = bin_points(xyz, ids, tile, RasterConfig(1, 2))
    path = r.save(tmp_path / "r.npz")
    with np.load(path, allow_pickle=False) as z:
        assert z["surface"].dtype == np.uint8 and z["objects"].dtype == bool and z["counts"].dtype == np.uint32
        assert z["observed"].dtype == bool and z["objects"].shape == (4, 8, 5) and z["counts"].shape == (4, 8, 10)
        assert list(z["surface_classes"]) == ["road", "sidewalk", "crosswalk", "building", "tree"]
        assert list(z["object_classes"]) == ["fence", "pole", "street_light", "traffic_sign", "traffic_light"]
        np.testing.assert_array_equal(z["tile"], [1.0, 2.0, 0.5, 4.0, 2.0, 0.5])
    back = RasterResult.load(path)
    assert back.tile == tile and back.params == r.params
    for name in ("surface", "objects", "counts", "observed"):
        np.testing.assert_array_equal(getattr(back, name), getattr(r, name))


def test_preview_colours(tmp_path):
    from rasterize.preview import OBSERVED_COLOR, raster_rgb, write_preview
    from snapseg.data.classes import CLASS_COLORS

    xyz, ids = points_in(SMALL, [(0, 0, ROAD, 1), (0, 1, -1, 1), (1, 3, ROAD, 1), (1, 3, SIGN, 2)])
    r = bin_points(xyz, ids, SMALL)
    rgb = raster_rgb(r)
    assert tuple(rgb[0, 0]) == CLASS_COLORS["road"] and tuple(rgb[0, 1]) == OBSERVED_COLOR
    assert tuple(rgb[1, 3]) == CLASS_COLORS["traffic_sign"] and tuple(rgb[0, 2]) == (0, 0, 0)
    out = write_preview(r, tmp_path / "p.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
