"""Dataset folder: writer -> reader round trip, torch datasets, every bad-input error, atomic writes."""

from __future__ import annotations

import json
import math
import os
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from helpers.datasets import QueryDataset, SegmentDataset
from snapseg.data.dataset import DatasetReader, DatasetWriter, Segment, TileRecord
from snapseg.data.images import write_image
from snapseg.data.pointio import read_labelled_points
from snapseg.geo.tiles import Tile
from snapseg.infra.atomic import atomic_dir, atomic_path, save_npz, write_json
from snapseg.infra.errors import InputError, OutputError

SEG = "segments/seg0/segment.json"


def load(root: Path, rel: str):
    return json.loads((root / rel).read_text())


def save(root: Path, rel: str, doc) -> None:
    (root / rel).write_text(json.dumps(doc))  # json.dumps writes NaN for float("nan"), as a user's tool may


# --- round trip -----------------------------------------------------------------------------------
def test_writer_reader_round_trip(tiny_dataset):
    reader = DatasetReader(tiny_dataset)
    reader.validate()
    assert reader.name == "tiny"
    assert reader.splits == {"train": ["seg0"], "val": [], "test": []}
    seg = reader.segment("seg0")
    assert (seg.id, seg.split, seg.meta) == ("seg0", "train", {"source": "tests/conftest.py"})
    v0, v1 = seg.views
    assert (v0.id, v0.image, v0.platform, v0.sequence, v0.capture, v0.time) == (
        "v0",
        "images/v0.png",
        "car",
        "cap0",
        "cap0",
        1.6e9,
    )
    assert (v1.platform, v1.time) == ("backpack", 1.6e9 + 1.5)
    assert v0.world_T_cam.dtype == np.float64
    np.testing.assert_array_equal(v0.world_T_cam[:3, 3], [-2.0, 0.0, 1.5])
    np.testing.assert_array_equal(v0.world_T_cam[:3, 2], [1.0, 0.0, 0.0])  # optical axis along world +x
    c = v1.camera
    assert (c.model, c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.max_fov_deg) == (
        "pinhole",
        32,
        24,
        22.0,
        21.0,
        16.5,
        11.5,
        120.0,
    )
    assert c.dist == [-0.1, 0.01, 0.001, -0.001, 0.0]
    assert seg.tile("t0").tile == Tile(0.5, -0.2, 0.3, 6.4, 1.6, 0.2, -1.0, 3.0)
    (a,) = seg.aerial
    assert (a.id, a.image, tuple(a.origin), a.gsd, a.time) == ("a0", "aerial/a0.png", (-4.0, 3.0), 0.2, 1.5e9)
    (p,) = seg.points
    assert (p.id, p.file, p.kind, p.class_map, p.label_attribute) == (
        "lidar",
        "points/lidar.npz",
        "lidar",
        "snapseg",
        "labels",
    )
    xyz, labels = read_labelled_points(reader.path(p.file))
    assert xyz.shape == (50, 3) and labels.tolist() == (np.arange(50) % 15).tolist()
    q0, q1 = reader.queries()
    assert (q0.id, q0.segment, q0.tile, q0.view.platform) == ("q0", "seg0", "t0", "car")
    assert (q1.id, q1.view.camera.dist) == ("q1", [-0.1, 0.01, 0.001, -0.001, 0.0])
    # parsing is lossless: records re-serialise to the bytes on disk
    assert seg.to_dict() == load(tiny_dataset, SEG)
    assert reader.raster_path("seg0", "t0") == tiny_dataset / "rasters" / "seg0" / "t0.npz"


def test_round_trip_of_tiles_with_partial_height_ranges(tmp_path):
    tiles = [
        TileRecord("low", Tile(0.0, 0.0, 0.0, 2.0, 1.0, 0.5, z_min=-2.0)),
        TileRecord("high", Tile(0.0, 0.0, 0.0, 2.0, 1.0, 0.5, z_max=4.0)),
        TileRecord("all", Tile(0.0, 0.0, 0.0, 2.0, 1.0, 0.5)),
    ]
    writer = DatasetWriter(tmp_path)
    writer.write_segment(Segment("s", "val", [], tiles))
    writer.write_index({"val": ["s"]})
    got = DatasetReader(tmp_path).segment("s").tiles
    assert [t.tile for t in got] == [t.tile for t in tiles]


