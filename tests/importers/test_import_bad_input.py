"""Damaged COLMAP / OpenSfM input: exit 2, one line naming the file and the problem, nothing written.

Small COLMAP models are written by pycolmap and then damaged by hand (truncated files, absurd counts, broken
cross references, zero / non-finite quaternions); the OpenSfM cases damage a copy of the real Berlin
reconstruction in ../shared/realdata."""

from __future__ import annotations

import argparse
import json
import math
import struct
from pathlib import Path

import numpy as np
import pycolmap  # a dependency (pyproject): a missing one must fail, not skip
import pytest
from PIL import Image

from snapseg.app.cli import main
from snapseg.importers import colmap as colmap_imp
from snapseg.importers import colmap_files

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
BERLIN = REAL / "opensfm_berlin"
real = pytest.mark.skipif(not BERLIN.is_dir(), reason=f"real data folder {BERLIN} is absent (fresh clone)")

W, H = 64, 48
NAMES = ["a/000.png", "a/001.png", "a/002.png"]


def level_camera(yaw: float) -> np.ndarray:
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    return np.column_stack([right, np.cross(fwd, right), fwd])


def build_model() -> pycolmap.Reconstruction:
    """Three level cameras along x looking at 30 points in front of them, with exact tracks."""
    rng = np.random.default_rng(0)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[40.0, 40.0, 32.0, 24.0], camera_id=1)
    )
    pts = np.column_stack([rng.uniform(6, 12, 30), rng.uniform(-3, 3, 30), rng.uniform(0, 3, 30)])
    obs = {}
    for iid, name in enumerate(NAMES, 1):
        R_wc, C = level_camera(0.05 * iid), np.array([iid, 0.0, 1.5])
        cam = rec.cameras[1]
        kps = []
        for j, X in enumerate(pts):
            uv = cam.img_from_cam(R_wc.T @ (X - C))
            if uv is not None and 0 <= uv[0] < W and 0 <= uv[1] < H:
                kps.append((j, np.asarray(uv, np.float64)))
        obs[iid] = kps
        im = pycolmap.Image(
            name=name,
            points2D=pycolmap.Point2DList([pycolmap.Point2D(uv) for _, uv in kps]),
            camera_id=1,
            image_id=iid,
        )
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R_wc.T), -R_wc.T @ C))
    for j, X in enumerate(pts):
        track = pycolmap.Track()
        for iid, kps in obs.items():
            for k, (jj, _) in enumerate(kps):
                if jj == j:
                    track.add_element(iid, k)
        if track.length():
            rec.add_point3D_with_id(j + 1, pycolmap.Point3D(xyz=X, track=track, color=np.zeros(3, np.uint8)))
    return rec


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    """``bin/`` and ``txt/`` models (with rigs and frames) and their ``images/``."""
    root = tmp_path_factory.mktemp("colmap")
    rec = build_model()
    for fmt in ("bin", "txt"):
        (root / fmt).mkdir()
        (rec.write_binary if fmt == "bin" else rec.write_text)(str(root / fmt))
    for name in NAMES:
        (root / "images" / name).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(root / "images" / name)
    return root


def copy_model(models: Path, fmt: str, tmp: Path, legacy: bool = False) -> Path:
    """A copy of the ``fmt`` model in ``tmp/sparse``; ``legacy``: without rigs and frames (COLMAP < 3.12)."""
    out = tmp / "sparse"
    out.mkdir()
    for f in (models / fmt).iterdir():
        if not (legacy and f.stem in ("rigs", "frames")):
            (out / f.name).write_bytes(f.read_bytes())
    return out


