"""`snapseg import kitti` and `snapseg import orthophoto`: hand-made KITTI sequences and GeoTIFFs written
here, plus the real GeoTIFFs / world-file orthophoto of ../shared/realdata. References are independent of
the importers: KITTI's own projection formula (P2 @ pose^-1 @ Tr @ X) and the georeferencing formulas of
the source files."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from snapseg.data.classes import CLASS_IDS, get_class_map
from snapseg.data.dataset import DatasetReader, DatasetWriter, Segment, TileRecord
from snapseg.data.pointio import read_labelled_points
from snapseg.geo.georef import Georef
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
real = pytest.mark.skipif(not REAL.is_dir(), reason=f"real data folder {REAL} is absent (fresh clone)")


# --- KITTI ------------------------------------------------------------------------------------------
# KITTI odometry sequence 00, calib.txt (rectified projection matrices and velodyne -> cam0)
CALIB_00 = """\
P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01
"""
W, H = 1241, 376  # KITTI sequence 00 colour image size


def _calib() -> tuple[dict[int, np.ndarray], np.ndarray]:
    rows = {ln.split(":")[0]: np.array(ln.split(":")[1].split(), float) for ln in CALIB_00.splitlines()}
    P = {k: rows[f"P{k}"].reshape(3, 4) for k in range(4)}
    Tr = np.eye(4)
    Tr[:3] = rows["Tr"].reshape(3, 4)
    return P, Tr


def _ry(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


# cam0_0_T_cam0_i: driving forward (camera z) while turning (about camera y, which points down)
POSES = [np.eye(4), np.eye(4), np.eye(4)]
POSES[1][:3, :3], POSES[1][:3, 3] = _ry(5), [0.1, 0.0, 1.5]
POSES[2][:3, :3], POSES[2][:3, 3] = _ry(10), [0.3, 0.02, 3.0]
TIMES = [0.0, 0.103, 0.207]
# world landmarks (world = first velodyne frame: x forward, y left, z up) and their raw labels
LANDMARKS = np.array([[10.0, 2.0, -1.5], [12.0, -3.0, 0.5], [8.0, 0.5, 2.0], [15.0, 4.0, -1.7]])
RAW_LABELS = np.array([40 | (5 << 16), 50 | (40000 << 16), 80, 48], np.uint32)  # road, building, pole, sidewalk


def make_kitti(root: Path, labels: bool = True, poses_in_sequence: bool = False) -> Path:
    """ROOT/sequences/00/{calib.txt, times.txt, image_2, image_3, velodyne, labels} + ROOT/poses/00.txt.

    Scan i holds the landmarks in velodyne frame i: p_velo_i = (Tr^-1 pose_i Tr)^-1 L."""
    import cv2

    seq = root / "sequences" / "00"
    for sub in ("image_2", "image_3", "velodyne", *(["labels"] if labels else [])):
        (seq / sub).mkdir(parents=True, exist_ok=True)
    (seq / "calib.txt").write_text(CALIB_00)
    (seq / "times.txt").write_text("".join(f"{t:.6e}\n" for t in TIMES))
    pose_text = "".join(" ".join(f"{v:.12e}" for v in p[:3].ravel()) + "\n" for p in POSES)
    if poses_in_sequence:
        (seq / "poses.txt").write_text(pose_text)
    else:
        (root / "poses").mkdir(exist_ok=True)
        (root / "poses" / "00.txt").write_text(pose_text)
    _, Tr = _calib()
    black = np.zeros((H, W), np.uint8)
    for i, pose in enumerate(POSES):
        for cam in ("image_2", "image_3"):
            cv2.imwrite(str(seq / cam / f"{i:06d}.png"), black)
        velo_T_world = np.linalg.inv(np.linalg.inv(Tr) @ pose @ Tr)
        p = LANDMARKS @ velo_T_world[:3, :3].T + velo_T_world[:3, 3]
        scan = np.concatenate([p, np.full((len(p), 1), 0.5)], 1).astype(np.float32)
        scan.tofile(seq / "velodyne" / f"{i:06d}.bin")
        if labels:
            RAW_LABELS.tofile(seq / "labels" / f"{i:06d}.label")
    return root


def kitti_args(root: Path, *extra: str) -> argparse.Namespace:
    from snapseg.importers import kitti

    p = argparse.ArgumentParser()
    kitti.add_arguments(p)
    return p.parse_args([str(root), "--sequence", "00", *extra])


def kitti_project(P: np.ndarray, Tr: np.ndarray, pose: np.ndarray, X: np.ndarray) -> np.ndarray:
    """The KITTI devkit's projection of world (first velodyne frame) points X (N, 3) into camera P at a
    frame with pose cam0_0_T_cam0_i: x ~ P @ pose^-1 @ Tr @ X. OpenCV pixel-centre convention."""
    Xh = np.concatenate([X, np.ones((len(X), 1))], 1)
    x = (P @ np.linalg.inv(pose) @ Tr @ Xh.T).T
    return x[:, :2] / x[:, 2:]


def snapseg_project(view, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cam = view.camera.to_camera(torch.float64)
    p_cam = view.pose(torch.float64).inverse().transform(torch.as_tensor(X, dtype=torch.float64))
    uv, valid = cam.project(p_cam)
    return uv.numpy(), valid.numpy()


def test_kitti_calib_parsing_and_camera_offsets():
    from snapseg.data.kitti_calib import rectified_camera

    P, Tr = _calib()
    K2, c0_T_c2 = rectified_camera(P[2], "calib", 2)
    _, c0_T_c3 = rectified_camera(P[3], "calib", 3)
    np.testing.assert_allclose(K2, P[2][:, :3])
    # camera 2 sits ~6 cm left (-x) of camera 0, camera 3 ~47 cm right: the KITTI rig
    assert -0.07 < c0_T_c2[0, 3] < -0.05 and 0.46 < c0_T_c3[0, 3] < 0.48
    # a point straight ahead of camera 2 (its centre + z) projects through P2 to the principal point
    X0 = c0_T_c2[:3, 3] + [0.0, 0.0, 7.0]
    x = P[2] @ np.append(X0, 1)
    np.testing.assert_allclose(x[:2] / x[2], [P[2][0, 2], P[2][1, 2]], atol=1e-9)


def test_kitti_calib_file(tmp_path):
    from snapseg.data.kitti_calib import read_calib_file, read_times

    (tmp_path / "calib.txt").write_text(CALIB_00)
    c = read_calib_file(tmp_path / "calib.txt")
    P, Tr = _calib()
    assert sorted(c.P) == [0, 1, 2, 3]
    for k in range(4):
        np.testing.assert_array_equal(c.P[k], P[k])
    np.testing.assert_array_equal(c.Tr, Tr)
    (tmp_path / "times.txt").write_text("0.0\n1.5e-01\n\n")
    np.testing.assert_array_equal(read_times(tmp_path / "times.txt"), [0.0, 0.15])
    (tmp_path / "times.txt").write_text("0.0\nabc\n")
    with pytest.raises(InputError, match="line 2"):
        read_times(tmp_path / "times.txt")


def test_kitti_views_poses_and_points(tmp_path):
    from snapseg.importers import kitti

    root = make_kitti(tmp_path / "kitti")
    out = tmp_path / "out"
    out.mkdir()
    cap = kitti.read(kitti_args(root, "--cameras", "2,3", "--start-time", "1317000000"), out)
    P, Tr = _calib()
    assert cap.source == "kitti" and cap.georef == Georef()
    assert [v.id for v in cap.views] == [f"image_{k}_{i:06d}" for k in (2, 3) for i in range(3)]
    views = {v.id: v for v in cap.views}
    v21 = views["image_2_000001"]
    assert v21.sequence == "00-image_2" and v21.capture == "00" and v21.platform == "car"
    assert v21.time == pytest.approx(1317000000.103)
    assert (v21.camera.width, v21.camera.height, v21.camera.model) == (W, H, "pinhole")
    assert (v21.camera.cx, v21.camera.cy) == (607.1928 + 0.5, 185.2157 + 0.5)
    assert (out / v21.image).is_file()

    # a world point straight ahead of camera 2 at frame 1 (KITTI's own formula puts it at the principal
    # point) is at the principal point through snapseg's camera model
    X_cam2 = np.array([0.0, 0.0, 9.0])
    # camera 2 coordinates = camera 0 coordinates + t2, t2 = K^-1 P2[:, 3]
    t2 = np.linalg.solve(P[2][:, :3], P[2][:, 3])
    X_cam0_1 = X_cam2 - t2
    X_world = (np.linalg.inv(Tr) @ POSES[1] @ np.append(X_cam0_1, 1))[:3]
    np.testing.assert_allclose(kitti_project(P[2], Tr, POSES[1], X_world[None])[0], P[2][:2, 2], atol=1e-9)
    uv, valid = snapseg_project(v21, X_world[None])
    assert valid[0]
    np.testing.assert_allclose(uv[0], [v21.camera.cx, v21.camera.cy], atol=1e-6)

    # any world point: snapseg's corner-convention pixel = the KITTI projection + 0.5, every view
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(5, 30, 50), rng.uniform(-5, 5, 50), rng.uniform(-1.5, 2, 50)], 1)
    for k in (2, 3):
        for i in range(3):
            uv, _ = snapseg_project(views[f"image_{k}_{i:06d}"], pts)
            np.testing.assert_allclose(uv, kitti_project(P[k], Tr, POSES[i], pts) + 0.5, atol=1e-4)

    # camera 3 is ~0.53 m to the right (+x) of camera 2, same height and depth (KITTI stereo baseline)
    for i in range(3):
        c2_T_w = np.linalg.inv(views[f"image_2_{i:06d}"].world_T_cam)
        c3 = views[f"image_3_{i:06d}"].world_T_cam[:3, 3]
        off = c2_T_w[:3, :3] @ c3 + c2_T_w[:3, 3]
        assert off[0] == pytest.approx(0.532, abs=0.01) and abs(off[1]) < 0.01 and abs(off[2]) < 0.01
    # the camera looks forward: its optical axis (camera z) is world +x at frame 0, world z up is camera -y
    R0 = views["image_2_000000"].world_T_cam[:3, :3]
    assert R0[:, 2] @ [1, 0, 0] > 0.99 and R0[:, 1] @ [0, 0, -1] > 0.99

    # LiDAR: every scan's landmarks land back on the world landmarks, raw labels kept
    assert [p.id for p in cap.points] == ["scans_000000"]
    pc = cap.points[0]
    assert pc.class_map == "semantickitti" and pc.kind == "lidar"
    xyz, labels = read_labelled_points(out / pc.file)
    assert len(xyz) == 3 * len(LANDMARKS)
    np.testing.assert_allclose(xyz, np.tile(LANDMARKS, (3, 1)), atol=1e-4)  # float32 scans
    ids = get_class_map("semantickitti").apply(labels)
    expect = [CLASS_IDS[n] for n in ("road", "building", "pole", "sidewalk")]
    np.testing.assert_array_equal(ids, np.tile(expect, 3))
    np.testing.assert_array_equal(labels.astype(np.int64) & 0xFFFFFFFF, np.tile(RAW_LABELS, 3))


def test_kitti_frame_selection_and_files(tmp_path):
    from snapseg.importers import kitti

    root = make_kitti(tmp_path / "kitti", labels=False, poses_in_sequence=True)
    (tmp_path / "o").mkdir()
    cap = kitti.read(kitti_args(root, "--every", "2", "--scans-per-file", "1", "--voxel", "0"), tmp_path / "o")
    assert [v.id for v in cap.views] == ["image_2_000000", "image_2_000002"]
    assert [p.id for p in cap.points] == ["scans_000000", "scans_000002"]
    xyz, labels = read_labelled_points(tmp_path / "o" / cap.points[1].file)
    np.testing.assert_allclose(xyz, LANDMARKS, atol=1e-4)
    assert not labels.any()  # no labels/ folder: label 0 (unlabeled) everywhere
    (tmp_path / "p").mkdir()
    assert len(kitti.read(kitti_args(root, "--max-frames", "1"), tmp_path / "p").views) == 1
    with pytest.raises(InputError, match="label folder"):
        kitti.read(kitti_args(root, "--labels"), tmp_path / "p")
    with pytest.raises(InputError, match="--cameras"):
        kitti.read(kitti_args(root, "--cameras", "5"), tmp_path / "p")


def test_voxel_first_keeps_the_first_point():
    from snapseg.importers.kitti import voxel_first

    xyz = np.array([[0.01, 0.01, 0.0], [0.02, 0.03, 0.01], [0.2, 0.0, 0.0], [-0.01, 0.0, 0.0], [0.21, 0.01, 0.02]])
    np.testing.assert_array_equal(voxel_first(xyz, 0.05), [0, 2, 3])
    np.testing.assert_array_equal(voxel_first(xyz, 0.0), np.arange(5))


@pytest.mark.parametrize(
    "missing",
    [
        "sequences/00/calib.txt",
        "sequences/00/times.txt",
        "poses/00.txt",
        "sequences/00/image_2/000001.png",
        "sequences/00/velodyne/000002.bin",
        "sequences/00/labels/000000.label",
    ],
)
def test_kitti_missing_files_are_input_errors(tmp_path, missing):
    from snapseg.importers import kitti

    root = make_kitti(tmp_path / "kitti")
    (root / missing).unlink()
    (tmp_path / "o").mkdir()
    with pytest.raises(InputError) as e:
        kitti.read(kitti_args(root), tmp_path / "o")
    assert Path(missing).name in str(e.value) and "\n" not in str(e.value)


def test_kitti_missing_calib_cli_one_line(tmp_path, capsys):
    from snapseg.app.cli import main

    root = make_kitti(tmp_path / "kitti")
    (root / "sequences" / "00" / "calib.txt").unlink()
    rc = main(["import", "kitti", str(root), "--sequence", "00", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "calib.txt" in err and "Traceback" not in err


def test_kitti_import_end_to_end_validates(tmp_path, capsys):
    from snapseg.app.cli import main

    root = make_kitti(tmp_path / "kitti")
    out = tmp_path / "out"
    rc = main(["import", "kitti", str(root), "--sequence", "00", "--cameras", "2,3", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    reader = DatasetReader(out)
    reader.validate()
    assert sum(len(s.views) for s in reader.segments()) + len(reader.queries()) == 6


# --- orthophotos ------------------------------------------------------------------------------------
def make_dataset(root: Path, georef: Georef, tiles: list[Tile], segments: int = 1) -> Path:
    """A dataset with ``segments`` segments (s0, s1, ...) sharing the given tiles (local metres), no views."""
    w = DatasetWriter(root)
    ids = [f"s{i}" for i in range(segments)]
    for sid in ids:
        w.write_segment(Segment(sid, "train", [], [TileRecord(f"t{j}", t) for j, t in enumerate(tiles)]))
    w.write_index({"train": ids}, georef=georef)
    return root


def write_geotiff(path: Path, crs: str, transform, rgb: np.ndarray) -> None:
    import rasterio

    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=rgb.shape[2],
        height=rgb.shape[1],
        count=3,
        dtype="uint8",
        crs=crs,
        transform=transform,
    ) as ds:
        ds.write(rgb)


def ortho_args(file: Path, data: Path, *extra: str) -> argparse.Namespace:
    from snapseg.importers import orthophoto

    p = argparse.ArgumentParser()
    orthophoto.add_arguments(p)
    return p.parse_args([str(file), "--data", str(data), *extra])


def bright_spot(reader: DatasetReader, seg: str) -> tuple[np.ndarray, float]:
    """Local xy of the intensity-weighted centre of the non-black pixels of a segment's aerial crop."""
    from snapseg.data.images import read_image

    a = reader.segment(seg).aerial[0]
    img = read_image(reader.path(a.image)).astype(float).sum(-1)
    rows, cols = np.nonzero(img)
    wts = img[rows, cols]
    u, v = (cols + 0.5) @ wts / wts.sum(), (rows + 0.5) @ wts / wts.sum()
    return np.array([a.origin[0] + u * a.gsd, a.origin[1] - v * a.gsd]), a.gsd


