"""Georeferenced datasets: CRS + float64 origin in dataset.json, LAS files in CRS coordinates, poses in CRS."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import laspy
import numpy as np
import pyproj
import pytest

from snapseg.app.cli import main
from snapseg.data.dataset import DatasetReader, DatasetWriter, PointCloud, Segment, TileRecord
from snapseg.geo.georef import Georef, parse_crs, parse_georef
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError

ORIGIN = (500000.0, 5800000.0, 40.0)  # a UTM northing where float32 steps are 0.5 m


def test_local_frame_keeps_centimetres_that_float32_crs_coordinates_lose():
    g = Georef("EPSG:32633", ORIGIN)
    p = np.array([[500012.34, 5800056.78, 41.0]])
    local = g.to_local(p)
    np.testing.assert_allclose(local, [[12.34, 56.78, 1.0]], atol=1e-9)
    assert abs(float(np.float32(local[0, 1])) - 56.78) < 1e-5  # local metres survive float32
    assert abs(float(np.float32(p[0, 1])) - p[0, 1]) > 0.1  # CRS northings do not
    np.testing.assert_allclose(g.to_crs(local), p, atol=1e-9)


def test_parse_crs_refuses_geographic_and_garbage():
    assert parse_crs("EPSG:32633", "x").to_epsg() == 32633
    with pytest.raises(InputError, match="not projected"):
        parse_crs("EPSG:4326", "x")
    with pytest.raises(InputError, match="not a CRS"):
        parse_crs("EPSG:999999", "x")


def test_dataset_json_georef_round_trip_and_bad_values(tmp_path):
    g = parse_georef({"crs": "EPSG:32633", "origin": [1.5, 2.5]}, "f")
    assert g == Georef("EPSG:32633", (1.5, 2.5, 0.0))
    for bad in ({"crs": 32633}, {"origin": [1.0]}, {"origin": [1.0, float("nan")]}, {"origin": [True, 1.0]}):
        with pytest.raises(InputError):
            parse_georef(bad, "f")
    _dataset(tmp_path, [])
    assert DatasetReader(tmp_path).georef == Georef("EPSG:32633", ORIGIN)


def _dataset(root, points: list[PointCloud], crs: str = "EPSG:32633") -> Tile:
    """One segment, one 8 x 4 m tile at local (10, 20) rotated by 30 degrees, cell 1 m."""
    tile = Tile(10.0, 20.0, math.radians(30), 8.0, 4.0, 1.0)
    w = DatasetWriter(root, "geo")
    w.write_segment(Segment("s", "train", [], [TileRecord("t", tile)], [], points))
    w.write_index({"train": ["s"]}, georef=Georef(crs, ORIGIN))
    return tile


def _las(path, xyz, cls, crs):
    h = laspy.LasHeader(point_format=6, version="1.4")
    h.scales, h.offsets = [0.001] * 3, [ORIGIN[0], ORIGIN[1], 0.0]
    h.add_crs(pyproj.CRS(crs))
    las = laspy.LasData(h)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.classification = cls.astype(np.uint8)
    las.write(path)


def test_dataset_las_in_crs_coordinates_lands_in_the_local_cell(tmp_path):
    tile = _dataset(tmp_path, [PointCloud("p", "pts.laz", class_map="asprs")])
    # a building point (ASPRS 6) at tile-frame (2.5, 1.5): cell row 3 (y in [1, 2)), col 6 (x in [2, 3))
    local = tile.tile_to_world(np.array([[2.5, 1.5]]))[0]
    crs_xyz = np.array([[local[0] + ORIGIN[0], local[1] + ORIGIN[1], 45.0]])
    _las(tmp_path / "pts.laz", crs_xyz, np.array([6]), "EPSG:32633")
    assert main(["rasterize", "--data", str(tmp_path), "--out", str(tmp_path / "rasters")]) == 0
    r = np.load(tmp_path / "rasters" / "s" / "t.npz")
    assert r["observed"].sum() == 1 and r["observed"][3, 6] and r["surface"][3, 6] == 3  # building


def test_dataset_las_in_another_crs_is_refused(tmp_path, capsys):
    _dataset(tmp_path, [PointCloud("p", "pts.laz", class_map="asprs")])
    _las(tmp_path / "pts.laz", np.array([[ORIGIN[0], ORIGIN[1], 0.0]]), np.array([2]), "EPSG:32632")
    assert main(["rasterize", "--data", str(tmp_path), "--out", str(tmp_path / "rasters")]) == 2
    err = capsys.readouterr().err
    assert "pts.laz" in err and "differs from the dataset's" in err and len(err.strip().splitlines()) == 1
    assert not list(tmp_path.glob("rasters/**/*.npz"))


def test_localization_poses_written_in_crs(tmp_path):
    from localize.report import poses_crs_csv

    _dataset(tmp_path, [])
    reader = DatasetReader(tmp_path)
    # predicted at tile-frame (1, 0) heading along the tile's +x (30 deg CCW from east = 60 deg from north)
    rec = SimpleNamespace(
        query="q",
        solver="ransac",
        modality="multi",
        mapper="trained",
        segment="s",
        tile="t",
        pred_x=1.0,
        pred_y=0.0,
        pred_yaw_deg=0.0,
        gt_x=0.0,
        gt_y=2.0,
        gt_yaw_deg=90.0,
    )
    rows = poses_crs_csv([rec], reader).splitlines()
    head, row = rows[0].split(","), rows[1].split(",")
    vals = dict(zip(head, row))
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    assert float(vals["easting"]) == pytest.approx(ORIGIN[0] + 10 + c, abs=1e-3)
    assert float(vals["northing"]) == pytest.approx(ORIGIN[1] + 20 + s, abs=1e-3)
    assert float(vals["heading_deg"]) == pytest.approx(60.0, abs=1e-3)
    assert float(vals["gt_easting"]) == pytest.approx(ORIGIN[0] + 10 - 2 * s, abs=1e-3)
    assert float(vals["gt_northing"]) == pytest.approx(ORIGIN[1] + 20 + 2 * c, abs=1e-3)
    assert float(vals["gt_heading_deg"]) == pytest.approx(330.0, abs=1e-3)  # 120 deg CCW from east
    assert json.loads((tmp_path / "dataset.json").read_text())["origin"] == list(ORIGIN)
