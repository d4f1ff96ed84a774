"""`snapseg rasterize` in-process: file mode, every bad input of the issue, dataset mode."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from rasterize import RasterResult, bin_points, rasterize
from snapseg.app.cli import main
from snapseg.data.classes import get_class_map
from snapseg.data.pointio import write_labelled_ply, write_points_npz
from snapseg.geo.tiles import Tile

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
real = pytest.mark.skipif(not REAL.is_dir(), reason=f"real data folder {REAL} is absent (fresh clone)")


def cloud(n=500, seed=0):
    rng = np.random.default_rng(seed)
    xyz = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-2, 2, n), rng.uniform(0, 2, n)])
    return xyz, rng.integers(0, 12, n)


def run_cli(capsys, *argv):
    code = main(["rasterize", *map(str, argv)])
    captured = capsys.readouterr()
    return code, captured.err


def assert_error(capsys, out: Path, names: Path | str, argv, match: str = ""):
    code, err = run_cli(capsys, *argv)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and str(names) in lines[0] and match in lines[0], err
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temp files left


def test_file_mode_matches_api(tmp_path, capsys):
    xyz, labels = cloud()
    write_labelled_ply(tmp_path / "p.ply", xyz, labels)
    out, png = tmp_path / "out" / "r.npz", tmp_path / "out" / "r.png"
    code, err = run_cli(
        capsys,
        tmp_path / "p.ply",
        "--classes",
        "snapseg",
        "--tile",
        "0.5,-0.25,0.3",
        "--out",
        out,
        "--length",
        "8",
        "--width",
        "4",
        "--cell",
        "0.25",
        "--z-range",
        "0.2,1.8",
        "--object-min-points",
        "1",
        "--min-surface-points",
        "2",
        "--preview",
        png,
    )
    assert code == 0 and err == ""
    tile = Tile(0.5, -0.25, 0.3, 8.0, 4.0, 0.25, 0.2, 1.8)
    expect = rasterize(xyz, labels, tile, "snapseg", min_surface_points=2, object_min_points=1)
    got = RasterResult.load(out)
    assert got.tile == tile
    for name in ("surface", "objects", "counts", "observed"):
        np.testing.assert_array_equal(getattr(got, name), getattr(expect, name))
    assert png.read_bytes()[:4] == b"\x89PNG"


@real
def test_file_mode_real_kitti_and_las(tmp_path, capsys):
    out = tmp_path / "k.npz"
    code, _ = run_cli(
        capsys, REAL / "semantickitti" / "000000.bin", "--classes", "semantickitti", "--tile", "0,0,0", "--out", out
    )
    r = RasterResult.load(out)
    assert code == 0 and r.surface.shape == (80, 320)
    present = {int(k) for k in np.unique(r.surface)} | {5 + k for k in range(5) if r.objects[..., k].any()}
    assert {0, 1, 3, 4, 6, 8} <= present  # road, sidewalk, building, tree, pole, traffic_sign
    code, _ = run_cli(
        capsys,
        REAL / "las" / "sample_c.las",
        "--classes",
        "asprs",
        "--tile",
        "674563,1206778,0",
        "--length",
        "80",
        "--width",
        "80",
        "--cell",
        "1",
        "--out",
        tmp_path / "l.npz",
    )
    r = RasterResult.load(tmp_path / "l.npz")
    assert code == 0 and (r.surface == 3).sum() > 500  # ASPRS 6 buildings -> building


def test_nonfinite_points_dropped_with_warning(tmp_path, capsys):
    xyz, labels = cloud()
    xyz[:3, 0] = [np.nan, np.inf, -np.inf]
    write_points_npz(tmp_path / "p.npz", xyz, labels)
    out = tmp_path / "r.npz"
    code, err = run_cli(capsys, tmp_path / "p.npz", "--classes", "snapseg", "--tile", "0,0,0", "--out", out)
    assert code == 0 and f"{tmp_path / 'p.npz'}: dropped 3 points with non-finite" in err and out.exists()
    assert (
        RasterResult.load(out).counts.sum()
        == bin_points(xyz[3:], get_class_map("snapseg").apply(labels[3:]), Tile(0, 0, 0)).counts.sum()
    )


def test_empty_tile_is_valid_with_warning(tmp_path, capsys):
    xyz, labels = cloud()
    write_points_npz(tmp_path / "p.npz", xyz, labels)
    out = tmp_path / "r.npz"
    code, err = run_cli(capsys, tmp_path / "p.npz", "--classes", "snapseg", "--tile", "500,0,0", "--out", out)
    assert code == 0 and "no point falls inside the tile" in err
    r = RasterResult.load(out)
    assert (r.surface == 255).all() and not r.observed.any()


@pytest.fixture
def kitti_scan(tmp_path):
    np.zeros((10, 4), np.float32).tofile(tmp_path / "000000.bin")
    np.full(10, 40, np.uint32).tofile(tmp_path / "000000.label")
    return tmp_path / "000000.bin"


def test_bad_label_length(tmp_path, capsys, kitti_scan):
    np.full(9, 40, np.uint32).tofile(tmp_path / "000000.label")
    out = tmp_path / "r.npz"
    assert_error(
        capsys,
        out,
        tmp_path / "000000.label",
        [kitti_scan, "--classes", "semantickitti", "--tile", "0,0,0", "--out", out],
        "9 labels",
    )


@pytest.mark.parametrize("suffix", [".bin", ".ply", ".las", ".laz", ".npz", ".pcd"])
def test_truncated_files(tmp_path, capsys, kitti_scan, suffix):
    xyz, labels = cloud()
    src = tmp_path / f"full{suffix}"
    if suffix == ".bin":
        src = kitti_scan
    elif suffix in (".las", ".laz"):
        if not REAL.is_dir():
            pytest.skip(f"real data folder {REAL} is absent")
        src = REAL / "las" / ("sample_c.las" if suffix == ".las" else "ahn3_delft_1.laz")
    elif suffix == ".npz":
        write_points_npz(src, xyz, labels)
    else:
        write_labelled_ply(tmp_path / "full.ply", xyz, labels)
        if suffix == ".pcd":
            import open3d as o3d

            o3d.t.io.write_point_cloud(str(src), o3d.t.io.read_point_cloud(str(tmp_path / "full.ply")))
    data = src.read_bytes()
    bad = tmp_path / f"000001{suffix}"
    bad.write_bytes(data[: len(data) // 2 + 3])
    if suffix == ".bin":
        shutil.copy(tmp_path / "000000.label", tmp_path / "000001.label")
    out = tmp_path / "o" / "r.npz"
    out.parent.mkdir()
    assert_error(capsys, out, bad, [bad, "--classes", "snapseg", "--tile", "0,0,0", "--out", out])


def test_unknown_format(tmp_path, capsys):
    (tmp_path / "p.xyz").write_text("1 2 3\n")
    out = tmp_path / "r.npz"
    assert_error(
        capsys,
        out,
        tmp_path / "p.xyz",
        [tmp_path / "p.xyz", "--classes", "snapseg", "--tile", "0,0,0", "--out", out],
        "unknown point file format",
    )


@pytest.mark.parametrize("container", ["npz", "ply"])
def test_labels_of_wrong_dtype(tmp_path, capsys, container):
    import open3d as o3d

    xyz, labels = cloud()
    path = tmp_path / f"p.{container}"
    if container == "npz":
        np.savez(path, xyz=xyz, labels=labels.astype(np.float32))
    else:
        pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz))
        pcd.point.labels = o3d.core.Tensor(labels.astype(np.float32).reshape(-1, 1))
        o3d.t.io.write_point_cloud(str(path), pcd)
    out = tmp_path / "r.npz"
    assert_error(capsys, out, path, [path, "--classes", "snapseg", "--tile", "0,0,0", "--out", out], "integers")


def test_unknown_class_name_in_json(tmp_path, capsys):
    xyz, labels = cloud()
    write_points_npz(tmp_path / "p.npz", xyz, labels)
    cmap = tmp_path / "map.json"
    cmap.write_text(json.dumps({"name": "mine", "map": {"1": "road", "2": "lamp_post"}}))
    out = tmp_path / "r.npz"
    assert_error(
        capsys, out, cmap, [tmp_path / "p.npz", "--classes", cmap, "--tile", "0,0,0", "--out", out], "lamp_post"
    )


def test_user_json_map_works(tmp_path, capsys):
    xyz, labels = cloud()
    write_points_npz(tmp_path / "p.npz", xyz, labels)
    cmap = tmp_path / "map.json"
    cmap.write_text(json.dumps({"name": "mine", "map": {"11": "building", "3": "road"}}))
    out = tmp_path / "r.npz"
    code, _ = run_cli(capsys, tmp_path / "p.npz", "--classes", cmap, "--tile", "0,0,0", "--out", out)
    r = RasterResult.load(out)
    assert (
        code == 0 and r.counts[..., 3].sum() == (labels == 11).sum() and r.counts[..., 0].sum() == (labels == 3).sum()
    )
    assert r.counts.sum() == ((labels == 11) | (labels == 3)).sum()


@pytest.mark.parametrize("tile", ["1,2", "a,b,c", "1,2,nan", "1,2,3,4", ""])
def test_malformed_tile(tmp_path, capsys, tile):
    xyz, labels = cloud()
    write_points_npz(tmp_path / "p.npz", xyz, labels)
    out = tmp_path / "r.npz"
    assert_error(capsys, out, "--tile", [tmp_path / "p.npz", "--classes", "snapseg", "--tile", tile, "--out", out])


def test_bad_tile_size_and_unknown_class_map(tmp_path, capsys):
    xyz, labels = cloud()
    write_points_npz(tmp_path / "p.npz", xyz, labels)
    out = tmp_path / "r.npz"
    assert_error(
        capsys,
        out,
        "--tile",
        [tmp_path / "p.npz", "--classes", "snapseg", "--tile", "0,0,0", "--out", out, "--cell", "0.3"],
        "whole number",
    )
    assert_error(capsys, out, "nope", [tmp_path / "p.npz", "--classes", "nope", "--tile", "0,0,0", "--out", out])


# --- dataset mode ---------------------------------------------------------------------------------
def make_dataset(root: Path, segments: int = 1) -> dict:
    """Hand-made dataset: per segment one view (small PNG), two tiles, one lidar PLY (snapseg ids)."""
    from snapseg.data.dataset import CameraSpec, DatasetWriter, PointCloud, Segment, TileRecord, View
    from snapseg.data.images import write_image

    writer = DatasetWriter(root, "tiny")
    clouds = {}
    for s in range(segments):
        sid = f"seg{s}"
        xyz, labels = cloud(2000, seed=s)
        xyz[:, 0] += 10 * s
        write_labelled_ply(writer.segment_dir(sid) / "lidar.ply", xyz, labels)
        write_image(writer.segment_dir(sid) / "v0.png", np.full((6, 8, 3), 100, np.uint8))
        view = View(
            "v0",
            f"segments/{sid}/v0.png",
            CameraSpec("pinhole", 8, 6, 5.0, 5.0, 4.0, 3.0),
            np.eye(4),
            0.0,
            "car",
            "seq",
        )
        tiles = [
            TileRecord("t0", Tile(10 * s, 0.0, 0.0, 6.0, 2.0, 0.5)),
            TileRecord("t1", Tile(10 * s + 1, 0.5, 0.7, 4.0, 2.0, 0.25, z_min=0.5, z_max=1.5)),
        ]
        writer.write_segment(
            Segment(
                sid,
                "train",
                [view],
                tiles,
                points=[PointCloud("lidar", f"segments/{sid}/lidar.ply", "lidar", "snapseg")],
            )
        )
        clouds[sid] = (xyz, labels, tiles)
    writer.write_index({"train": list(clouds)})
    return clouds


def test_dataset_mode_writes_skips_and_matches(tmp_path, capsys):
    from snapseg.data.dataset import DatasetReader

    clouds = make_dataset(tmp_path / "ds")
    code, err = run_cli(capsys, "--data", tmp_path / "ds")
    assert code == 0
    reader = DatasetReader(tmp_path / "ds")
    for sid, (xyz, labels, tiles) in clouds.items():
        for t in tiles:
            got = RasterResult.load(reader.raster_path(sid, t.id))
            expect = rasterize(xyz, labels, t.tile, "snapseg")
            np.testing.assert_array_equal(got.counts, expect.counts)
            np.testing.assert_array_equal(got.surface, expect.surface)
            assert got.tile == t.tile
    done = reader.raster_path("seg0", "t0")
    mtime = done.stat().st_mtime_ns
    reader.raster_path("seg0", "t1").unlink()
    code = main(["rasterize", "--data", str(tmp_path / "ds")])
    assert code == 0 and "wrote 1 rasters, 1 already done" in capsys.readouterr().out
    assert done.stat().st_mtime_ns == mtime
    code, err = run_cli(capsys, "--data", tmp_path / "ds", "--kind", "sfm")  # no sfm files: nothing to write
    assert code == 2 and "no segment has 'sfm' point files" in err and "pass --kind lidar" in err


@pytest.mark.slow
def test_dataset_mode_workers(tmp_path, capsys):
    from snapseg.data.dataset import DatasetReader

    clouds = make_dataset(tmp_path / "ds", segments=2)
    assert main(["rasterize", "--data", str(tmp_path / "ds"), "--workers", "2"]) == 0
    reader = DatasetReader(tmp_path / "ds")
    for sid, (xyz, labels, tiles) in clouds.items():
        for t in tiles:
            expect = rasterize(xyz, labels, t.tile, "snapseg")
            np.testing.assert_array_equal(RasterResult.load(reader.raster_path(sid, t.id)).counts, expect.counts)


def test_dataset_mode_bad_point_file(tmp_path, capsys):
    make_dataset(tmp_path / "ds")
    ply = tmp_path / "ds" / "segments" / "seg0" / "lidar.ply"
    ply.write_bytes(ply.read_bytes()[:300])
    code, err = run_cli(capsys, "--data", tmp_path / "ds")
    assert code == 2 and len(err.strip().splitlines()) == 1 and str(ply) in err
    assert not (tmp_path / "ds" / "rasters" / "seg0" / "t0.npz").exists()


# --- dataset mode: a run that would write nothing useful is refused, with nothing written ------------
def relabel(root: Path, sid: str, xyz: np.ndarray, labels: np.ndarray) -> None:
    write_labelled_ply(root / "segments" / sid / "lidar.ply", xyz, labels)


def assert_refused(capsys, ds: Path, argv, match: str) -> str:
    before = sorted(p.relative_to(ds) for p in ds.rglob("*"))
    code, err = run_cli(capsys, "--data", ds, *argv)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and str(ds) in lines[0] and match in lines[0], err
    assert sorted(p.relative_to(ds) for p in ds.rglob("*")) == before  # nothing written, no rasters/ folder
    assert not [p for p in ds.parent.iterdir() if p.name.startswith(".")]  # no lock or temp file left
    return lines[0]


def test_dataset_mode_all_points_unlabelled(tmp_path, capsys):
    xyz, _, _ = make_dataset(tmp_path / "ds")["seg0"]
    relabel(tmp_path / "ds", "seg0", xyz, np.full(len(xyz), 255))
    err = assert_refused(capsys, tmp_path / "ds", [], "none of the 2 rasters would have a labelled cell")
    assert f"all {len(xyz)} 'lidar' points are unlabelled" in err


def test_dataset_mode_labelled_points_outside_every_tile(tmp_path, capsys):
    xyz, labels, _ = make_dataset(tmp_path / "ds")["seg0"]
    relabel(tmp_path / "ds", "seg0", xyz + [1000.0, 0, 0], labels)
    assert_refused(capsys, tmp_path / "ds", [], "fall outside every tile")


@pytest.mark.parametrize("workers", [1, 2])
def test_dataset_mode_unlabelled_segment_beside_a_labelled_one(tmp_path, capsys, workers):
    """One segment with labelled cells is enough: the unlabelled one's rasters are written too (as before)."""
    from snapseg.data.dataset import DatasetReader

    clouds = make_dataset(tmp_path / "ds", segments=2)
    xyz, _, tiles = clouds["seg0"]  # the first segment (run first) is the unlabelled one
    relabel(tmp_path / "ds", "seg0", xyz, np.full(len(xyz), 255))
    code, err = run_cli(capsys, "--data", tmp_path / "ds", "--workers", workers)
    assert code == 0, err
    reader = DatasetReader(tmp_path / "ds")
    for sid, (xyz, labels, tiles) in clouds.items():
        labels = np.full(len(xyz), 255) if sid == "seg0" else labels
        for t in tiles:
            got = RasterResult.load(reader.raster_path(sid, t.id))
            np.testing.assert_array_equal(got.counts, rasterize(xyz, labels, t.tile, "snapseg").counts)