def test_segment_and_query_datasets_give_tensors(tiny_dataset):
    reader = DatasetReader(tiny_dataset)
    segs = SegmentDataset(reader, "train")
    assert len(segs) == 1 and len(SegmentDataset(reader, "val")) == 0 and len(SegmentDataset(reader)) == 1
    seg, views, aerial = segs[0]
    assert seg.id == "seg0" and len(views) == 2
    assert views.images.shape == (2, 3, 24, 32) and views.images.dtype == torch.float32
    assert views.cameras.shape == (2,) and views.cameras.model == "pinhole"
    assert views.world_T_cam.shape == (2,) and views.world_T_cam.R.dtype == torch.float32
    assert views.times.dtype == torch.float64 and views.times.tolist() == [1.6e9, 1.6e9 + 1.5]
    torch.testing.assert_close(views.world_T_cam.t[0], torch.tensor([-2.0, 0.0, 1.5]))
    bgr = cv2.imread(str(tiny_dataset / "images" / "v1.png"))
    torch.testing.assert_close(views.images[1], torch.from_numpy(bgr[..., ::-1].copy()).permute(2, 0, 1) / 255)
    assert aerial.image.shape == (3, 30, 40) and tuple(aerial.origin) == (-4.0, 3.0) and aerial.gsd == 0.2
    queries = QueryDataset(reader, "train")
    assert len(queries) == 2 and len(QueryDataset(reader, "test")) == 0
    q, qv = queries[1]
    assert q.id == "q1" and qv.images.shape == (1, 3, 24, 32) and qv.cameras.shape == (1,)
    torch.testing.assert_close(qv.cameras.dist[0], torch.tensor([-0.1, 0.01, 0.001, -0.001, 0.0]))


