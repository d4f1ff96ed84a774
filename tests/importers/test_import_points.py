"""`snapseg import points`: a hand-made NPZ and a LAS written with laspy, added to the tiny dataset, then
rasterized; the labelled cells are checked against the cells the points were placed in. Every refusal
exits 2 with one line naming the file and leaves segment.json byte for byte as it was."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from snapseg.app.cli import main
from snapseg.data.classes import CLASS_IDS, NO_SURFACE
from snapseg.data.dataset import DatasetReader, DatasetWriter
from snapseg.data.pointio import write_points_npz
from snapseg.data.rasters import load_raster
from tests.conftest import write_tiny_dataset

CRS = "EPSG:25833"
ORIGIN = (390000.0, 5820000.0, 30.0)
# (row, col) cells of tile t0 (8 x 32 cells) -> ASPRS class: 11 road, 6 building
CELLS = {(1, 2): 11, (4, 10): 6, (6, 30): 11, (3, 17): 6}


def _dataset(tmp_path: Path, crs: str | None = None) -> Path:
    """The tiny dataset without its point files; with ``crs``: in CRS with origin ORIGIN."""
    root = write_tiny_dataset(tmp_path / "ds")
    reader = DatasetReader(root)
    seg = reader.segment("seg0")
    seg.points = []
    DatasetWriter(root, reader.name).write_segment(seg)
    if crs is not None:
        meta = json.loads((root / "dataset.json").read_text())
        meta.update(crs=crs, origin=list(ORIGIN))
        (root / "dataset.json").write_text(json.dumps(meta))
    return root


def _points(root: Path, shift=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Five points near the centre of each cell of CELLS (local frame), and their ASPRS labels."""
    tile = DatasetReader(root).segment("seg0").tiles[0].tile
    centres = tile.cell_centers("world")
    rng = np.random.default_rng(1)
    xyz, labels = [], []
    for (r, c), cls in CELLS.items():
        xy = centres[r, c] + rng.uniform(-0.05, 0.05, (5, 2)) + np.asarray(shift)
        xyz.append(np.column_stack([xy, np.full(5, 0.5)]))
        labels += [cls] * 5
    return np.concatenate(xyz), np.asarray(labels)