ORIGIN = (500000.0, 5000000.0, 0.0)  # UTM 33N, lat ~45.1
TILE = Tile(30.0, -10.0, 0.3, 32.0, 16.0, 0.2)


def _bright_tiff(path: Path, crs: str, x0: float, y0: float, g: float, n: int, col: int, row: int) -> None:
    from affine import Affine

    rgb = np.zeros((3, n, n), np.uint8)
    rgb[:, row, col] = 255
    write_geotiff(path, crs, Affine(g, 0, x0, 0, -g, y0), rgb)


def test_geotiff_same_crs_is_cut_on_its_grid(tmp_path, capsys):
    from snapseg.importers import orthophoto

    data = make_dataset(tmp_path / "d", Georef("EPSG:32633", ORIGIN), [TILE])
    tif = tmp_path / "ortho.tif"
    # 0.5 m pixels from (499960, 5000040); bright pixel (col 170, row 100): centre (500045.25, 4999989.75)
    _bright_tiff(tif, "EPSG:32633", 499960.0, 5000040.0, 0.5, 240, 170, 100)
    assert orthophoto.run(ortho_args(tif, data, "--time", "1600000000", "--margin", "5")) == 0
    reader = DatasetReader(data)
    a = reader.segment("s0").aerial[0]
    assert a.id == "ortho" and a.gsd == 0.5 and a.time == 1600000000 and a.image == "aerial/s0/ortho.png"
    xy, _ = bright_spot(reader, "s0")
    np.testing.assert_allclose(xy, [45.25, -10.25], atol=1e-9)  # exactly the pixel centre: no resampling
    # the crop covers the tile's footprint + 5 m, on the source grid
    corners = TILE.tile_to_world(np.array([[-16, -8], [16, -8], [16, 8], [-16, 8]], float))
    assert a.origin[0] <= corners[:, 0].min() - 5 and a.origin[1] >= corners[:, 1].max() + 5
    u0, v0 = (a.origin[0] + 40) / 0.5, (40 - a.origin[1]) / 0.5  # the file's corner is local (-40, 40)
    assert u0 == round(u0) and v0 == round(v0)
    assert "attached to 1 of 1" in capsys.readouterr().out


