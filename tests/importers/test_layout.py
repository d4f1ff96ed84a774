"""Tile layout of an imported capture: tiles along the trajectory, area-disjoint splits, query pairing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from snapseg.cli import main
from snapseg.data.capture import Capture, read_capture, write_capture
from snapseg.data.dataset import CameraSpec, DatasetReader, View
from snapseg.geo.georef import Georef
from snapseg.geo.tiles import Tile
from snapseg.importers.layout import (
    LayoutConfig,
    distance_to_tile,
    lay_out,
    plan_blocks,
    rectangles_intersect,
    stations_along,
)


def _view(vid: str, x: float, y: float, yaw: float, t: float, capture: str = "", seq: str = "a") -> View:
    """A camera at (x, y, 1.5) looking horizontally along yaw (OpenCV axes: z forward, y down)."""
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    m = np.eye(4)
    m[:3, :3] = np.column_stack([np.cross(down, fwd), down, fwd])
    m[:3, 3] = [x, y, 1.5]
    cam = CameraSpec("pinhole", 8, 6, 4.0, 4.0, 4.0, 3.0)
    return View(vid, "img.png", cam, m, t, "car", seq, capture)


def _capture(tmp_path, views, name="c") -> Capture:
    (tmp_path / "img.png").write_bytes(b"")  # existence is all the reader checks
    return Capture(name, "test", Georef("EPSG:32633", (390000.0, 5820000.0, 30.0)), views)


def test_stations_along_hand_made_polyline():
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    st = stations_along(xy, 4.0)
    expect = [(0, 0, 0), (4, 0, 0), (8, 0, 0), (10, 2, math.pi / 2), (10, 6, math.pi / 2), (10, 10, math.pi / 2)]
    np.testing.assert_allclose(st, np.array(expect, np.float64), atol=1e-12)


def test_rectangles_intersect_and_distance():
    a = Tile(0.0, 0.0, 0.0, 64.0, 16.0, 0.2)
    assert rectangles_intersect(a, Tile(63.0, 0.0, 0.0, 64.0, 16.0, 0.2))
    assert not rectangles_intersect(a, Tile(64.0, 0.0, 0.0, 64.0, 16.0, 0.2))  # touching edges only
    # rotated by 90 degrees: extends 32 m along y, 8 m along x; at x = 39.9 its left edge is at 31.9 < 32
    assert rectangles_intersect(a, Tile(39.9, 0.0, math.pi / 2, 64.0, 16.0, 0.2))
    assert not rectangles_intersect(a, Tile(40.1, 0.0, math.pi / 2, 64.0, 16.0, 0.2))
    d = distance_to_tile(a, np.array([[0.0, 0.0], [35.0, 0.0], [35.0, 12.0]]))
    np.testing.assert_allclose(d, [0.0, 3.0, 5.0])


def test_straight_road_gives_tiles_every_spacing_with_disjoint_splits(tmp_path):
    views = [_view(f"f{i:04d}", 2.0 * i, 0.0, 0.0, float(i)) for i in range(300)]  # 598 m along +x
    opt = LayoutConfig()
    blocks, _ = plan_blocks(views, opt)
    tiles = {b.split: [t for t in b.tiles] for b in blocks}
    centres = sorted(t.cx for b in blocks for t in b.tiles)
    # stations at 0, 32, ..., 576 (19); 3 blocks of 8 stations (256 m): one per split; each train/val tile
    # overlapping a tile of a later split is dropped
    assert set(tiles) == {"train", "val", "test"}
    for b in blocks:
        assert all(t.yaw == 0.0 and t.cy == 0.0 and t.length == 64.0 for t in b.tiles)
    assert all(c % 32 == 0 for c in centres)
    for early, late in (("train", "val"), ("train", "test"), ("val", "test")):
        assert not any(rectangles_intersect(a, b) for a in tiles[early] for b in tiles[late])
    kept = len(centres)
    assert 19 - 3 <= kept <= 19 - 1  # at most one tile lost at each of the two block boundaries, per side


def test_second_pass_on_same_street_is_not_tiled_twice(tmp_path):
    go = [_view(f"g{i:03d}", 2.0 * i, 0.0, 0.0, float(i), capture="day1") for i in range(100)]
    back = [_view(f"b{i:03d}", 198.0 - 2.0 * i, 0.5, math.pi, 1000.0 + i, capture="day2") for i in range(100)]
    blocks, _ = plan_blocks(go + back, LayoutConfig(block=10000.0))
    n = sum(len(b.tiles) for b in blocks)
    assert n == 7  # stations 0..192 of the first pass; the opposite pass 0.5 m aside adds none


def test_lay_out_writes_a_valid_dataset_with_queries_from_the_other_capture(tmp_path):
    go = [_view(f"g{i:03d}", 2.0 * i, 0.0, 0.0, float(i), capture="day1") for i in range(150)]
    other = [_view(f"o{i:03d}", 2.0 * i + 1.0, 1.0, 0.0, 5000.0 + i, capture="day2") for i in range(150)]
    cap = _capture(tmp_path, go + other)
    write_capture(tmp_path, cap)
    reader = lay_out(tmp_path, read_capture(tmp_path), LayoutConfig(block=100.0, seed=3))
    qs = reader.queries()
    assert qs and all(q.view.capture == "day2" for q in qs)
    map_ids = {v.id for s in reader.segments() for v in s.views}
    assert not map_ids & {q.view.id for q in qs}  # a query is never a map view
    for q in qs:  # each query's camera centre lies inside its tile
        t = reader.segment(q.segment).tile(q.tile).tile
        c = np.asarray(q.view.world_T_cam)[:2, 3]
        assert distance_to_tile(t, c[None])[0] == 0
    assert reader.georef.crs == "EPSG:32633" and reader.georef.origin == (390000.0, 5820000.0, 30.0)
    meta = json.loads((tmp_path / "dataset.json").read_text())
    assert meta["layout"]["block"] == 100.0 and meta["source"] == "test"


def test_single_capture_holds_out_every_nth_frame(tmp_path):
    views = [_view(f"f{i:03d}", 2.0 * i, 0.0, 0.0, float(i)) for i in range(40)]  # 78 m, one block
    cap = _capture(tmp_path, views)
    reader = lay_out(tmp_path, cap, LayoutConfig(query_every=4))
    qids = sorted(q.view.id for q in reader.queries())
    assert qids == [f"f{i:03d}" for i in range(3, 40, 4)]
    assert list(reader.splits) == ["train"]


def test_layout_cli_relays_out_and_removes_stale_rasters(tmp_path, capsys):
    views = [_view(f"f{i:03d}", 2.0 * i, 0.0, 0.0, float(i)) for i in range(300)]
    write_capture(tmp_path, _capture(tmp_path, views))
    assert main(["layout", "--data", str(tmp_path)]) == 0
    first = DatasetReader(tmp_path)
    n1 = sum(len(s.tiles) for s in first.segments())
    (tmp_path / "rasters" / "x").mkdir(parents=True)
    assert main(["layout", "--data", str(tmp_path), "--spacing", "16", "--block", "100"]) == 0
    cap = capsys.readouterr()
    assert "old rasters removed" in cap.err and "CRS EPSG:32633" in cap.out  # notes on stderr, results on stdout
    second = DatasetReader(tmp_path)
    assert sum(len(s.tiles) for s in second.segments()) > n1
    assert not (tmp_path / "rasters").exists()


def test_layout_refuses_bad_options_and_missing_capture(tmp_path, capsys):
    assert main(["layout", "--data", str(tmp_path)]) == 2
    assert "capture.json" in capsys.readouterr().err
    write_capture(tmp_path, _capture(tmp_path, [_view("a", 0, 0, 0, 0)]))
    assert main(["layout", "--data", str(tmp_path), "--tile-length", "64.1"]) == 2
    assert "whole number" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["layout", "--data", str(tmp_path), "--fractions", "1,2"])


def test_layout_settings_read_back_from_dataset_json(tmp_path, capsys):
    views = [_view(f"f{i:03d}", 2.0 * i, 0.0, 0.0, float(i)) for i in range(300)]
    write_capture(tmp_path, _capture(tmp_path, views))
    assert main(["layout", "--data", str(tmp_path), "--spacing", "20", "--fractions", "0.5,0.25,0.25"]) == 0
    capsys.readouterr()
    assert main(["layout", "--print-config", "--config", str(tmp_path / "dataset.json")]) == 0
    printed = capsys.readouterr().out
    assert "spacing: 20.0" in printed and "- 0.25" in printed
