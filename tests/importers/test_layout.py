"""Tile layout of an imported capture: tiles along the trajectory, area-disjoint splits, query pairing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from helpers.layout_blocks import plan_blocks
from snapseg.app.cli import main
from snapseg.data.capture import Capture, read_capture, write_capture
from snapseg.data.dataset import CameraSpec, DatasetReader, View
from snapseg.data.pointio import write_points_npz
from snapseg.geo.georef import Georef
from snapseg.geo.tiles import Tile
from snapseg.importers.layout import (
    LayoutConfig,
    choose_layout,
    distance_to_tile,
    lay_out,
    min_tiles,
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
    reader = lay_out(tmp_path, cap, LayoutConfig(query_every=4, block=256.0))  # kept: one block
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


# --- small captures: a shorter block so that every split gets a tile (docs/import.md, Layout) ----------------
def _line(n_tiles: int) -> list[View]:
    """A straight drive along +x whose stations (every 32 m) give ``n_tiles`` tiles at x = 0, 32, ..."""
    return [_view(f"f{i:04d}", 2.0 * i, 0.0, 0.0, float(i)) for i in range(16 * (n_tiles - 1) + 1)]


def _by_split(blocks) -> dict[str, list[float]]:
    return {s: sorted(t.cx for b in blocks if b.split == s for t in b.tiles) for s in ("train", "val", "test")}


def test_six_tiles_get_one_tile_blocks_and_the_next_seed(tmp_path):
    """Six tiles at x = 0, 32, ..., 160 (64 m tiles: each overlaps its neighbours only). By hand:
    - blocks of 5, 4 or 3 tiles make 2 blocks: both train (largest remainders of 1.6, 0.2, 0.2);
    - blocks of 2 tiles (3 blocks, one per split) keep one train tile at best: the train block loses the
      tile next to a later split's block (seed 0: permutation [2, 0, 1] puts val, test, train along x:
      val keeps x=0, test 64 and 96, train 160);
    - blocks of 1 tile: 6 blocks, counts 4, 1, 1. Seed 0 (permutation [3, 2, 5, 4, 0, 1]) puts val at
      x=0 next to test at x=32: val is dropped. Seed 1 (permutation [4, 0, 2, 1, 5, 3]) gives block 4 -> train,
      0 -> train, 2 -> train, 1 -> train, 5 -> val, 3 -> test: along x t t t TEST t VAL; the train tiles at 64
      and 128 touch the test tile, val at 160 touches only train: train keeps 0 and 32.
    With counts 4, 1, 1 no draw keeps more than 2 train tiles (val and test each cost the train tiles beside
    them, and must not touch each other), so the rule (the most train tiles, then the longer block, then
    the first seed) takes blocks of 32 m with seed 1."""
    assert [int(v) for v in np.random.default_rng(1).permutation(6)] == [4, 0, 2, 1, 5, 3]
    used, blocks, notes = choose_layout(_line(6), LayoutConfig())
    assert (used.block, used.seed) == (32.0, 1)
    assert _by_split(blocks) == {"train": [0.0, 32.0], "val": [160.0], "test": [96.0]}
    assert notes[0] == (
        "small capture: 256 m blocks leave no val or test split; laid out in blocks of 32 m instead "
        "(--block 32 --fractions 0.8,0.1,0.1 --seed 1 reproduces it)"
    )
    # the flags of the note reproduce it
    again = plan_blocks(_line(6), LayoutConfig(block=32.0, seed=1))[0]
    assert _by_split(again) == _by_split(blocks)


def test_explicit_block_is_kept_with_a_suggestion(tmp_path):
    blocks, notes = plan_blocks(_line(6), LayoutConfig(block=256.0))
    assert _by_split(blocks) == {"train": [0.0, 32.0, 64.0, 96.0, 128.0, 160.0], "val": [], "test": []}
    assert notes == [
        "--block 256: 256 m blocks leave no val or test split (pretrain has no validation loss, localize takes "
        "the train queries, finetune cannot score); --block 32 --fractions 0.8,0.1,0.1 --seed 1 would give "
        "train, val and test"
    ]


def test_below_the_minimum_lays_out_what_serves_best_and_says_which_stages_lack_a_split(tmp_path):
    """Four tiles at x = 0, 32, 64, 96 cannot hold three splits (5 needed). The best layout keeps train and
    one more split: blocks of one tile, counts 2, 1, 1; seed 3 (permutation [3, 2, 1, 0]) gives block 3 ->
    train, 2 -> train, 1 -> val, 0 -> test: along x TEST VAL t t. Val at 32 touches test at 0 and is dropped;
    train at 64 then overlaps nothing later (test at 0 is 64 m away: edges touch): train keeps 64 and 96.
    (Seeds 0-2 keep at most one train tile beside a second split.)"""
    opt = LayoutConfig()
    assert min_tiles(opt) == 5 and min_tiles(LayoutConfig(spacing=64.0)) == 3
    assert [int(v) for v in np.random.default_rng(3).permutation(4)] == [3, 2, 1, 0]
    used, blocks, notes = choose_layout(_line(4), opt)
    assert (used.block, used.seed) == (32.0, 3)
    assert _by_split(blocks) == {"train": [64.0, 96.0], "val": [], "test": [0.0]}
    assert notes[0] == (
        "small capture: 256 m blocks leave no val or test split; laid out in blocks of 32 m instead (--block 32 "
        "--fractions 0.8,0.1,0.1 --seed 3 reproduces it); still no val split: pretrain has no validation loss, "
        "finetune calibrates on the train tiles"
    )
    # one tile: nothing better than what exists
    blocks, notes = plan_blocks(_line(1), opt)
    assert _by_split(blocks)["train"] == [0.0] and notes == [
        "small capture: 256 m blocks leave no val or test split (1 tiles, fewer than the 5 that give train, "
        "val and test without overlap): pretrain has no validation loss, localize takes the train queries, "
        "finetune cannot score"
    ]
    # without overlap (spacing = tile length) 3 tiles are enough: one per split
    views = [_view(f"f{i:04d}", 2.0 * i, 0.0, 0.0, float(i)) for i in range(65)]  # 128 m: x = 0, 64, 128
    used, blocks, _ = choose_layout(views, LayoutConfig(spacing=64.0))
    assert used.block == 64.0 and all(len(v) == 1 for v in _by_split(blocks).values())


def test_large_capture_keeps_the_requested_block(tmp_path):
    used, blocks, notes = choose_layout(_line(19), LayoutConfig())  # the 598 m road above: 3 blocks of 256 m
    assert used.block == 256.0 and used.seed == 0 and not any("small capture" in n for n in notes)
    assert all(_by_split(blocks).values())


def _curve(n_tiles: int, radius: float = 150.0) -> list[View]:
    """A drive along a quarter circle of ``radius`` m (then straight on) long enough for ``n_tiles`` stations."""
    views = []
    for i in range(16 * (n_tiles - 1) + 2):
        s = 2.0 * i
        a = min(s / radius, math.pi / 2)
        if s <= radius * math.pi / 2:
            x, y = radius * math.sin(a), radius * (1 - math.cos(a))
        else:
            x, y = radius, radius + s - radius * math.pi / 2
        views.append(_view(f"f{i:04d}", x, y, a, float(i)))
    return views


@pytest.mark.parametrize("shape,n_tiles", [("line", 6), ("curve", 7), ("curve", 8)])
def test_small_import_gets_three_disjoint_splits(tmp_path, capsys, shape, n_tiles):
    """`snapseg layout` of a 6-8 tile drive: train, val and test non-empty, no tile of one split overlapping a
    tile of another, and dataset.json records the block and seed that reproduce it. (On a curve a tile also
    overlaps the one two stations on, on its inner side: 7 tiles are needed there.)"""
    views = _line(n_tiles) if shape == "line" else _curve(n_tiles)
    assert len(plan_blocks(views, LayoutConfig(block=1e6))[0][0].tiles) == n_tiles
    write_capture(tmp_path, _capture(tmp_path, views))
    assert main(["layout", "--data", str(tmp_path)]) == 0
    assert "small capture: 256 m blocks leave no val or test split; laid out in blocks of" in capsys.readouterr().err
    reader = DatasetReader(tmp_path)
    tiles = {s: [t.tile for g in reader.segments(s) for t in g.tiles] for s in ("train", "val", "test")}
    assert all(tiles.values()), {s: len(v) for s, v in tiles.items()}
    for a, b in (("train", "val"), ("train", "test"), ("val", "test")):
        assert not any(rectangles_intersect(p, q) for p in tiles[a] for q in tiles[b])
    layout = json.loads((tmp_path / "dataset.json").read_text())["layout"]
    again = plan_blocks(views, LayoutConfig(block=layout["block"], seed=layout["seed"]))[0]
    assert sorted((b.split, t.cx, t.cy) for b in again for t in b.tiles) == sorted(
        (s, t.cx, t.cy) for s, v in tiles.items() for t in v
    )


def test_imported_points_survive_a_relayout(tmp_path, capsys):
    """`snapseg import points` records the file in capture.json; `snapseg layout` re-attaches it to the new
    segments whose tiles hold its points, and to no other."""
    views = [_view(f"f{i:03d}", 2.0 * i, 0.0, 0.0, float(i)) for i in range(300)]  # 598 m along +x
    write_capture(tmp_path, _capture(tmp_path, views))
    assert main(["layout", "--data", str(tmp_path)]) == 0
    xyz = np.column_stack([np.linspace(500.0, 520.0, 50), np.zeros(50), np.full(50, 0.5)])  # x 500..520 only
    npz = tmp_path.parent / f"{tmp_path.name}-scan.npz"  # outside the dataset: recorded absolute
    write_points_npz(npz, xyz, np.full(50, 11))
    assert main(["import", "points", str(npz), "--data", str(tmp_path), "--classes", "asprs"]) == 0
    assert "recorded in capture.json" in capsys.readouterr().out
    (rec,) = read_capture(tmp_path).imported_points
    assert (rec.file, rec.kind, rec.class_map) == (str(npz.resolve()), "lidar", "asprs")

    assert main(["layout", "--data", str(tmp_path), "--spacing", "16", "--block", "64"]) == 0
    reader = DatasetReader(tmp_path)
    expect = {s.id for s in reader.segments() if any(distance_to_tile(t.tile, xyz[:, :2]).min() == 0 for t in s.tiles)}
    have = {s.id for s in reader.segments() if any(p.file == str(npz.resolve()) for p in s.points)}
    assert expect and have == expect and len(reader.segments()) > len(expect)
    # a recorded file that has gone stops the layout with one line, nothing rewritten
    before = (tmp_path / "dataset.json").read_bytes()
    npz.unlink()
    assert main(["layout", "--data", str(tmp_path), "--block", "128"]) == 2
    assert "does not exist" in capsys.readouterr().err and (tmp_path / "dataset.json").read_bytes() == before


@pytest.mark.slow
def test_tiny_city_capture_gets_every_split_with_queries(tmp_path, capsys):
    """The tiny synthetic city (2 streets, 3 captures each) as a capture: every view and the point files, laid
    out afresh by `snapseg layout`. The default 256 m blocks give no train split; the shorter block gives
    train, val and test tiles, each with queries, no tile of one split overlapping a tile of another."""
    from dataclasses import replace

    from snapseg.synth import generate

    root = generate(tmp_path / "mine", preset="tiny", segments=2, seed=0)
    city = DatasetReader(root)
    views = {v.id: v for s in city.segments() for v in s.views} | {q.view.id: q.view for q in city.queries()}
    points = {p.id: p for s in city.segments() for p in s.points}
    (root / "segments").rename(root / "imported")  # where an importer would have put the images

    def moved(path: str) -> str:
        return path.replace("segments/", "imported/", 1) if path.startswith("segments/") else path

    views = [replace(v, image=moved(v.image), class_image=None, depth_image=None) for v in views.values()]
    points = [replace(p, file=moved(p.file)) for p in points.values()]
    write_capture(root, Capture("mine", "synth", city.georef, views, points))
    assert main(["layout", "--data", str(root)]) == 0
    assert "leave no train split; laid out in blocks of" in capsys.readouterr().err
    reader = DatasetReader(root)
    tiles = {s: [t.tile for g in reader.segments(s) for t in g.tiles] for s in ("train", "val", "test")}
    queries = {s: [q for q in reader.queries() if reader.split_of(q.segment) == s] for s in tiles}
    assert all(tiles.values()) and all(queries.values())
    for a, b in (("train", "val"), ("train", "test"), ("val", "test")):
        assert not any(rectangles_intersect(p, q) for p in tiles[a] for q in tiles[b])