def test_geotiff_other_crs_is_reprojected(tmp_path):
    from pyproj import Transformer

    from snapseg.importers import orthophoto

    data = make_dataset(tmp_path / "d", Georef("EPSG:32633", ORIGIN), [TILE])
    # the same place in UTM zone 34 (grid convergence ~4 degrees), 0.4 m pixels, bright pixel in the middle
    to34 = Transformer.from_crs("EPSG:32633", "EPSG:32634", always_xy=True)
    cx, cy = to34.transform(ORIGIN[0] + 30, ORIGIN[1] - 10)
    x0, y0 = math.floor(cx) - 60, math.floor(cy) + 60
    tif = tmp_path / "utm34.tif"
    _bright_tiff(tif, "EPSG:32634", x0, y0, 0.4, 300, 150, 150)
    orthophoto.run(ortho_args(tif, data))
    # expected: the bright pixel's centre, taken back to zone 33, minus the dataset origin
    bx, by = Transformer.from_crs("EPSG:32634", "EPSG:32633", always_xy=True).transform(
        x0 + 150.5 * 0.4, y0 - 150.5 * 0.4
    )
    xy, gsd = bright_spot(DatasetReader(data), "s0")
    assert gsd == pytest.approx(0.4, rel=5e-3)  # the zones' scale factors differ by ~0.3% here
    assert np.hypot(*(xy - [bx - ORIGIN[0], by - ORIGIN[1]])) < gsd


