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

from snapseg.cli import main
from snapseg.data.dataset import CameraSpec, DatasetReader
from snapseg.data.pointio import read_points
from snapseg.importers.export_colmap import camera_model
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