def test_image_problems_at_load_time(tiny_dataset):
    reader = DatasetReader(tiny_dataset)
    write_image(tiny_dataset / "images" / "v1.png", np.zeros((10, 12, 3), np.uint8))
    with pytest.raises(InputError, match=r"v1\.png: image is 12x10 but its camera says 32x24"):
        SegmentDataset(reader)[0]
    (tiny_dataset / "images" / "v1.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match=r"v1\.png: not a readable image"):
        SegmentDataset(reader)[0]


def test_views_of_mixed_camera_models_are_refused(tiny_dataset):
    doc = load(tiny_dataset, SEG)
    doc["views"][1]["camera"] |= {"model": "fisheye", "dist": [0.0] * 4}
    save(tiny_dataset, SEG, doc)
    with pytest.raises(InputError, match="segment seg0: .*camera model.*fisheye, pinhole"):
        SegmentDataset(DatasetReader(tiny_dataset))[0]


# --- every bad input names its file and field --------------------------------------------------------
def _seg(edit):
    """A case that edits segment.json: ``edit(doc, root)``."""

    def apply(root: Path):
        doc = load(root, SEG)
        edit(doc, root)
        save(root, SEG, doc)

    return apply


def _index(edit):
    def apply(root: Path):
        doc = load(root, "dataset.json")
        edit(doc)
        save(root, "dataset.json", doc)

    return apply


def _query_line(n: int, edit):
    def apply(root: Path):
        lines = (root / "queries.jsonl").read_text().splitlines()
        d = json.loads(lines[n - 1])
        edit(d)
        lines[n - 1] = json.dumps(d)
        (root / "queries.jsonl").write_text("\n".join(lines) + "\n")

    return apply


def _outside_file(root: Path) -> Path:
    p = root.parent / "outside.png"
    p.write_bytes((root / "images" / "v0.png").read_bytes())
    return p


def _symlink_out(doc, root):
    (root / "images" / "link.png").symlink_to(_outside_file(root))
    doc["views"][0]["image"] = "images/link.png"


def _set(path: list, value):
    """Edit setting doc[path[0]][path[1]]... = value."""

    def edit(doc, *_):
        for k in path[:-1]:
            doc = doc[k]
        doc[path[-1]] = value

    return edit


def _delete(path: list):
    def edit(doc, *_):
        for k in path[:-1]:
            doc = doc[k]
        del doc[path[-1]]

    return edit


V0 = ["views", 0]
CAM0 = ["views", 0, "camera"]
BAD_INPUTS = {
    # id: (make it bad, file, field, problem)
    "missing image": (lambda root: (root / "images" / "v0.png").unlink(), SEG, "views[0][v0].image", "does not exist"),
    "non-orthonormal rotation": (
        _seg(lambda d, _: d["views"][0]["world_T_cam"][0].__setitem__(2, 1.1)),
        SEG,
        "views[0][v0].world_T_cam",
        "not orthonormal",
    ),
    "reflection": (
        _seg(lambda d, _: [r.__setitem__(0, -r[0]) for r in d["views"][0]["world_T_cam"]]),
        SEG,
        "views[0][v0].world_T_cam",
        "determinant +1",
    ),
    "bad last pose row": (
        _seg(_set(V0 + ["world_T_cam", 3], [0, 0, 1, 1])),
        SEG,
        "views[0][v0].world_T_cam",
        "last row",
    ),
    "NaN intrinsics": (_seg(_set(CAM0 + ["fx"], math.nan)), SEG, "views[0][v0].camera.fx", "must be finite"),
    "infinite distortion": (
        _seg(_set(CAM0 + ["dist", 0], math.inf)),
        SEG,
        "views[0][v0].camera.dist",
        "must be finite",
    ),
    "NaN pose": (
        _seg(_set(V0 + ["world_T_cam", 1, 3], math.nan)),
        SEG,
        "views[0][v0].world_T_cam[1]",
        "must be finite",
    ),
    "wrong type (str for int)": (
        _seg(_set(CAM0 + ["width"], "32")),
        SEG,
        "views[0][v0].camera.width",
        "expected int, got str",
    ),
    "wrong type (bool for float)": (
        _seg(_set(["views", 1, "time"], True)),
        SEG,
        "views[1][v1].time",
        "expected float, got bool",
    ),
    "wrong type (float for int)": (
        _seg(_set(CAM0 + ["height"], 24.5)),
        SEG,
        "views[0][v0].camera.height",
        "expected int, got float",
    ),
    "view not an object": (_seg(_set(["views", 1], "v1")), SEG, "views[1]", "expected an object"),
    "missing field": (_seg(_delete(V0 + ["time"])), SEG, "views[0][v0].time", "missing field"),
    "unknown camera model": (
        _seg(_set(CAM0 + ["model"], "orthographic")),
        SEG,
        "views[0][v0].camera.model",
        "unknown camera model",
    ),
    "wrong distortion count": (
        _seg(_set(CAM0 + ["dist"], [0.1, 0.0])),
        SEG,
        "views[0][v0].camera.dist",
        "needs 5 coefficients",
    ),
    "negative focal length": (_seg(_set(CAM0 + ["fy"], -20.0)), SEG, "views[0][v0].camera", "must be positive"),
    "unknown platform": (_seg(_set(V0 + ["platform"], "bicycle")), SEG, "views[0][v0].platform", "'bicycle'"),
    "path escaping with ..": (
        _seg(lambda d, root: (_outside_file(root), d["views"][0].__setitem__("image", "../outside.png"))),
        SEG,
        "views[0][v0].image",
        "escapes the dataset folder",
    ),
    "absolute path": (
        _seg(lambda d, root: d["views"][0].__setitem__("image", str(_outside_file(root)))),
        SEG,
        "views[0][v0].image",
        "escapes the dataset folder",
    ),
    "symlink escaping": (_seg(_symlink_out), SEG, "views[0][v0].image", "escapes the dataset folder"),
    "duplicate view id": (_seg(_set(["views", 1, "id"], "v0")), SEG, "views", "duplicate id 'v0'"),
    "tile not whole cells": (_seg(_set(["tiles", 0, "length"], 6.3)), SEG, "tiles[0][t0]", "whole number"),
    "tile id escaping": (_seg(_set(["tiles", 0, "id"], "../t0")), SEG, "tiles[0][../t0].id", "plain file name"),
    "no tiles": (_seg(_set(["tiles"], [])), SEG, "tiles", "at least one tile"),
    "negative gsd": (_seg(_set(["aerial", 0, "gsd"], -0.2)), SEG, "aerial[0][a0].gsd", "must be positive"),
    "missing aerial image": (
        lambda root: (root / "aerial" / "a0.png").unlink(),
        SEG,
        "aerial[0][a0].image",
        "does not exist",
    ),
    "unknown point kind": (_seg(_set(["points", 0, "kind"], "radar")), SEG, "points[0][lidar].kind", "'radar'"),
    "unknown class map": (
        _seg(_set(["points", 0, "class_map"], "cityscapes")),
        SEG,
        "points[0][lidar].class_map",
        "unknown class map 'cityscapes'",
    ),
    "missing class map file": (
        _seg(_set(["points", 0, "class_map"], "maps/mine.json")),
        SEG,
        "points[0][lidar].class_map",
        "does not exist",
    ),
    "segment id mismatch": (_seg(_set(["id"], "seg1")), SEG, "segment.id", "folder name"),
    "split mismatch": (_seg(_set(["split"], "val")), SEG, "segment.split", "differs from dataset.json"),
    "malformed segment JSON": (
        lambda root: (root / SEG).write_text('{"id": "seg0", "views": ['),
        SEG,
        "",
        "not valid JSON",
    ),
    "unknown version": (_index(_set(["version"], 2)), "dataset.json", "dataset.version", "unknown version 2"),
    "unknown format": (_index(_set(["format"], "kitti")), "dataset.json", "dataset.format", "'kitti'"),
    "unknown split": (_index(_set(["splits", "holdout"], [])), "dataset.json", "dataset.splits", "'holdout'"),
    "segment id escaping": (
        _index(_set(["splits", "train"], ["../seg0"])),
        "dataset.json",
        "dataset.splits.train",
        "plain file name",
    ),
    "missing segment": (_index(_set(["splits", "val"], ["seg1"])), "segments/seg1/segment.json", "", "does not exist"),
    "malformed dataset JSON": (
        lambda root: (root / "dataset.json").write_text("{'format': 1}"),
        "dataset.json",
        "",
        "not valid JSON",
    ),
    "missing dataset.json": (lambda root: (root / "dataset.json").unlink(), "dataset.json", "", "does not exist"),
    "malformed query line": (
        lambda root: (root / "queries.jsonl").write_text(
            (root / "queries.jsonl").read_text().splitlines()[0] + "\n{oops\n"
        ),
        "queries.jsonl",
        "line 2",
        "not valid JSON",
    ),
    "undecodable queries": (
        lambda root: (root / "queries.jsonl").write_bytes(b"\xff\xfe\x00"),
        "queries.jsonl",
        "",
        "cannot read",
    ),
    "missing query image": (
        lambda root: (root / "images" / "q1.png").unlink(),
        "queries.jsonl",
        "line 2.view[q1].image",
        "does not exist",
    ),
    "query with unknown segment": (
        _query_line(1, _set(["segment"], "seg9")),
        "queries.jsonl",
        "line 1.segment",
        "unknown segment 'seg9'",
    ),
    "query with unknown tile": (_query_line(2, _set(["tile"], "t9")), "queries.jsonl", "query q1", "unknown tile 't9'"),
    "query NaN intrinsics": (
        _query_line(1, _set(["view", "camera", "cx"], math.nan)),
        "queries.jsonl",
        "line 1.view[q0].camera.cx",
        "must be finite",
    ),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_names_file_and_field(tiny_dataset, case):
    make_bad, rel, field, problem = BAD_INPUTS[case]
    make_bad(tiny_dataset)
    with pytest.raises(InputError) as e:
        DatasetReader(tiny_dataset).validate()
    msg = str(e.value)
    assert msg.startswith(f"{tiny_dataset / rel}: "), msg
    assert f"{field}:" in msg or not field, msg
    assert problem in msg, msg
    assert "\n" not in msg


def test_json_class_map_inside_the_dataset(tiny_dataset):
    (tiny_dataset / "maps").mkdir()
    (tiny_dataset / "maps" / "mine.json").write_text('{"map": {"1": "road"}}')
    _seg(_set(["points", 0, "class_map"], "maps/mine.json"))(tiny_dataset)
    assert DatasetReader(tiny_dataset).segment("seg0").points[0].class_map == "maps/mine.json"


def test_missing_dataset_folder(tmp_path):
    with pytest.raises(InputError, match="dataset folder does not exist"):
        DatasetReader(tmp_path / "nope")


def test_check_files_false_skips_file_existence(tiny_dataset):
    (tiny_dataset / "images" / "v0.png").unlink()
    DatasetReader(tiny_dataset, check_files=False).validate()


def test_input_error_is_one_line():
    e = InputError("a/b.json", "first\nsecond   third")
    assert str(e) == "a/b.json: first second third" and e.path == "a/b.json"
    assert str(InputError(None, "no file")) == "no file"


class _BrokenItems(torch.utils.data.Dataset):
    """Item 3, the last, is a missing image: its InputError is raised inside a DataLoader worker."""

    def __len__(self) -> int:
        return 4

    def __getitem__(self, i: int) -> int:
        if i == 3:
            raise InputError("segments/s0/v3.png", "image file does not exist\n(mid-epoch)")
        return i


@pytest.mark.parametrize("cls", [InputError, OutputError])
def test_project_errors_survive_pickling(cls):
    e = pickle.loads(pickle.dumps(cls("a/b.json", "bad\nvalue")))
    assert type(e) is cls and e.path == "a/b.json" and e.problem == "bad value" and str(e) == "a/b.json: bad value"
    assert e.exit_status == (2 if cls is InputError else 1)


def test_an_input_error_in_a_dataloader_worker_reaches_the_caller_as_the_same_line():
    loader = torch.utils.data.DataLoader(_BrokenItems(), num_workers=2)
    with pytest.raises(InputError) as err:
        list(loader)
    assert str(err.value) == "segments/s0/v3.png: image file does not exist (mid-epoch)"


# --- atomic writes ---------------------------------------------------------------------------------
def test_failure_inside_atomic_path_leaves_nothing(tmp_path):
    target = tmp_path / "out" / "raster.npz"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half a file")
            raise RuntimeError("crash")
    assert list((tmp_path / "out").iterdir()) == []
    target.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"new")
            raise KeyboardInterrupt
    assert target.read_bytes() == b"old" and [p.name for p in target.parent.iterdir()] == ["raster.npz"]


def test_atomic_path_success_keeps_suffix_and_normal_permissions(tmp_path):
    target = tmp_path / "img.png"
    with atomic_path(target) as tmp:
        assert tmp.suffix == ".png" and tmp.parent == tmp_path
        tmp.write_bytes(b"x")
    assert target.read_bytes() == b"x" and len(list(tmp_path.iterdir())) == 1
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask


def test_atomic_writes_follow_the_umask_without_changing_it(tmp_path):
    old = os.umask(0o027)
    try:
        write_json(tmp_path / "a.json", {"a": 1})
        with atomic_dir(tmp_path / "d") as tmp:
            (tmp / "x").write_text("x")
        assert os.umask(0o027) == 0o027  # still the caller's
    finally:
        os.umask(old)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o640
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o750


def test_remove_temporaries_takes_only_what_killed_writers_leave(tmp_path):
    from snapseg.infra.atomic import remove_temporaries

    out = tmp_path / "out"
    (out / "sub").mkdir(parents=True)
    left = [
        out / ".raster.0a1b2c3d.tmp.npz",
        out / "sub" / ".seg.deadbeef.tmp",
        tmp_path / ".out.12345678.tmp",
        tmp_path / ".out.12345678.old.tmp",
    ]
    kept = [out / "raster.npz", out / ".hidden", out / "sub" / "notes.tmp", tmp_path / ".other.12345678.tmp"]
    for p in left[:1] + kept:
        p.write_text("x")
    for p in left[1:]:
        p.mkdir()
        (p / "f").write_text("x")
    assert remove_temporaries(out) == len(left)
    assert not any(p.exists() for p in left) and all(p.exists() for p in kept)


def test_atomic_dir(tmp_path):
    out = tmp_path / "report"
    with pytest.raises(ValueError):
        with atomic_dir(out) as tmp:
            (tmp / "a.txt").write_text("a")
            raise ValueError
    assert list(tmp_path.iterdir()) == []
    out.mkdir()
    (out / "stale.txt").write_text("old")
    with atomic_dir(out) as tmp:
        (tmp / "a.txt").write_text("a")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt"] and list(tmp_path.iterdir()) == [out]


def test_refused_writes_leave_no_file(tmp_path):
    with pytest.raises(TypeError, match="pickle"):
        save_npz(tmp_path / "x.npz", a=np.array([{"a": 1}], dtype=object))
    with pytest.raises(TypeError):
        write_json(tmp_path / "x.json", {"a": object()})
    assert list(tmp_path.iterdir()) == []


def test_write_json_is_deterministic(tmp_path):
    write_json(tmp_path / "a.json", {"b": 1, "a": [1.5, None]})
    assert (tmp_path / "a.json").read_text() == '{\n  "a": [\n    1.5,\n    null\n  ],\n  "b": 1\n}\n'
    save_npz(tmp_path / "z.npz", xyz=np.zeros((2, 3)))
    with np.load(tmp_path / "z.npz", allow_pickle=False) as z:
        assert z["xyz"].shape == (2, 3)