def test_geotiff_geographic_is_reprojected(tmp_path):
    from affine import Affine
    from pyproj import Transformer

    from snapseg.importers import orthophoto

    data = make_dataset(tmp_path / "d", Georef("EPSG:32633", ORIGIN), [TILE])
    lon, lat = Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True).transform(ORIGIN[0] + 30, ORIGIN[1] - 10)
    g = 1e-5  # degrees: ~0.79 m east x 1.11 m north, non-square in metres
    rgb = np.zeros((3, 100, 100), np.uint8)
    rgb[:, 50, 50] = 255
    write_geotiff(tmp_path / "wgs84.tif", "EPSG:4326", Affine(g, 0, lon - 50 * g, 0, -g, lat + 50 * g), rgb)
    orthophoto.run(ortho_args(tmp_path / "wgs84.tif", data))
    bx, by = Transformer.from_crs("EPSG:4326", "EPSG:32633", always_xy=True).transform(lon + 0.5 * g, lat - 0.5 * g)
    xy, gsd = bright_spot(DatasetReader(data), "s0")
    assert gsd == pytest.approx(math.sqrt(0.79 * 1.11), rel=0.03)
    assert np.hypot(*(xy - [bx - ORIGIN[0], by - ORIGIN[1]])) < gsd


def test_orthophoto_coverage_notes_and_refusals(tmp_path, capsys):
    from snapseg.importers import orthophoto

    far = Tile(5000.0, 0.0, 0.0, 32.0, 16.0, 0.2)
    edge = Tile(40.0, 30.0, 0.0, 32.0, 16.0, 0.2)  # x 24..56, y 22..38 local; the file ends at y 40, x 40
    data = make_dataset(tmp_path / "d", Georef("EPSG:32633", ORIGIN), [TILE], segments=1)
    w = DatasetWriter(data)
    w.write_segment(Segment("far", "train", [], [TileRecord("t", far)]))
    w.write_segment(Segment("edge", "train", [], [TileRecord("t", edge)]))
    w.write_index({"train": ["s0", "far", "edge"]}, georef=Georef("EPSG:32633", ORIGIN))
    tif = tmp_path / "o.tif"
    _bright_tiff(tif, "EPSG:32633", 499960.0, 5000040.0, 0.5, 160, 10, 10)  # x -40..40, y -40..40 local
    orthophoto.run(ortho_args(tif, data, "--id", "aer"))
    cap = capsys.readouterr()
    assert "attached to 2 of 3" in cap.out  # the result on stdout, the notes on stderr
    assert "segment far: not covered" in cap.err and "segment edge:" in cap.err and "% of its tiles" in cap.err
    reader = DatasetReader(data)
    assert reader.segment("far").aerial == [] and reader.segment("edge").aerial[0].id == "aer"
    from snapseg.data.images import read_image

    a = reader.segment("edge").aerial[0]
    img = read_image(reader.path(a.image))
    assert not img[:, -10:].any()  # beyond x = 40: black
    # a second run with the same id replaces the record instead of adding one
    orthophoto.run(ortho_args(tif, data, "--id", "aer"))
    assert len(DatasetReader(data).segment("s0").aerial) == 1
    # covering nothing is an error; a CRS mismatch the file cannot resolve is refused
    only_far = make_dataset(tmp_path / "far", Georef("EPSG:32633", ORIGIN), [far])
    with pytest.raises(InputError, match="covers none"):
        orthophoto.run(ortho_args(tif, only_far))
    local = make_dataset(tmp_path / "local", Georef(), [TILE])
    with pytest.raises(InputError, match="dataset has no CRS"):
        orthophoto.run(ortho_args(tif, local))