def test_dataset_mode_resume_with_unlabelled_rest(tmp_path, capsys):
    """A raster of an earlier run exists: the remaining tiles are written even without a labelled cell."""
    from snapseg.data.dataset import DatasetReader

    xyz, _, _ = make_dataset(tmp_path / "ds")["seg0"]
    assert main(["rasterize", "--data", str(tmp_path / "ds")]) == 0
    reader = DatasetReader(tmp_path / "ds")
    reader.raster_path("seg0", "t1").unlink()
    relabel(tmp_path / "ds", "seg0", xyz, np.full(len(xyz), 255))
    code = main(["rasterize", "--data", str(tmp_path / "ds")])
    assert code == 0 and "wrote 1 rasters, 1 already done" in capsys.readouterr().out
    assert reader.raster_path("seg0", "t1").is_file()


def berlin_import(tmp_path: Path, *extra: str) -> Path:
    berlin = REAL / "opensfm_berlin"
    out = tmp_path / "berlin"
    argv = ["import", "opensfm", str(berlin / "reconstruction_example.json"), "--out", str(out), *extra]
    assert main(argv) == 0
    return out


@real
def test_dataset_mode_berlin_refusals(tmp_path, capsys):
    """An imported Berlin capture (SfM points only, no masks): before, `wrote 0 rasters` and exit 0, and with
    --kind sfm one raster without a labelled cell."""
    ds = berlin_import(tmp_path)
    capsys.readouterr()
    lidar = ["--kind", "lidar"]
    assert_refused(capsys, ds, lidar, "no segment has 'lidar' point files, so no raster would be written")
    assert_refused(capsys, ds, lidar, "pass --kind sfm")
    for argv in ([], ["--kind", "sfm"]):  # the default kind (auto) is sfm: the dataset has no lidar files
        err = assert_refused(capsys, ds, argv, "all 1430 'sfm' points are unlabelled")
        assert "import the capture with --labels" in err


@real
def test_dataset_mode_berlin_with_masks(tmp_path, capsys):
    """With label masks (every pixel road) the same capture rasterizes: one raster, with road cells."""
    from PIL import Image

    from snapseg.data.dataset import DatasetReader

    masks = tmp_path / "masks"
    masks.mkdir()
    for shot in ("01.jpg", "02.jpg", "03.jpg"):
        Image.fromarray(np.zeros((2448, 3264), np.uint8), "L").save(masks / f"{shot}.png")
    ds = berlin_import(tmp_path, "--labels", str(masks))
    code, err = run_cli(capsys, "--data", ds, "--kind", "sfm")
    assert code == 0, err
    reader = DatasetReader(ds)
    (seg,) = reader.segments()
    (tile,) = seg.tiles
    got = RasterResult.load(reader.raster_path(seg.id, tile.id))
    assert (got.surface != 255).any()
