"""`snapseg export` on the tiny synthetic city (two segments, no CRS: exported with --crs/--origin).

Expected values come from the dataset's own records (view and query poses, cameras, point files), never from
the exporter's code; the round trip goes through the importers' CLI.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pycolmap  # a dependency (pyproject): a missing one must fail, not skip
import pytest

from snapseg.app.cli import main
from snapseg.data.dataset import CameraSpec, DatasetReader
from snapseg.data.pointio import read_points
from snapseg.exporters.colmap import camera_model
from snapseg.importers.georeference import read_locations
from snapseg.infra.errors import InputError
from snapseg.synth import generate

CRS = "EPSG:32633"
ORIGIN = (391000.0, 5819000.0, 30.0)
SIM = (0.37, 25.0, 10.0, -20.0, 3.0)  # S, heading (deg), tx, ty, tz of the model frame


def _args(out: Path, *extra: str) -> list[str]:
    return ["--out", str(out), "--crs", CRS, "--origin", ",".join(map(str, ORIGIN)), *extra]


@pytest.fixture(scope="module")
def city(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("export") / "city", preset="tiny", segments=2, seed=0, workers=1)


@pytest.fixture(scope="module")
def exported(city, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("exported") / "plain"
    assert main(["export", str(city), *_args(out)]) == 0
    return out


@pytest.fixture(scope="module")
def exported_sim(city, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("exported") / "sim"
    assert main(["export", str(city), *_args(out, "--model-similarity", ",".join(map(str, SIM)))]) == 0
    return out


def _records(root: Path) -> dict:
    """COLMAP image name -> View, from the dataset's records: map views and queries, each image once."""
    reader = DatasetReader(root)
    views = [v for s in reader.segments() for v in s.views] + [q.view for q in reader.queries()]
    return {f"{v.sequence}/{Path(v.image).name}": v for v in views}


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle (rad) of the rotation Ra^T Rb."""
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(np.arccos(np.clip(c, -1, 1)))


def _rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _model_poses(model: Path) -> tuple[pycolmap.Reconstruction, dict]:
    rec = pycolmap.Reconstruction(str(model))
    out = {}
    for im in rec.images.values():
        M = np.asarray(im.cam_from_world().matrix())
        out[im.name] = (M[:, :3].T, -M[:, :3].T @ M[:, 3], rec.cameras[im.camera_id])
    return rec, out


def _check_model(model: Path, city: Path, sim: tuple | None) -> None:
    """Every camera centre and rotation of the model equals the records' (CRS, or the similarity applied)."""
    records = _records(city)
    rec, poses = _model_poses(model)
    assert set(poses) == set(records) and len(poses) == 36  # 2 x 14 map views + 2 x 4 queries
    s, R, t = (1.0, np.eye(3), np.array(ORIGIN)) if sim is None else (sim[0], _rz(sim[1]), np.array(sim[2:]))
    dc, dr = 0.0, 0.0
    for name, (R_model, c_model, cam) in poses.items():
        T = records[name].world_T_cam
        dc = max(dc, float(np.abs(c_model - (s * R @ T[:3, 3] + t)).max()))
        dr = max(dr, _angle(R_model, R @ T[:3, :3]))
        c = records[name].camera
        assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (c.width, c.height)
        np.testing.assert_allclose(cam.params, [c.fx, c.fy, c.cx, c.cy], rtol=0, atol=1e-12)
    print(f"model {'CRS' if sim is None else 'similarity'}: max centre error {dc:.2e} m, rotation {dr:.2e} rad")
    assert dc < 1e-6 and dr < 1e-6


def test_colmap_model_in_the_crs(exported, city):
    _check_model(exported / "colmap", city, None)


def test_colmap_model_with_a_similarity(exported_sim, city):
    _check_model(exported_sim / "colmap", city, SIM)
    doc = json.loads((exported_sim / "export.json").read_text())
    assert doc["model_similarity"]["scale"] == SIM[0] and doc["model_similarity"]["heading_deg"] == pytest.approx(25)
    assert doc["crs"] == CRS and doc["origin"] == list(ORIGIN)