def test_orthophoto_recorded_in_capture_and_reattached(tmp_path):
    from snapseg.data.capture import Capture, write_capture
    from snapseg.importers import orthophoto

    georef = Georef("EPSG:32633", ORIGIN)
    data = make_dataset(tmp_path / "d", georef, [TILE])
    write_capture(data, Capture("c", "test", georef))
    tif = tmp_path / "o.tif"
    _bright_tiff(tif, "EPSG:32633", 499960.0, 5000040.0, 0.5, 240, 170, 100)
    orthophoto.run(ortho_args(tif, data, "--margin", "3"))
    spec = json.loads((data / "capture.json").read_text())["orthophotos"]
    assert spec == [
        {"file": str(tif.resolve()), "kind": "geotiff", "crs": None, "time": None, "id": "o", "margin": 3.0}
    ]
    # what a later `snapseg layout` does: attach() onto fresh segments
    seg = Segment("new", "train", [], [TileRecord("t", Tile(45.0, -10.0, 0.0, 8.0, 4.0, 0.2))])
    assert orthophoto.attach(data, georef, [seg], spec[0]) == []
    a = seg.aerial[0]
    assert a.image == "aerial/new/o.png" and (data / a.image).is_file()
    assert a.origin == (45.0 - 4 - 3, -10.0 + 2 + 3)