def refused(capsys, tmp: Path, sparse: Path, file: str, match: str = "") -> str:
    out = tmp / "out"
    code = main(["import", "colmap", str(sparse), "--images", str(sparse.parent.parent / "images"), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    assert str(sparse / file) in err if file else str(sparse) in err, err
    assert match in err, err
    assert not out.exists() and not [p for p in tmp.iterdir() if p.name.startswith(".")]  # nothing written
    return err


def imports(tmp: Path, sparse: Path, images: Path):
    """The capture read from ``sparse`` (world z-up as it is), its images placed under ``tmp/out``."""
    p = argparse.ArgumentParser()
    colmap_imp.add_arguments(p)
    return colmap_imp.read(p.parse_args([str(sparse), "--images", str(images), "--up", "z"]), tmp / "out")


# --------------------------------------------------------------------------------------------------
# valid models pass the checks
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["bin", "txt"])
@pytest.mark.parametrize("legacy", [False, True])
def test_valid_models_pass(models, tmp_path, fmt, legacy):
    sparse = copy_model(models, fmt, tmp_path, legacy)
    colmap_files.check_model(sparse)
    cap = imports(tmp_path, sparse, models / "images")
    assert [v.id for v in cap.views] == NAMES


# --------------------------------------------------------------------------------------------------
# damaged binary models
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("file", ["cameras.bin", "images.bin", "points3D.bin", "frames.bin", "rigs.bin"])
@pytest.mark.parametrize("cut", [0.3, 0.6, 0.97])
def test_truncated_binary_file(models, tmp_path, capsys, file, cut):
    sparse = copy_model(models, "bin", tmp_path)
    data = (sparse / file).read_bytes()
    (sparse / file).write_bytes(data[: int(len(data) * cut)])
    refused(capsys, tmp_path, sparse, file)


@pytest.mark.parametrize("file", ["cameras.bin", "images.bin", "points3D.bin", "frames.bin", "rigs.bin"])
@pytest.mark.parametrize("count", [10**12, 2**64 - 1])
def test_absurd_count(models, tmp_path, capsys, file, count):
    """Before: MemoryError std::bad_alloc, IndexError unordered_map::at, or (points3D.bin) no end at all."""
    sparse = copy_model(models, "bin", tmp_path)
    data = bytearray((sparse / file).read_bytes())
    data[:8] = struct.pack("<Q", count)
    (sparse / file).write_bytes(bytes(data))
    err = refused(capsys, tmp_path, sparse, file, f"says {count} ")
    assert "damaged or truncated" in err


@pytest.mark.parametrize("file", ["cameras.bin", "images.bin", "points3D.bin"])
def test_trailing_bytes(models, tmp_path, capsys, file):
    sparse = copy_model(models, "bin", tmp_path)
    (sparse / file).write_bytes((sparse / file).read_bytes() + b"\0" * 13)
    refused(capsys, tmp_path, sparse, file, "13 bytes after the last record")


def test_binary_cross_references(models, tmp_path, capsys):
    """An image naming a camera that does not exist; a track naming a 2D point an image does not have."""
    sparse = copy_model(models, "bin", tmp_path)
    data = bytearray((sparse / "images.bin").read_bytes())
    data[8 + 4 + 56 : 8 + 4 + 56 + 4] = struct.pack("<I", 9)  # camera id of the first image
    (sparse / "images.bin").write_bytes(bytes(data))
    refused(capsys, tmp_path, sparse, "images.bin", "camera 9 is not in cameras.bin")

    (tmp_path / "b").mkdir()
    sparse = copy_model(models, "bin", tmp_path / "b")
    data = bytearray((sparse / "points3D.bin").read_bytes())
    data[8 + 51 + 4 : 8 + 51 + 8] = struct.pack("<I", 999)  # point2D index of the first track element
    (sparse / "points3D.bin").write_bytes(bytes(data))
    refused(capsys, tmp_path / "b", sparse, "points3D.bin", "names 2D point 999")


def test_pycolmap_errors_become_one_line(models, tmp_path, capsys, monkeypatch):
    """Whatever the checks miss: pycolmap's exception (here IndexError unordered_map::at) as one line."""
    monkeypatch.setattr(colmap_imp, "check_model", lambda path: None)
    sparse = copy_model(models, "bin", tmp_path)
    data = bytearray((sparse / "images.bin").read_bytes())
    data[:8] = struct.pack("<Q", 10**12)
    (sparse / "images.bin").write_bytes(bytes(data))
    refused(capsys, tmp_path, sparse, "", "cannot read the COLMAP model")


# --------------------------------------------------------------------------------------------------
# damaged text models
# --------------------------------------------------------------------------------------------------
def edit(path: Path, fn) -> None:
    path.write_text(fn(path.read_text()))


def data_lines(text: str) -> list[str]:
    return [x for x in text.splitlines() if x.strip() and not x.startswith("#")]


def test_text_truncated_images(models, tmp_path, capsys):
    """The last image's 2D points line is missing: COLMAP drops the image silently."""
    sparse = copy_model(models, "txt", tmp_path, legacy=True)
    edit(sparse / "images.txt", lambda t: "\n".join(t.splitlines()[:-1]) + "\n")
    refused(capsys, tmp_path, sparse, "images.txt", "line of 2D points is missing")


@pytest.mark.parametrize(
    "file,change,match",
    [
        ("cameras.txt", lambda t: t.replace("PINHOLE 64 48 40 40 32 24", "PINHOLE 64 48 40 40 32"), "needs 4"),
        ("cameras.txt", lambda t: t.replace("PINHOLE 64", "PINHOL 64"), "unknown camera model"),
        ("images.txt", lambda t: t.replace(" 1 a/000.png", " 7 a/000.png"), "camera 7 is not in cameras.txt"),
        ("points3D.txt", lambda t: t[: t.rindex(" ")], "expected POINT3D_ID"),
        ("points3D.txt", lambda t: t.replace("\n1 ", "\n1x ", 1), "expected numbers"),
    ],
)
def test_text_damage(models, tmp_path, capsys, file, change, match):
    sparse = copy_model(models, "txt", tmp_path, legacy=True)
    before = (sparse / file).read_text()
    edit(sparse / file, change)
    assert (sparse / file).read_text() != before
    refused(capsys, tmp_path, sparse, file, match)


def test_text_track_names_missing_image(models, tmp_path, capsys):
    sparse = copy_model(models, "txt", tmp_path, legacy=True)
    lines = (sparse / "points3D.txt").read_text().splitlines()
    k = next(i for i, x in enumerate(lines) if x and not x.startswith("#"))
    f = lines[k].split()
    f[8] = "42"  # the image id of its first track element
    lines[k] = " ".join(f)
    (sparse / "points3D.txt").write_text("\n".join(lines) + "\n")
    refused(capsys, tmp_path, sparse, "points3D.txt", "image 42, which is not in the model")


# --------------------------------------------------------------------------------------------------
# quaternions
# --------------------------------------------------------------------------------------------------
QUAT_AT = {"images.bin": 8 + 4, "frames.bin": 8 + 8}  # byte offset of the first record's qw


def set_binary_quat(path: Path, q) -> None:
    data = bytearray(path.read_bytes())
    at = QUAT_AT[path.name]
    data[at : at + 32] = struct.pack("<4d", *q)
    path.write_bytes(bytes(data))


def set_text_quat(path: Path, q) -> None:
    lines = path.read_text().splitlines()
    k = next(i for i, x in enumerate(lines) if x and not x.startswith("#"))
    f = lines[k].split()
    at = 1 if path.name == "images.txt" else 2
    f[at : at + 4] = [repr(float(v)) if math.isfinite(v) else str(v) for v in q]
    lines[k] = " ".join(f)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 0.0), (1.0, math.inf, 0.0, 0.0)])