def test_sfm_points_and_images(exported, city):
    reader = DatasetReader(city)
    xyz = np.concatenate(
        [read_points(reader.path(p.file))[0] for s in reader.segments() for p in s.points if p.kind == "sfm"]
    )
    rec = pycolmap.Reconstruction(str(exported / "colmap"))
    got = np.array([p.xyz for p in rec.points3D.values()])
    assert len(got) == len(xyz) > 0 and all(p.track.length() == 0 for p in rec.points3D.values())
    np.testing.assert_allclose(np.sort(got, axis=0), np.sort(xyz + np.array(ORIGIN), axis=0), rtol=0, atol=1e-6)
    for name, v in _records(city).items():
        assert (exported / "images" / name).read_bytes() == reader.path(v.image).read_bytes()


def test_locations_are_the_true_crs_centres(exported_sim, city):
    rows = read_locations(exported_sim / "locations.csv")  # the importer's own parser
    records = _records(city)
    assert set(rows) == set(records)
    for name, v in records.items():
        np.testing.assert_allclose(rows[name], v.world_T_cam[:3, 3] + np.array(ORIGIN), rtol=0, atol=1e-6)


@pytest.mark.parametrize("up", ["z", "auto"])
def test_round_trip_through_import_colmap_locations(exported_sim, city, tmp_path, up):
    """import colmap --locations of the similarity export gives back the CRS poses (1 cm, 0.01 deg) with
    --up z (the similarity keeps the model's z up). --up auto (the default) estimates up from the cameras:
    measured 0.22 deg off on the tiny city (the backpack queries roll), 4.2 m at 2.3 km: bounded only."""
    d = tmp_path / "imported"
    x = exported_sim
    argv = ["import", "colmap", str(x / "colmap"), "--images", str(x / "images"), "--out", str(d)]
    assert main([*argv, "--locations", str(x / "locations.csv"), "--crs", CRS, "--up", up]) == 0
    reader = DatasetReader(d)
    assert reader.georef.crs == CRS
    capture = json.loads((d / "capture.json").read_text())
    got = {v["id"]: (np.array(v["world_T_cam"]), v["sequence"]) for v in capture["views"]}
    records = _records(city)
    assert set(got) == set(records)
    dc, dr = 0.0, 0.0
    for name, v in records.items():
        T, seq = got[name]
        assert seq == v.sequence  # the first folder of the image name
        centre = T[:3, 3] + np.array(reader.georef.origin)
        dc = max(dc, float(np.linalg.norm(centre - (v.world_T_cam[:3, 3] + np.array(ORIGIN)))))
        dr = max(dr, math.degrees(_angle(T[:3, :3], v.world_T_cam[:3, :3])))
    scale = capture["georeference"]["scale"]
    print(f"round trip --up {up}: centres within {dc * 1000:.4f} mm, rotations within {dr:.2e} deg, scale {scale}")
    if up == "auto":
        assert dr < 0.5 and abs(scale * SIM[0] - 1) < 1e-3
        return
    assert abs(scale - 1 / SIM[0]) < 1e-9
    assert dc < 0.01 and dr < 0.01


def test_round_trip_of_the_crs_model(exported, city, tmp_path):
    """import colmap --crs --up z of the plain export: the model is already in the CRS."""
    d = tmp_path / "imported"
    x = exported
    argv = ["import", "colmap", str(x / "colmap"), "--images", str(x / "images"), "--out", str(d), "--crs", CRS]
    assert main(argv) == 0
    reader = DatasetReader(d)
    capture = json.loads((d / "capture.json").read_text())
    records = _records(city)
    for v in capture["views"]:
        T, ref = np.array(v["world_T_cam"]), records[v["id"]].world_T_cam
        np.testing.assert_allclose(T[:3, 3] + reader.georef.origin, ref[:3, 3] + ORIGIN, rtol=0, atol=1e-6)
        assert _angle(T[:3, :3], ref[:3, :3]) < 1e-6
    # exported again: a dataset with its own CRS, one SfM file shared by both segments, no LiDAR, no aerial
    again = tmp_path / "again"
    assert main(["export", str(d), "--out", str(again)]) == 0
    doc = json.loads((again / "export.json").read_text())
    with np.load(d / "points" / "sfm.npz") as z:
        xyz, colors = z["xyz"], z["colors"]
    assert doc["crs"] == CRS and doc["counts"]["sfm_points"] == len(xyz) and doc["orthophoto"] is None
    assert not (again / "lidar").exists() and not (again / "orthophoto.tif").exists()
    rec = pycolmap.Reconstruction(str(again / "colmap"))
    got = np.array([np.r_[p.xyz, p.color] for p in rec.points3D.values()])
    want = np.column_stack([xyz + reader.georef.origin, colors])
    np.testing.assert_allclose(np.sort(got, axis=0), np.sort(want, axis=0), rtol=0, atol=1e-6)