def _rotated_value(xy_file: np.ndarray) -> np.ndarray:
    """rotated.tif holds value 10 row + col in pixel (col, row); its geotransform (17.32, 5, 100; 10, -8.66,
    200) maps pixel-corner (col, row) to file x, y. Bilinear interpolation of this linear pattern at a
    continuous corner-convention position (u, v) gives 10 (v - 0.5) + (u - 0.5)."""
    a, b, c, d, e, f = 17.3205080756888, 5.0, 100.0, 10.0, -8.66025403784439, 200.0
    det = a * e - b * d
    dx, dy = xy_file[:, 0] - c, xy_file[:, 1] - f
    u, v = (e * dx - b * dy) / det, (-d * dx + a * dy) / det
    return np.stack([u, v, 10 * (v - 0.5) + (u - 0.5)], -1)


@real
def test_rotated_geotiff_is_resampled_north_up(tmp_path):
    import rasterio

    from snapseg.data.images import read_image
    from snapseg.importers import orthophoto

    src = REAL / "geotiff" / "rotated.tif"
    with rasterio.open(src) as ds:  # the reference formula above is the file's own geotransform
        np.testing.assert_allclose(list(ds.transform)[:6], [17.3205080756888, 5, 100, 10, -8.66025403784439, 200])
    origin = (100.0, 150.0, 0.0)  # no CRS (neither has one); local = file coordinates - origin
    tile = Tile(223.1 - 100, 185.05 - 150, 0.0, 40.0, 16.0, 0.2)  # around pixel (5, 7.5)
    data = make_dataset(tmp_path / "d", Georef(None, origin), [tile])
    orthophoto.run(ortho_args(src, data, "--margin", "30"))
    reader = DatasetReader(data)
    a = reader.segment("s0").aerial[0]
    assert a.gsd == pytest.approx(math.sqrt(20 * 10), rel=1e-6)  # 20 x 10 m pixels -> square, same area
    img = read_image(reader.path(a.image))[..., 0].astype(float)
    rows, cols = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    xy = np.stack([a.origin[0] + (cols.ravel() + 0.5) * a.gsd, a.origin[1] - (rows.ravel() + 0.5) * a.gsd], -1)
    ref = _rotated_value(xy + origin[:2])
    inner = (ref[:, 0] > 1.5) & (ref[:, 0] < 8.5) & (ref[:, 1] > 1.5) & (ref[:, 1] < 13.5)
    assert inner.sum() > 20
    np.testing.assert_allclose(img.ravel()[inner], ref[inner, 2], atol=1.5)