def _write_las(path: Path, xyz: np.ndarray, labels: np.ndarray, crs: str | None) -> Path:
    import laspy
    from pyproj import CRS as PyCRS

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor(xyz.min(axis=0))
    if crs is not None:
        header.add_crs(PyCRS.from_user_input(crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.classification = labels.astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    las.write(path)
    return path


def _check_rasters(capsys, root: Path) -> None:
    assert main(["rasterize", "--data", str(root)]) == 0, capsys.readouterr().err
    raster = load_raster(DatasetReader(root).raster_path("seg0", "t0"))
    want = np.full(raster.surface.shape, NO_SURFACE, np.uint8)
    for (r, c), cls in CELLS.items():
        want[r, c] = CLASS_IDS["road" if cls == 11 else "building"]
    np.testing.assert_array_equal(raster.surface, want)


def test_npz_outside_the_dataset(tmp_path, capsys):
    root = _dataset(tmp_path)
    xyz, labels = _points(root)
    npz = tmp_path / "elsewhere" / "scan.npz"
    write_points_npz(npz, xyz, labels)
    rc = main(["import", "points", str(npz), "--data", str(root), "--classes", "asprs"])
    out = capsys.readouterr().out
    assert rc == 0 and "added to 1 of 1 segments: seg0" in out
    (rec,) = DatasetReader(root).segment("seg0").points
    assert (rec.id, rec.file, rec.kind, rec.class_map) == ("scan", str(npz.resolve()), "lidar", "asprs")
    assert Path(rec.file).is_absolute()
    _check_rasters(capsys, root)


def test_las_inside_the_dataset_with_crs(tmp_path, capsys):
    root = _dataset(tmp_path, CRS)
    xyz, labels = _points(root)
    las = _write_las(root / "lidar" / "street.las", xyz + np.asarray(ORIGIN), labels, CRS)
    before = (root / "dataset.json").read_bytes()
    rc = main(["import", "points", str(las), "--data", str(root), "--classes", "asprs", "--segment", "seg0"])
    assert rc == 0, capsys.readouterr().err
    (rec,) = DatasetReader(root).segment("seg0").points
    assert rec.file == "lidar/street.las"
    assert (root / "dataset.json").read_bytes() == before
    # importing it again replaces its record rather than adding a second one
    assert main(["import", "points", str(las), "--data", str(root), "--classes", "asprs"]) == 0
    assert len(DatasetReader(root).segment("seg0").points) == 1
    _check_rasters(capsys, root)


def _refusal(kind: str, tmp_path: Path) -> tuple[Path, list[str], str, str]:
    """(dataset, extra argv, file named, words of the message) of one bad input."""
    root = _dataset(tmp_path, CRS)
    xyz, labels = _points(root)
    if kind == "other_crs":
        f = _write_las(tmp_path / "x.las", xyz + np.asarray(ORIGIN), labels, "EPSG:32633")
        return root, [str(f)], str(f), "differs from the dataset's"
    if kind == "unclassified":
        f = _write_las(tmp_path / "x.laz", xyz + np.asarray(ORIGIN), np.zeros_like(labels), CRS)
        return root, [str(f)], str(f), "has no classification"
    if kind == "outside":
        f = tmp_path / "far.npz"
        write_points_npz(f, xyz + 500.0, labels)
        return root, [str(f)], str(f), "covers none of the 1 tiles"
    if kind == "unknown_segment":
        f = tmp_path / "ok.npz"
        write_points_npz(f, xyz, labels)
        return root, [str(f), "--segment", "nope"], "dataset.json", "unknown segment 'nope'"
    if kind == "one_bad_of_two":  # the good file is not added either
        good, bad = tmp_path / "ok.npz", tmp_path / "far.npz"
        write_points_npz(good, xyz, labels)
        write_points_npz(bad, xyz + 500.0, labels)
        return root, [str(good), str(bad)], str(bad), "covers none"
    f = tmp_path / "classes.json"
    f.write_text('{"map": {"6": "skyscraper"}}')
    return root, [str(tmp_path / "missing.npz"), "--classes", str(f)], str(f), "unknown class name"


@pytest.mark.parametrize(
    "kind", ["other_crs", "unclassified", "outside", "unknown_segment", "one_bad_of_two", "bad_class_map"]
)
def test_refusals(tmp_path, capsys, kind):
    root, argv, named, words = _refusal(kind, tmp_path)
    seg_json = root / "segments" / "seg0" / "segment.json"
    before, meta = seg_json.read_bytes(), (root / "dataset.json").read_bytes()
    classes = [] if "--classes" in argv else ["--classes", "asprs"]
    rc = main(["import", "points", *argv, "--data", str(root), *classes])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and named in err and words in err, err
    assert seg_json.read_bytes() == before and (root / "dataset.json").read_bytes() == meta


def test_class_map_json_outside_the_dataset(tmp_path, capsys):
    root = _dataset(tmp_path)
    xyz, labels = _points(root)
    npz = root / "points" / "mine.npz"
    write_points_npz(npz, xyz, labels)
    cmap = tmp_path / "mine.json"
    cmap.write_text('{"name": "mine", "map": {"11": "road", "6": "building"}}')
    rc = main(["import", "points", str(npz), "--data", str(root), "--classes", str(cmap), "--kind", "sfm"])
    assert rc == 0, capsys.readouterr().err
    (rec,) = DatasetReader(root).segment("seg0").points
    assert (rec.file, rec.class_map, rec.kind) == ("points/mine.npz", str(cmap.resolve()), "sfm")
    # rasterize's default kind (auto) takes the sfm files: the dataset has no lidar files
    assert main(["rasterize", "--data", str(root)]) == 0, capsys.readouterr().err
    raster = load_raster(DatasetReader(root).raster_path("seg0", "t0"))
    for (r, c), cls in CELLS.items():
        assert raster.surface[r, c] == CLASS_IDS["road" if cls == 11 else "building"]


def test_segments_covered_and_restricted(tmp_path, capsys):
    """A second segment with a tile 100 m away: a file covering both goes to both, --segment keeps one; a
    SemanticKITTI scan (.bin + .label, labels 40 road / 50 building) is read by the same reader."""
    from snapseg.data.dataset import TileRecord
    from snapseg.geo.tiles import Tile

    root = _dataset(tmp_path)
    reader = DatasetReader(root)
    seg1 = reader.segment("seg0")
    seg1.id, seg1.split, seg1.tiles = "seg1", "val", [TileRecord("t1", Tile(100.0, 0.0, 0.0, 6.4, 1.6, 0.2))]
    DatasetWriter(root, reader.name).write_segment(seg1)
    meta = json.loads((root / "dataset.json").read_text())
    meta["splits"]["val"] = ["seg1"]
    (root / "dataset.json").write_text(json.dumps(meta))
    xyz, labels = _points(root)
    both = np.concatenate([xyz, xyz + [100.0, 0.0, 0.0]])
    kitti = {11: 40, 6: 50}
    scan = np.column_stack([both, np.zeros(len(both))]).astype(np.float32)
    scan.tofile(tmp_path / "000000.bin")
    np.asarray([kitti[v] for v in np.concatenate([labels, labels])], np.uint32).tofile(tmp_path / "000000.label")
    argv = ["import", "points", str(tmp_path / "000000.bin"), "--data", str(root), "--classes", "semantickitti"]
    assert main(argv) == 0, capsys.readouterr().err
    assert "added to 2 of 2 segments: seg0, seg1" in capsys.readouterr().out
    reader = DatasetReader(root)
    assert [len(reader.segment(s).points) for s in ("seg0", "seg1")] == [1, 1]
    far = tmp_path / "far.npz"
    write_points_npz(far, xyz + [100.0, 0.0, 0.0], labels)
    seg0_json = (root / "segments" / "seg0" / "segment.json").read_bytes()
    assert main(["import", "points", str(far), "--data", str(root), "--classes", "asprs", "--segment", "seg1"]) == 0
    assert (root / "segments" / "seg0" / "segment.json").read_bytes() == seg0_json
    assert [p.id for p in DatasetReader(root).segment("seg1").points] == ["000000", "far"]
    # restricted to seg0, which it does not cover: refused
    argv = ["import", "points", str(far), "--data", str(root), "--classes", "asprs", "--segment", "seg0"]
    assert main(argv) == 2 and "covers none of the 1 tiles of 1 segments" in capsys.readouterr().err
    _check_rasters(capsys, root)