# --- LiDAR: LAS/LAZ with CRS and classes ------------------------------------------------------------
# the documented codes, written out here: snapseg ids 0-9, the synthetic extras 10-14, anything else -> 1
EXPECTED_CODES = {0: 11, 1: 64, 2: 65, 3: 6, 4: 5, 5: 66, 6: 67, 7: 68, 8: 69, 9: 70, 10: 71, 11: 72, 12: 73, 13: 74}
EXPECTED_CODES[14] = 75


def _lidar(city: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    reader = DatasetReader(city)
    return {s.id: read_points(reader.path(p.file)) for s in reader.segments() for p in s.points if p.kind == "lidar"}


def test_las_files_hold_crs_coordinates_and_classes(exported, city):
    import laspy
    from pyproj import CRS as ProjCRS

    for sid, (xyz, labels) in _lidar(city).items():
        las = laspy.read(exported / "lidar" / f"{sid}.laz")
        assert las.header.version == "1.4" and las.header.point_format.id == 6
        assert las.header.parse_crs().equals(ProjCRS(CRS))
        np.testing.assert_array_equal(las.header.scales, [1e-4] * 3)
        got = np.column_stack([las.x, las.y, las.z])
        assert len(got) == len(xyz)
        err = float(np.abs(got - (xyz + np.array(ORIGIN))).max())
        print(f"{sid}: {len(got)} points, max coordinate error {err * 1000:.4f} mm")
        assert err <= 0.5e-4 + 1e-9  # half a 0.1 mm step
        want = np.array([EXPECTED_CODES.get(int(v), 1) for v in labels], np.uint8)
        np.testing.assert_array_equal(np.asarray(las.classification), want)
        assert {5, 6, 11, 64} <= set(np.unique(want).tolist())  # the city has road, sidewalk, building, tree


@pytest.fixture(scope="module")
def city_crs(city, tmp_path_factory) -> Path:
    """A copy of the city whose dataset.json states the export's CRS and origin."""
    copy = tmp_path_factory.mktemp("crs") / "city"
    shutil.copytree(city, copy)
    meta = json.loads((copy / "dataset.json").read_text())
    meta.update(crs=CRS, origin=list(ORIGIN))
    (copy / "dataset.json").write_text(json.dumps(meta))
    return copy


def test_import_points_restores_every_label(exported, city, city_crs):
    from snapseg.data.classes import get_class_map

    files = sorted(str(p) for p in (exported / "lidar").glob("*.laz"))
    classes = str(exported / "classes.json")
    assert main(["import", "points", *files, "--data", str(city_crs), "--classes", classes]) == 0
    reader = DatasetReader(city_crs)
    snapseg_map, exported_map = get_class_map("snapseg"), get_class_map(classes)
    for sid, (_, labels) in _lidar(city).items():
        (rec,) = [p for p in reader.segment(sid).points if p.file.endswith(f"{sid}.laz")]
        assert rec.class_map == classes and rec.kind == "lidar"
        _, codes = read_points(rec.file)
        np.testing.assert_array_equal(exported_map.apply(codes), snapseg_map.apply(labels))


# --- orthophoto: one GeoTIFF mosaic ---------------------------------------------------------------------
def test_orthophoto_mosaic(exported, city):
    import rasterio
    from PIL import Image
    from pyproj import CRS as ProjCRS
    from rasterio.windows import Window

    reader = DatasetReader(city)
    aerials = [a for s in reader.segments() for a in s.aerial]
    with rasterio.open(exported / "orthophoto.tif") as ds:
        assert ProjCRS(ds.crs.to_wkt()).equals(ProjCRS(CRS)) and ds.count == 3 and ds.dtypes[0] == "uint8"
        assert ds.profile["compress"] == "deflate" and ds.profile["tiled"]
        t = ds.transform
        assert t.a == pytest.approx(0.2) and t.e == pytest.approx(-0.2) and t.b == t.d == 0
        mask = ds.read_masks(1)
        for a in aerials:
            img = np.asarray(Image.open(reader.path(a.image)).convert("RGB"))
            col, row = (a.origin[0] + ORIGIN[0] - t.c) / t.a, (t.f - a.origin[1] - ORIGIN[1]) / -t.e
            assert abs(col - round(col)) < 1e-6 and abs(row - round(row)) < 1e-6
            w = Window(round(col), round(row), img.shape[1], img.shape[0])
            np.testing.assert_array_equal(ds.read(window=w).transpose(1, 2, 0), img)
            assert (mask[w.toslices()] == 255).all()
        assert int((mask == 255).sum()) == sum(
            np.asarray(Image.open(reader.path(a.image))).shape[0]
            * np.asarray(Image.open(reader.path(a.image))).shape[1]
            for a in aerials
        )  # nodata everywhere else (the two tiles do not overlap)


def test_import_orthophoto_crops_the_same_pixels(exported, city, city_crs):
    from PIL import Image

    assert main(["import", "orthophoto", str(exported / "orthophoto.tif"), "--data", str(city_crs), "--id", "x"]) == 0
    reader, orig = DatasetReader(city_crs), DatasetReader(city)
    for sid in reader.segment_ids:
        (a,) = [a for a in orig.segment(sid).aerial]
        (b,) = [b for b in reader.segment(sid).aerial if b.id == "x"]
        assert b.gsd == pytest.approx(a.gsd, abs=1e-9)
        dc, dr = (a.origin[0] - b.origin[0]) / a.gsd, (b.origin[1] - a.origin[1]) / a.gsd
        assert abs(dc - round(dc)) < 1e-6 and abs(dr - round(dr)) < 1e-6 and round(dc) >= 0 and round(dr) >= 0
        ia = np.asarray(Image.open(orig.path(a.image)).convert("RGB"))
        ib = np.asarray(Image.open(reader.path(b.image)).convert("RGB"))
        r, c = round(dr), round(dc)
        np.testing.assert_array_equal(ib[r : r + ia.shape[0], c : c + ia.shape[1]], ia)


def test_a_dataset_with_its_own_crs(city_crs, tmp_path, capsys):
    from snapseg.app import api

    out = tmp_path / "x"
    doc = api.export(city_crs, out)
    assert doc == json.loads((out / "export.json").read_text())
    assert doc["crs"] == CRS and doc["origin"] == list(ORIGIN)
    capsys.readouterr()
    _refused(capsys, ["export", str(city_crs), *_args(tmp_path / "y")], tmp_path / "y", "has its own CRS")


# --- refusals: exit 2, one line, nothing written ------------------------------------------------------
def _refused(capsys, argv: list[str], out: Path, words: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err, err
    assert not out.exists() or not any(p for p in out.iterdir() if p.name != "keep")


def test_refuses_a_dataset_without_crs(city, tmp_path, capsys):
    out = tmp_path / "x"
    _refused(capsys, ["export", str(city), "--out", str(out)], out, "dataset.json: has no CRS")
    _refused(capsys, ["export", str(city), "--out", str(out), "--crs", CRS], out, "has no CRS")
    _refused(capsys, ["export", str(city), *_args(out)[:2], "--crs", "EPSG:4326", "--origin", "1,2"], out, "projected")


def test_refuses_a_non_empty_out(city, tmp_path, capsys):
    out = tmp_path / "x"
    out.mkdir()
    (out / "keep").write_text("mine")
    _refused(capsys, ["export", str(city), *_args(out)], out, "not empty; pass --overwrite")
    assert (out / "keep").read_text() == "mine"
    before = sorted(p.relative_to(city) for p in city.rglob("*"))
    assert main(["export", str(city), *_args(city, "--overwrite")]) == 2  # --out the dataset itself
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is the dataset" in err, err
    assert sorted(p.relative_to(city) for p in city.rglob("*")) == before


def test_refuses_an_unknown_camera_model(city, tmp_path, capsys):
    with pytest.raises(InputError, match="no COLMAP equivalent"):
        camera_model(CameraSpec("equirectangular", 96, 64, 40, 40, 48, 32, []), "v0")
    copy = tmp_path / "city"
    shutil.copytree(city, copy)
    seg = copy / "segments" / "s0000" / "segment.json"
    doc = json.loads(seg.read_text())
    doc["views"][0]["camera"]["model"] = "equirectangular"
    seg.write_text(json.dumps(doc))
    out = tmp_path / "x"
    _refused(capsys, ["export", str(copy), *_args(out)], out, "camera.model")


def test_refuses_aerial_tiles_of_different_gsd(city, tmp_path, capsys):
    copy = tmp_path / "city"
    shutil.copytree(city, copy)
    seg = copy / "segments" / "s0001" / "segment.json"
    doc = json.loads(seg.read_text())
    doc["aerial"][0]["gsd"] = 0.25
    seg.write_text(json.dumps(doc))
    out = tmp_path / "x"
    _refused(capsys, ["export", str(copy), *_args(out)], out, "aerial tiles of different gsd (0.2, 0.25 m)")


def test_refuses_aerial_tiles_off_one_grid(city, tmp_path, capsys):
    copy = tmp_path / "city"
    shutil.copytree(city, copy)
    seg = copy / "segments" / "s0001" / "segment.json"
    doc = json.loads(seg.read_text())
    doc["aerial"][0]["origin"][0] += 0.05  # a quarter pixel
    seg.write_text(json.dumps(doc))
    out = tmp_path / "x"
    _refused(capsys, ["export", str(copy), *_args(out)], out, "0.25 pixel off the mosaic's grid")


@pytest.mark.parametrize(
    ("dist", "model"), [([0.1, -0.02, 0.001, 0.002, 0.0], "OPENCV"), ([0.1, -0.02, 0.001, 0.002, 0.01], "FULL_OPENCV")]
)
def test_distorted_cameras_round_trip(city, tmp_path, dist, model):
    """Distortion goes out as OPENCV / FULL_OPENCV and comes back from `import colmap` as it was."""
    copy = tmp_path / "city"
    shutil.copytree(city, copy)
    for seg in (copy / "segments").glob("*/segment.json"):
        doc = json.loads(seg.read_text())
        for v in doc["views"]:
            v["camera"]["dist"] = dist
        seg.write_text(json.dumps(doc))
    out, back = tmp_path / "x", tmp_path / "back"
    assert main(["export", str(copy), *_args(out)]) == 0
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    assert model in {c.model.name for c in rec.cameras.values()}
    argv = ["import", "colmap", str(out / "colmap"), "--images", str(out / "images"), "--out", str(back)]
    assert main([*argv, "--crs", CRS]) == 0
    records = _records(copy)
    for v in json.loads((back / "capture.json").read_text())["views"]:
        want = records[v["id"]].camera
        assert v["camera"]["dist"] == pytest.approx(list(want.dist), abs=1e-15)
        assert [v["camera"][k] for k in ("fx", "fy", "cx", "cy")] == [want.fx, want.fy, want.cx, want.cy]


def test_other_camera_models():
    assert camera_model(CameraSpec("pinhole", 9, 9, 5, 6, 4, 4, [0.1, 0.2, 0.01, 0.02, 0]), "v") == (
        "OPENCV",
        [5.0, 6.0, 4.0, 4.0, 0.1, 0.2, 0.01, 0.02],
    )
    assert camera_model(CameraSpec("pinhole", 9, 9, 5, 6, 4, 4, [0.1, 0.2, 0.01, 0.02, 0.3]), "v")[0] == "FULL_OPENCV"
    assert camera_model(CameraSpec("fisheye", 9, 9, 5, 6, 4, 4, [0.1, 0.2, 0.3, 0.4]), "v") == (
        "OPENCV_FISHEYE",
        [5.0, 6.0, 4.0, 4.0, 0.1, 0.2, 0.3, 0.4],
    )


def test_import_reads_full_opencv_only_without_rational_terms():
    from snapseg.importers.colmap import camera_spec

    p = [5.0, 6.0, 4.0, 4.0, 0.1, 0.2, 0.01, 0.02, 0.3]
    assert camera_spec("FULL_OPENCV", 9, 9, [*p, 0, 0, 0], Path("m"), 1).dist == [0.1, 0.2, 0.01, 0.02, 0.3]
    with pytest.raises(InputError, match="FULL_OPENCV with k4, k5, k6"):
        camera_spec("FULL_OPENCV", 9, 9, [*p, 0.5, 0, 0], Path("m"), 1)