@real
def test_corrupt_geotiff_is_one_line_error(tmp_path):
    from snapseg.importers import orthophoto

    # EPSG:3857 like the file; the tile sits in its damaged bottom-right block
    origin = (14322312.0, 4532562.0, 0.0)
    data = make_dataset(tmp_path / "d", Georef("EPSG:3857", origin), [Tile(0.0, 0.0, 0.0, 32.0, 16.0, 0.2)])
    with pytest.raises(InputError) as e:
        orthophoto.run(ortho_args(REAL / "geotiff" / "corrupt.tif", data))
    assert "corrupt.tif" in str(e.value) and "\n" not in str(e.value)


@real
def test_corrupt_geotiff_cli_exit_2(tmp_path, capsys):
    from snapseg.app.cli import main

    origin = (14322312.0, 4532562.0, 0.0)
    data = make_dataset(tmp_path / "d", Georef("EPSG:3857", origin), [Tile(0.0, 0.0, 0.0, 32.0, 16.0, 0.2)])
    rc = main(["import", "orthophoto", str(REAL / "geotiff" / "corrupt.tif"), "--data", str(data)])
    cap = capsys.readouterr()
    assert rc == 2 and len(cap.err.strip().splitlines()) == 1 and "corrupt.tif" in cap.err


@real
def test_real_geotiff_rgb_byte(tmp_path):
    """RGB.byte.tif (EPSG:32618, 300 m pixels): same CRS, cut on its grid; pixels equal the file's."""
    import rasterio

    from snapseg.data.images import read_image
    from snapseg.importers import orthophoto

    src = REAL / "geotiff" / "RGB.byte.tif"
    with rasterio.open(src) as ds:
        full, t = ds.read(), ds.transform
    origin = (t.c + 400 * t.a, t.f + 300 * t.e, 0.0)  # pixel corner (400, 300)
    data = make_dataset(tmp_path / "d", Georef("EPSG:32618", origin), [Tile(0.0, 0.0, 0.0, 3000.0, 1200.0, 10.0)])
    orthophoto.run(ortho_args(src, data, "--margin", "0"))
    a = DatasetReader(data).segment("s0").aerial[0]
    img = read_image(data / a.image)
    c0, r0 = round((a.origin[0] + origin[0] - t.c) / t.a), round((t.f - a.origin[1] - origin[1]) / -t.e)
    assert a.gsd == t.a and img.shape[:2] == (4, 10)  # 3000 x 1200 m on the 300.04 m grid
    np.testing.assert_array_equal(img.transpose(2, 0, 1), full[:, r0 : r0 + img.shape[0], c0 : c0 + img.shape[1]])


