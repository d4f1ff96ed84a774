"""Many-tile mode (`snapseg rasterize INPUT... --tiles`): streamed, chunked, parallel binning must equal the
single-tile path cell for cell; GeoTIFF placement, CRS checks, resume after kill -9, bad tile lists."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np
import pyproj
import pytest

from helpers.fault_run import kill_when
from rasterize import RasterResult, bin_points
from rasterize.config import RasterConfig
from rasterize.sources import PointSource, load_sources
from rasterize.stream.pipeline import StreamConfig, rasterize_tiles
from rasterize.stream.tiles_along import tiles_along_lines
from rasterize.stream.tiles_list import NamedTile, TileListConfig, read_tiles
from snapseg.app.cli import main
from snapseg.data.classes import get_class_map
from snapseg.geo.tiles import Tile

ASPRS = get_class_map("asprs")
ARRAYS = ("surface", "objects", "counts", "observed")


def write_las(path: Path, xyz: np.ndarray, cls: np.ndarray, crs: str | None = "EPSG:28992") -> Path:
    h = laspy.LasHeader(point_format=6, version="1.4")
    h.scales, h.offsets = [0.001] * 3, [1000.0, 2000.0, 0.0]
    if crs is not None:
        h.add_crs(pyproj.CRS(crs))
    las = laspy.LasData(h)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.classification = cls.astype(np.uint8)
    las.write(path)
    return path


def collection(folder: Path, n: int = 6000, seed: int = 0, crs: str | None = "EPSG:28992") -> list[Path]:
    """Three LAZ files: two side by side along x that overlap by 10 m, a third far away (its own tiles)."""
    rng = np.random.default_rng(seed)
    out = []
    for i, (x0, y0) in enumerate([(1000, 2000), (1050, 2000), (1400, 2000)]):
        xyz = np.column_stack([rng.uniform(x0, x0 + 60, n), rng.uniform(y0, y0 + 40, n), rng.uniform(0, 5, n)])
        out.append(write_las(folder / f"part{i}.laz", xyz, rng.choice([1, 2, 4, 5, 6, 11], n), crs))
    return out


TILES_CSV = (  # a straddles part0/part1 (rotated), b in part1, c only in part2, d touches no file
    "id,cx,cy,yaw,length,width,cell\n"
    "a,1055,2020,0.3,,,\n"
    "b,1090,2012,-1.2,32,8,0.5\n"
    "c,1420,2020,0,,,\n"
    "d,5000,5000,0,8,4,\n"
)


def tiles_csv(folder: Path) -> Path:
    p = folder / "tiles.csv"
    p.write_text(TILES_CSV)
    return p


def expected(files: list[Path], tile: Tile, params: RasterConfig = RasterConfig()) -> RasterResult:
    """The single-tile path on all points of all files."""
    pts = load_sources([PointSource(p, ASPRS) for p in files])
    return bin_points(pts.xyz, pts.ids, tile, params)


def assert_same(a: RasterResult, b: RasterResult) -> None:
    assert a.tile == b.tile
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def run_cli(capsys, *argv) -> tuple[int, str]:
    code = main(["rasterize", *map(str, argv)])
    return code, capsys.readouterr().err


def load_dir(out: Path) -> dict[str, RasterResult]:
    return {p.stem: RasterResult.load(p) for p in sorted(out.glob("*.npz"))}


def test_tiles_across_chunks_and_files_equal_single_tile_path(tmp_path, capsys):
    files = collection(tmp_path)
    out = tmp_path / "out"
    code, err = run_cli(
        capsys,
        *files,
        "--classes",
        "asprs",
        "--tiles",
        tiles_csv(tmp_path),
        "--out",
        out,
        "--workers",
        1,
        "--chunk-points",
        700,
        "--object-min-points",
        1,
        "--z-range",
        "0.5,4.5",
    )
    assert code == 0, err
    assert "1 of 4 tiles have no point inside (empty rasters: d;" in err
    tiles, _ = read_tiles(tmp_path / "tiles.csv", TileListConfig(z_min=0.5, z_max=4.5))
    got = load_dir(out)
    assert sorted(got) == ["a", "b", "c", "d"]
    for t in tiles:
        exp = expected(files, t.tile, RasterConfig(1, 1))
        assert_same(got[t.id], exp)
    a = expected(files[:1], tiles[0].tile).num_in_tile
    assert 0 < a < got["a"].num_in_tile  # a really straddles the two files
    assert got["d"].num_in_tile == 0 and not got["d"].observed.any()
    index = json.loads((out / "index.geojson").read_text())
    assert index["crs"]["properties"]["name"] == "urn:ogc:def:crs:EPSG::28992"
    props = {f["properties"]["id"]: f["properties"] for f in index["features"]}
    assert props["a"]["points"] == int(got["a"].counts.sum())
    assert props["a"]["observed_share"] == pytest.approx(got["a"].observed.mean(), abs=1e-6)
    # the index is itself a tile list (rectangle footprints) giving the same tiles back
    again, crs = read_tiles(out / "index.geojson", TileListConfig(z_min=0.5, z_max=4.5))
    assert crs == "urn:ogc:def:crs:EPSG::28992"
    for t, u in zip(tiles, again):
        assert t.id == u.id and u.tile.shape == t.tile.shape
        assert np.allclose(u.tile.to_array(), t.tile.to_array(), atol=1e-9)


REAL_LAZ = Path(__file__).resolve().parents[2].parent / "shared" / "realdata" / "las" / "ahn3_delft_1.laz"


@pytest.mark.skipif(not REAL_LAZ.is_file(), reason=f"real data file {REAL_LAZ} is absent (fresh clone)")
def test_real_ahn3_laz_tiles_along_a_line_equal_single_tile_path(tmp_path, capsys):
    """The real AHN3 Delft crop (LAZ 1.2, point format 1: no layered compression, 640k points, classes 1, 2,
    6, 9, 26) streamed in 50k-point chunks by 2 workers into tiles along a diagonal: each tile equals the
    single-tile path on all points of the file."""
    line = tmp_path / "line.geojson"
    line.write_text(json.dumps({"type": "LineString", "coordinates": [[84820.0, 447430.0], [84985.0, 447625.0]]}))
    out = tmp_path / "out"
    code, err = run_cli(
        capsys, REAL_LAZ, "--classes", "asprs", "--tiles-from-line", line, "--spacing", 40, "--out", out,
        "--workers", 2, "--chunk-points", 50_000,
    )  # fmt: skip
    assert code == 0, err
    got = load_dir(out)
    tiles, _ = read_tiles(out / "tiles.csv")  # the tiles the line gave, as the run wrote them
    assert len(got) == len(tiles) >= 5
    pts = load_sources([PointSource(REAL_LAZ, ASPRS)])
    for t in tiles:
        exp = bin_points(pts.xyz, pts.ids, t.tile)
        assert exp.num_in_tile > 5_000  # every tile lies inside the crop (~15 points per m^2)
        assert_same(got[t.id], exp)


def test_shuffled_tasks_and_workers_give_identical_output(tmp_path):
    files = collection(tmp_path)
    tiles, _ = read_tiles(tiles_csv(tmp_path))
    runs = {}
    for name, kw in {"w1": dict(workers=1), "w2": dict(workers=2), "shuffled": dict(workers=1, shuffle_seed=3)}.items():
        config = StreamConfig(chunk_points=500, task_chunks=2, progress=False, **kw)
        rasterize_tiles(files, tiles, ASPRS, tmp_path / name, config)
        runs[name] = load_dir(tmp_path / name)
    for name in ("w2", "shuffled"):
        assert sorted(runs[name]) == sorted(runs["w1"])
        for tid, r in runs[name].items():
            assert_same(r, runs["w1"][tid])
    assert_same(runs["w1"]["a"], expected(files, tiles[0].tile))


def test_dask_cluster_equals_process_pool(tmp_path):
    from dask.distributed import LocalCluster

    files = collection(tmp_path, n=3000)
    tiles, _ = read_tiles(tiles_csv(tmp_path))
    rasterize_tiles(files, tiles, ASPRS, tmp_path / "pool", StreamConfig(workers=2, chunk_points=500, progress=False))
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        config = StreamConfig(scheduler=cluster.scheduler_address, chunk_points=500, progress=False)
        rasterize_tiles(files, tiles, ASPRS, tmp_path / "dask", config)
    pool, dask = load_dir(tmp_path / "pool"), load_dir(tmp_path / "dask")
    assert sorted(pool) == sorted(dask) == ["a", "b", "c", "d"]
    for tid in pool:
        assert_same(dask[tid], pool[tid])
    assert (tmp_path / "pool" / "index.geojson").read_text() == (tmp_path / "dask" / "index.geojson").read_text()


def test_geotiff_places_a_point_of_a_rotated_tile(tmp_path, capsys):
    import rasterio

    tile = Tile(1010.0, 2005.0, 0.9, 8.0, 4.0, 0.5)
    # one building point at tile (x_t, y_t) = (2.3, -1.1): cell row floor((-1.1 + 2) / 0.5) = 1, col floor(6.3 / 0.5) = 12
    p_world = tile.tile_to_world(np.array([2.3, -1.1]))
    xyz = np.array([[*p_world, 1.0], [*tile.tile_to_world(np.array([-3.9, 1.9])), 1.0]])
    files = [write_las(tmp_path / "one.las", xyz, np.array([6, 11]))]
    csv = tmp_path / "t.csv"
    csv.write_text(f"id,cx,cy,yaw,length,width,cell\nr,{tile.cx},{tile.cy},{tile.yaw},8,4,0.5\n")
    out = tmp_path / "out"
    code, err = run_cli(capsys, *files, "--classes", "asprs", "--tiles", csv, "--out", out, "--geotiff", "--workers", 1)
    assert code == 0, err
    with rasterio.open(out / "r.tif") as ds:
        assert ds.crs.to_epsg() == 28992 and ds.count == 6 and ds.nodata == 255
        surface = ds.read(1)
        # world xy of the recorded point (LAS-quantized) -> (row, col) through the file's own transform
        las = laspy.read(files[0])
        col, row = ~ds.transform @ (float(las.x[0]), float(las.y[0]))
        col2, row2 = ~ds.transform @ (float(las.x[1]), float(las.y[1]))
    assert (math.floor(row), math.floor(col)) == (1, 12)
    assert (math.floor(row2), math.floor(col2)) == (7, 0)
    assert surface[1, 12] == 3 and surface[7, 0] == 0  # building, road
    assert np.count_nonzero(surface != 255) == 2
    np.testing.assert_array_equal(surface, RasterResult.load(out / "r.npz").surface)


def test_crs_mismatch_refused(tmp_path, capsys):
    rng = np.random.default_rng(1)
    xyz = rng.uniform(0, 10, (50, 3)) + [1000, 2000, 0]
    a = write_las(tmp_path / "a.laz", xyz, rng.choice([2, 6], 50), "EPSG:28992")
    b = write_las(tmp_path / "b.laz", xyz, rng.choice([2, 6], 50), "EPSG:25832")
    out = tmp_path / "out"
    code, err = run_cli(capsys, a, b, "--classes", "asprs", "--tiles", tiles_csv(tmp_path), "--out", out)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and str(b) in lines[0] and "CRS" in lines[0], err
    assert not out.exists()
    # a tile list in another CRS than the points: refused too
    gj = tmp_path / "t.geojson"
    ring = [[1000, 2000], [1008, 2000], [1008, 2004], [1000, 2004], [1000, 2000]]
    gj.write_text(
        json.dumps(
            {
                "type": "FeatureCollection",
                "crs": {"type": "name", "properties": {"name": "EPSG:4326"}},
                "features": [
                    {
                        "type": "Feature",
                        "properties": {"id": "t"},
                        "geometry": {"type": "Polygon", "coordinates": [ring]},
                    }
                ],
            }
        )
    )
    code, err = run_cli(capsys, a, "--classes", "asprs", "--tiles", gj, "--out", out, "--length", 8, "--width", 4)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "WGS 84" in err and "reproject" in err, err
    assert not out.exists()


def test_kill_then_rerun_completes_identically(tmp_path, capsys):
    files = collection(tmp_path, n=4000)
    tiles = tiles_csv(tmp_path)
    argv = [
        "rasterize",
        *map(str, files),
        "--classes",
        "asprs",
        "--tiles",
        str(tiles),
        "--workers",
        "1",
        "--chunk-points",
        "500",
        "--geotiff",
    ]
    clean, killed = tmp_path / "clean", tmp_path / "killed"
    assert main([*argv, "--out", str(clean)]) == 0
    # slowed after every task, killed once a (done after part0 and part1) is written; c waits for part2
    kill_when(
        [*argv, "--out", str(killed)],
        lambda: (killed / "a.npz").exists(),
        slow=[("rasterize.stream.runner", "run_task", 0.4)],
    )
    assert not (killed / "c.npz").exists() and not (killed / "index.geojson").exists()
    capsys.readouterr()
    assert main([*argv, "--out", str(killed)]) == 0
    assert re.search(r"wrote [1-3] tiles .* [1-3] already done", capsys.readouterr().out)
    got, exp = load_dir(killed), load_dir(clean)
    assert sorted(got) == sorted(exp)
    for tid in exp:
        assert_same(got[tid], exp[tid])
    assert (killed / "index.geojson").read_text() == (clean / "index.geojson").read_text()
    assert sorted(p.name for p in killed.iterdir()) == sorted(p.name for p in clean.iterdir())  # no temporaries


BAD_LISTS = [
    ("t.csv", "id,cx,cy\na,1,2\n", "line 1: header lacks columns ['yaw']"),
    ("t.csv", "id,cx,cy,yaw\na,1,2,0\nb,1,x,0\n", "line 3: cy 'x' is not a number"),
    ("t.csv", "id,cx,cy,yaw\na,1,2,0\na,3,2,0\n", "line 3: duplicate tile id 'a'"),
    ("t.csv", "id,cx,cy,yaw\n../a,1,2,0\n", "line 2: tile id '../a' is not a file name"),
    ("t.csv", "id,cx,cy,yaw,cell\na,1,2,0,0.3\n", "line 2: tile length 64.0 is not a whole number"),
    ("t.csv", "id,cx,cy,yaw\na,1,2\n", "line 2: 3 values for 4 columns"),
    (
        "t.geojson",
        {
            "type": "FeatureCollection",
            "features": [
                {
                    "type": "Feature",
                    "properties": {"id": "q"},
                    "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [8, 0], [8, 4], [1, 4], [0, 0]]]},
                }
            ],
        },
        "feature 0: polygon is not a rectangle",
    ),
    (
        "t.geojson",
        {
            "type": "FeatureCollection",
            "features": [
                {
                    "type": "Feature",
                    "properties": {},
                    "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [8, 0], [8, 4], [0, 4], [0, 0]]]},
                }
            ],
        },
        "feature 0: lacks an 'id' property",
    ),
    ("t.geojson", "{not json", "not valid JSON"),
]


@pytest.mark.parametrize("name,content,message", BAD_LISTS)
def test_bad_tile_list_refused(tmp_path, capsys, name, content, message):
    files = collection(tmp_path, n=100)[:1]
    bad = tmp_path / name
    bad.write_text(content if isinstance(content, str) else json.dumps(content))
    out = tmp_path / "out"
    code, err = run_cli(capsys, *files, "--classes", "asprs", "--tiles", bad, "--out", out)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and f"{bad}: {message}" in lines[0], err
    assert not out.exists()


def test_geojson_rectangles_read_as_tiles(tmp_path):
    tile = Tile(1012.5, 2007.0, 2.5, 32.0, 8.0, 0.5)
    from rasterize.stream.tiles_list import footprint

    ring = footprint(tile)[[1, 2, 3, 0, 1]].tolist()  # starts at another corner: first edge is now the short one
    p = tmp_path / "t.geojson"
    p.write_text(
        json.dumps(
            {
                "type": "FeatureCollection",
                "features": [
                    {
                        "type": "Feature",
                        "properties": {"id": "g", "cell": 0.5},
                        "geometry": {"type": "Polygon", "coordinates": [ring]},
                    }
                ],
            }
        )
    )
    (got,), crs = read_tiles(p)
    assert crs is None and got.id == "g" and (got.tile.length, got.tile.width, got.tile.cell) == (32.0, 8.0, 0.5)
    # +x along the long side: yaw is the tile's or the opposite direction (the ring's order picks which)
    assert abs(math.remainder(got.tile.yaw - tile.yaw, math.pi)) < 1e-9
    assert np.allclose([got.tile.cx, got.tile.cy], [tile.cx, tile.cy], atol=1e-9)


def test_tiles_from_line(tmp_path, capsys):
    line = tmp_path / "street.geojson"
    line.write_text(
        json.dumps(
            {
                "type": "Feature",
                "properties": {},
                "geometry": {"type": "LineString", "coordinates": [[0, 0], [40, 0], [40, 30]]},
            }
        )
    )
    out = tmp_path / "out"
    code, err = run_cli(capsys, "--tiles-from-line", line, "--spacing", 16, "--out", out)
    assert code == 0, err
    tiles, _ = read_tiles(out / "tiles.csv")
    assert tiles == tiles_along_lines(line, 16.0)  # the CSV reads back exactly
    got = np.array([(t.tile.cx, t.tile.cy, t.tile.yaw) for t in tiles])
    np.testing.assert_allclose(
        got, [(0, 0, 0), (16, 0, 0), (32, 0, 0), (40, 8, math.pi / 2), (40, 24, math.pi / 2)], atol=1e-12
    )
    assert [t.id for t in tiles][:2] == ["l0-0-00000", "l0-0-00001"]
    assert isinstance(tiles[0], NamedTile) and tiles[0].tile.shape == (80, 320)


def _view(vid: str, seq: str, time: float, x: float, y: float):
    from snapseg.data.dataset import CameraSpec, View

    pose = np.eye(4)
    pose[:3, 3] = [x, y, 1.5]
    return View(vid, f"images/{vid}.png", CameraSpec("pinhole", 32, 24, 20.0, 20.0, 16.0, 12.0), pose, time, "car", seq)


def test_tiles_from_trajectory(tmp_path, capsys):
    from rasterize.stream.tiles_along import tiles_along_trajectory
    from snapseg.data.dataset import DatasetWriter, Segment, TileRecord
    from snapseg.geo.georef import Georef

    # sequence "drive/A": a two-camera rig (centres 0.5 m either side of the vehicle) at t 0..4 over two
    # segments (t 2 in both), vehicle (0,0) (10,0) (10,0: stopped) (20,0) (20,30), listed out of order;
    # "b": (0,0) -> (0,-20); "still": one position twice (no travel, no tile)
    rig = lambda t, x, y: [_view(f"f{t}", "drive/A", t, x, y + 0.5), _view(f"r{t}", "drive/A", t, x, y - 0.5)]
    s0 = rig(2, 10, 0) + rig(0, 0, 0) + rig(1, 10, 0) + [_view("b1", "b", 6.0, 0, -20), _view("b0", "b", 5.0, 0, 0)]
    s1 = (
        rig(4, 20, 30)
        + rig(3, 20, 0)
        + rig(2, 10, 0)
        + [_view("s0", "still", 7.0, 5, 5), _view("s1", "still", 8.0, 5, 5)]
    )
    ds = tmp_path / "ds"
    w = DatasetWriter(ds, "traj")
    tile = TileRecord("t", Tile(0.0, 0.0, 0.0, 8.0, 4.0, 1.0))
    w.write_segment(Segment("s0", "train", s0, [tile]))
    w.write_segment(Segment("s1", "train", s1, [tile]))
    w.write_index({"train": ["s0", "s1"]}, georef=Georef("EPSG:28992", (1000.0, 2000.0, 0.0)))
    tiles, crs = tiles_along_trajectory(ds, 16.0)
    assert crs == "EPSG:28992"
    # by hand, in local metres: "b" has length 20 -> s = 0, 16 heading -y; "drive/A" is (0,0) (10,0) (20,0)
    # (20,30), 50 m -> s = 0 (0,0), 16 (16,0) along +x; 32 (20,12), 48 (20,28) along +y. Plus the origin.
    want = [
        ("b-00000", 0, 0, -math.pi / 2),
        ("b-00001", 0, -16, -math.pi / 2),
        ("drive_A-00000", 0, 0, 0),
        ("drive_A-00001", 16, 0, 0),
        ("drive_A-00002", 20, 12, math.pi / 2),
        ("drive_A-00003", 20, 28, math.pi / 2),
    ]
    assert [t.id for t in tiles] == [w[0] for w in want]
    np.testing.assert_allclose(
        [(t.tile.cx, t.tile.cy, t.tile.yaw) for t in tiles], [(1000 + x, 2000 + y, a) for _, x, y, a in want], atol=1e-9
    )
    assert all(t.tile.shape == (80, 320) for t in tiles)
    # the CLI writes them to OUT/tiles.csv (no INPUT: only the list)
    out = tmp_path / "out"
    code, err = run_cli(capsys, "--tiles-from-trajectory", ds, "--spacing", 16, "--out", out)
    assert code == 0, err
    assert read_tiles(out / "tiles.csv")[0] == tiles
    code, err = run_cli(capsys, "--tiles-from-trajectory", ds, "--tiles-from-line", ds, "--out", out)
    assert code == 2 and "not several" in err


def test_finalize_sparse_equals_finalize():
    from rasterize.core import SLOTS, finalize
    from rasterize.stream.merge import finalize_sparse

    rng = np.random.default_rng(5)
    tile = Tile(3.0, -2.0, 0.4, 8.0, 4.0, 0.5)
    rows, cols = tile.shape
    for trial in range(30):
        params = RasterConfig(int(rng.integers(1, 4)), int(rng.integers(1, 4)))
        hist = np.zeros(rows * cols * SLOTS, np.uint32)
        k = int(rng.integers(0, 300)) if trial else 0  # trial 0: an empty tile
        idx = rng.integers(0, rows * cols, k) * SLOTS + rng.integers(0, SLOTS, k)
        np.add.at(hist, idx, rng.integers(1, 3, k).astype(np.uint32))  # small counts: many ties
        parts = []  # the same sums as partials of three tasks that overlap
        for sel in np.array_split(rng.permutation(k), 3):
            p = np.zeros_like(hist)
            np.add.at(p, idx[sel], 1)
            nz = np.flatnonzero(p)
            parts.append((nz.astype(np.int32), p[nz]))
        hist = np.zeros_like(hist)
        for nz, v in parts:
            hist[nz] += v
        exp = finalize(hist, tile, params)
        for got in (finalize_sparse(tile, hist, params), finalize_sparse(tile, parts, params)):
            for name in ARRAYS:
                a, b = getattr(got, name), getattr(exp, name)
                assert a.dtype == b.dtype and np.array_equal(a, b), (trial, name)
            assert (got.num_in_tile, got.tile, got.params) == (exp.num_in_tile, exp.tile, exp.params)


def test_rasterizer_does_not_import_torch():
    """The many-tile path and its worker processes stay numpy-only (torch costs ~1 s and ~230 MB per process)."""
    code = "import sys, rasterize.stream.pipeline, rasterize.output, rasterize.cli; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_grid_candidates_hold_every_kept_point():
    from rasterize.core import cell_keys
    from rasterize.stream.index import TileGrid

    rng = np.random.default_rng(9)
    tiles = [
        Tile(
            float(rng.uniform(0, 200)),
            float(rng.uniform(0, 200)),
            float(rng.uniform(-4, 4)),
            float(rng.choice([8.0, 64.0])),
            float(rng.choice([4.0, 16.0])),
            0.5,
        )
        for _ in range(60)
    ]
    grid = TileGrid.build(tiles)
    # points inside the tiles, many of them on cell edges and corners of the tile (exact multiples of 0.5)
    pts = []
    for t in tiles:
        u = np.concatenate(
            [
                rng.uniform(-t.length / 2, t.length / 2, 400),
                np.round(rng.uniform(-t.length / 2, t.length / 2, 200) * 2) / 2,
            ]
        )
        v = np.concatenate(
            [rng.uniform(-t.width / 2, t.width / 2, 400), np.round(rng.uniform(-t.width / 2, t.width / 2, 200) * 2) / 2]
        )
        pts.append(t.tile_to_world(np.column_stack([u, v])))
    xy = np.concatenate(pts + [rng.uniform(-20, 220, (5000, 2))])
    xyz = np.column_stack([xy, np.zeros(len(xy))])
    xyz[:3] = [np.nan, 0, 0], [np.inf, 5, 0], [-1e12, 1e12, 0]  # off-grid points land in the empty frame
    cands = grid.candidates(xyz)
    for i, t in enumerate(tiles):
        with np.errstate(invalid="ignore"):  # the inf point
            _, keep = cell_keys(xyz, t)
        got = cands.get(i, np.zeros(0, np.int64))
        assert np.all(np.diff(got) > 0) and np.isin(np.flatnonzero(keep), got).all(), i
        assert len(got) < 3 * max(np.count_nonzero(keep), 1)  # and not much more than the tile itself