@pytest.mark.parametrize(
    "fmt,legacy,file",
    [("bin", True, "images"), ("bin", False, "frames"), ("txt", True, "images"), ("txt", False, "frames")],
)
def test_impossible_quaternion_refused(models, tmp_path, capsys, q, fmt, legacy, file):
    """Before: a zero quaternion became the identity rotation, silently."""
    sparse = copy_model(models, fmt, tmp_path, legacy)
    (set_binary_quat if fmt == "bin" else set_text_quat)(sparse / f"{file}.{fmt}", q)
    err = refused(capsys, tmp_path, sparse, f"{file}.{fmt}", "cannot be a pose")
    assert ("'a/000.png'" in err) if legacy else ("image id 1" in err or "'a/000.png'" in err), err


@pytest.mark.parametrize(
    "fmt,legacy,file", [("bin", True, "images"), ("bin", False, "frames"), ("txt", True, "images")]
)
def test_non_unit_quaternion_normalised(models, tmp_path, fmt, legacy, file):
    """pycolmap keeps a non-unit quaternion as read (its matrix is then no rotation): normalised on import."""
    (tmp_path / "ref").mkdir()
    ref = imports(tmp_path / "ref", copy_model(models, fmt, tmp_path / "ref", legacy), models / "images")
    sparse = copy_model(models, fmt, tmp_path, legacy)
    im = pycolmap.Reconstruction(str(sparse)).images[1]
    x, y, z, w = im.cam_from_world().rotation.quat
    (set_binary_quat if fmt == "bin" else set_text_quat)(sparse / f"{file}.{fmt}", (3 * w, 3 * x, 3 * y, 3 * z))
    cap = imports(tmp_path, sparse, models / "images")
    for a, b in zip(cap.views, ref.views):
        R = a.world_T_cam[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(a.world_T_cam, b.world_T_cam, atol=1e-12)


# --------------------------------------------------------------------------------------------------
# OpenSfM
# --------------------------------------------------------------------------------------------------
@real
@pytest.mark.parametrize("field,value", [("rotation", math.nan), ("translation", math.nan), ("rotation", math.inf)])
def test_opensfm_nonfinite_shot_refused(tmp_path, capsys, field, value):
    """Before: the shot vanished from the dataset while the summary still counted 3 views."""
    recs = json.loads((BERLIN / "reconstruction_example.json").read_text())
    shot = sorted(recs[0]["shots"])[1]
    recs[0]["shots"][shot][field][0] = value
    rec_json = tmp_path / "reconstruction.json"
    rec_json.write_text(json.dumps(recs))
    out = tmp_path / "out"
    code = main(["import", "opensfm", str(rec_json), "--images", str(BERLIN / "images"), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert str(rec_json) in err and f"shot {shot!r}" in err and "must be finite" in err, err
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