@real
def test_world_file_orthophoto_in_feet(tmp_path):
    """autzen.jpg + autzen.wld (US-feet Lambert, autzen-srs.wkt) onto a dataset in the metric EPSG:2993
    (the same projection and datum in metres): metres = feet x 0.3048, pixel centres from the world file."""
    import cv2

    from snapseg.data.images import read_image
    from snapseg.importers import orthophoto

    A, D, B, E, C, F = (float(v) for v in (REAL / "aerial" / "autzen.wld").read_text().split())
    src = cv2.imread(str(REAL / "aerial" / "autzen.jpg"), cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32)
    col, row = 1600, 2200  # a tile around this pixel's centre
    xm, ym = (A * col + B * row + C) * 0.3048, (D * col + E * row + F) * 0.3048
    origin = (round(xm), round(ym), 0.0)
    data = make_dataset(
        tmp_path / "d", Georef("EPSG:2993", origin), [Tile(xm - origin[0], ym - origin[1], 0.4, 32.0, 16.0, 0.2)]
    )
    wkt = (REAL / "las" / "autzen-srs.wkt").read_text()
    orthophoto.run(ortho_args(REAL / "aerial" / "autzen.jpg", data, "--crs", wkt))
    a = DatasetReader(data).segment("s0").aerial[0]
    assert a.gsd == pytest.approx(0.3048, rel=1e-6)
    img = read_image(data / a.image).astype(np.float32)

    def sample(shift_ft: float) -> np.ndarray:
        """The source image, bilinearly sampled at the crop's pixel centres (shifted east by shift_ft)."""
        hh, ww = img.shape[:2]
        u, v = np.meshgrid(np.arange(ww) + 0.5, np.arange(hh) + 0.5)
        X = (a.origin[0] + origin[0] + u * a.gsd) / 0.3048 + shift_ft
        Y = (a.origin[1] + origin[1] - v * a.gsd) / 0.3048
        # world file: X = A col + B row + C, Y = D col + E row + F at pixel centres (B = D = 0 here)
        cols, rows = (X - C) / A, (Y - F) / E
        return cv2.remap(src, cols.astype(np.float32), rows.astype(np.float32), cv2.INTER_LINEAR)

    good = np.abs(sample(0.0) - img).mean()
    off = np.abs(sample(2.0) - img).mean()
    assert good < 3.0 and off > 2 * good, (good, off)


def test_kitti_orthophoto_and_relayout_end_to_end(tmp_path, capsys):
    """import kitti -> import orthophoto (no CRS on either side: the file is in KITTI's world frame) ->
    snapseg layout with other tiles: the orthophoto is re-attached to the new segments."""
    from affine import Affine

    from snapseg.app.cli import main

    out = tmp_path / "out"
    assert main(["import", "kitti", str(make_kitti(tmp_path / "kitti")), "--sequence", "00", "--out", str(out)]) == 0
    rgb = np.full((3, 240, 300), 90, np.uint8)
    write_geotiff(tmp_path / "sat.tif", None, Affine(0.5, 0, -50.0, 0, -0.5, 60.0), rgb)
    assert main(["import", "orthophoto", str(tmp_path / "sat.tif"), "--data", str(out)]) == 0
    assert json.loads((out / "capture.json").read_text())["orthophotos"][0]["id"] == "sat"
    assert main(["layout", "--data", str(out), "--tile-length", "32", "--tile-width", "16"]) == 0, (
        capsys.readouterr().err
    )
    reader = DatasetReader(out)
    reader.validate()
    for seg in reader.segments():
        assert seg.tiles[0].tile.length == 32
        (a,) = seg.aerial
        assert a.id == "sat" and a.gsd == 0.5 and (out / a.image).is_file()


@real
def test_kitti_real_semantickitti_scan(tmp_path):
    """The real SemanticKITTI sweep as frame 0 of a sequence: voxel-downsampled, labels kept per point."""
    import shutil

    from snapseg.importers import kitti

    root = make_kitti(tmp_path / "kitti")
    seq = root / "sequences" / "00"
    shutil.copyfile(REAL / "semantickitti" / "000000.bin", seq / "velodyne" / "000000.bin")
    shutil.copyfile(REAL / "semantickitti" / "000000.label", seq / "labels" / "000000.label")
    (tmp_path / "o").mkdir()
    cap = kitti.read(kitti_args(root, "--max-frames", "1", "--voxel", "0.2"), tmp_path / "o")
    xyz, labels = read_labelled_points(tmp_path / "o" / cap.points[0].file)
    raw = np.fromfile(REAL / "semantickitti" / "000000.bin", np.float32).reshape(-1, 4)
    raw_labels = np.fromfile(REAL / "semantickitti" / "000000.label", np.uint32)
    assert 10_000 < len(xyz) < len(raw)
    # frame 0: world = its own velodyne frame; each kept point is one of the scan's, with its own label
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(raw[:, :3].astype(np.float64)).query(xyz)
    assert dist.max() < 1e-5
    assert (raw_labels[idx] == (labels.astype(np.int64) & 0xFFFFFFFF)).mean() > 0.999  # exact duplicates aside
    # no two kept points share a 0.2 m voxel
    cells = np.floor(xyz / 0.2).astype(np.int64)
    assert len(np.unique(cells, axis=0)) == len(cells)
