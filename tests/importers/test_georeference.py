"""`snapseg import colmap|opensfm --locations FILE.csv | --gps-exif`: the robust horizontal similarity fit
against hand-made transforms (outliers, bad altitudes), a synthetic COLMAP model with a known transform end to
end through the CLI, every refusal (exit 2, one line, nothing written) and the real Berlin photos' EXIF GPS."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from snapseg.app.cli import main
from snapseg.geo.similarity import Similarity2D, fit_similarity_2d, umeyama_2d
from snapseg.infra.errors import InputError

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
BERLIN = REAL / "opensfm_berlin"
real = pytest.mark.skipif(not BERLIN.is_dir(), reason=f"real data folder {BERLIN} is absent (fresh clone)")

E0, N0 = 391400.0, 5819900.0  # UTM 33N (Berlin): the synthetic truth's CRS offset
CRS = "EPSG:32633"


# --------------------------------------------------------------------------------------------------
# the fit
# --------------------------------------------------------------------------------------------------
def truth(n: int, seed: int = 0) -> tuple[np.ndarray, Similarity2D]:
    rng = np.random.default_rng(seed)
    model = np.column_stack([rng.uniform(-20, 20, n), rng.uniform(-15, 15, n), rng.normal(0, 0.3, n)])
    return model, Similarity2D(2.5, math.radians(37.0), (E0 + 12.0, N0 - 7.0, 40.0))


def test_umeyama_2d_exact():
    model, sim = truth(5)
    dst = sim.apply(model)[:, :2]
    s, th, t = umeyama_2d(model[:, :2], dst)
    assert s == pytest.approx(2.5, rel=1e-9) and th == pytest.approx(math.radians(37.0), abs=1e-9)
    assert np.allclose(t, sim.translation[:2], atol=1e-6)


def test_fit_recovers_a_hand_made_similarity_with_outliers_and_bad_altitudes():
    rng = np.random.default_rng(1)
    model, sim = truth(30)
    target = sim.apply(model)
    target[:, :2] += rng.normal(0, 1.0, (30, 2))  # GPS noise, 1 m
    outliers = [3, 11, 19, 25]
    target[outliers, :2] += rng.choice([-1, 1], (4, 2)) * rng.uniform(40, 80, (4, 2))
    bad_alt = target.copy()
    bad_alt[:, 2] += rng.uniform(-40, 40, 30)  # phone altitudes, tens of metres off
    fit = fit_similarity_2d(model, bad_alt, noise=1.0, max_median=2.0, where="gps")
    t = fit.transform
    print(f"scale error {abs(t.scale / 2.5 - 1):.2e}, heading error {abs(math.degrees(t.heading) - 37):.3f} deg")
    assert abs(t.scale / 2.5 - 1) < 0.01 and abs(math.degrees(t.heading) - 37.0) < 0.5
    flagged = set(np.nonzero(~fit.inliers)[0].tolist())
    assert set(outliers) <= flagged and len(flagged) <= len(outliers) + 1  # a 3-sigma tail camera may go too
    assert np.allclose(t.rotation[2], [0, 0, 1]) and np.allclose(t.rotation[:, 2], [0, 0, 1])  # no tilt
    # the altitudes move only the vertical offset (a median): the horizontal fit is the same without them
    no_alt = target.copy()
    no_alt[:, 2] = np.nan
    fit2 = fit_similarity_2d(model, no_alt, noise=1.0, max_median=2.0, where="gps")
    assert fit2.transform.scale == pytest.approx(t.scale, rel=1e-12)
    assert fit2.transform.heading == pytest.approx(t.heading, abs=1e-12)
    assert fit2.transform.translation[2] == 0.0 and np.isnan(fit2.up_residuals).all()
    assert abs(t.translation[2] - 40.0) < 15  # median of +-40 m altitude errors
    assert fit.median_residual < 2.0


def test_fit_three_cameras_exact():
    model, sim = truth(3, seed=4)
    fit = fit_similarity_2d(model, sim.apply(model), noise=0.5, max_median=1.0, where="f")
    assert fit.transform.scale == pytest.approx(2.5, rel=1e-9)
    assert np.allclose(fit.transform.apply(model), sim.apply(model), atol=1e-6)
    pose = np.eye(4)
    pose[:3, 3] = model[0]
    assert np.allclose(fit.transform.apply_pose(pose)[:3, :3], sim.rotation)


@pytest.mark.parametrize(
    "case,message",
    [
        ("two", "at least 3"),
        ("clustered", "within twice their noise"),
        ("coincident", "coincide"),
        ("scrambled", "cameras agree|median horizontal residual"),
        ("noisy", "median horizontal residual"),
    ],
)
def test_fit_refusals(case, message):
    model, sim = truth(12, seed=2)
    target = sim.apply(model)
    noise = 0.5
    if case == "two":
        model, target = model[:2], target[:2]
    elif case == "clustered":  # every position within the noise of the others
        target[:, :2] = target[0, :2] + np.random.default_rng(0).uniform(-0.2, 0.2, (12, 2))
    elif case == "coincident":
        model[:] = model[0]
    elif case == "scrambled":
        target = target[np.random.default_rng(5).permutation(12)]
    elif case == "noisy":  # consistent inliers, but a median residual over 2 x noise
        target[:, :2] += np.random.default_rng(3).normal(0, 1.2, (12, 2))
        noise = 0.45
    with pytest.raises(InputError, match=message) as e:
        fit_similarity_2d(model, target, noise=noise, max_median=2 * noise, where="pos.csv")
    assert "pos.csv" in str(e.value) and len(str(e.value).splitlines()) == 1


# --------------------------------------------------------------------------------------------------
# a synthetic COLMAP model with a known transform
# --------------------------------------------------------------------------------------------------
def level_camera(yaw: float) -> np.ndarray:
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    return np.column_stack([right, np.cross(fwd, right), fwd])


def rot(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


SCALE, TILT = 0.37, rot([0.3, -0.5, 1.0], 63.0)  # model = TILT @ (true - SHIFT) * SCALE: tilted, scaled
SHIFT = np.array([5.0, -3.0, 1.0])


def synthetic_colmap(tmp: Path, n: int = 8, coincident: bool = False) -> tuple[Path, Path, dict, np.ndarray]:
    """A COLMAP text model of ``n`` level cameras and 50 points in a true local frame (x east, z up), written in
    a tilted, scaled, shifted model frame. Returns (sparse dir, images dir, name -> (true world_R_cam, true
    centre), true points (50, 3))."""
    rng = np.random.default_rng(7)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model="PINHOLE", width=64, height=48, params=[50.0, 50.0, 32.0, 24.0], camera_id=1)
    )
    cams = {}
    for k in range(n):
        yaw = 2 * math.pi * k / n + 0.3
        c = np.zeros(3) if coincident else np.array([30 * math.cos(yaw), 20 * math.sin(yaw), 1.5 + 0.1 * k])
        R_true = level_camera(yaw + 1.0)
        name = f"img{k:02d}.png"
        cams[name] = (R_true, c)
        R_m, c_m = TILT @ R_true, SCALE * TILT @ (c - SHIFT)
        cfw = pycolmap.Rigid3d(pycolmap.Rotation3d(R_m.T), -R_m.T @ c_m)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=k + 1), cfw)
        img = tmp / "images" / name
        img.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(img)
    pts = np.column_stack([rng.uniform(-30, 30, 50), rng.uniform(-20, 20, 50), rng.uniform(0, 8, 50)])
    for X in pts:
        rec.add_point3D(SCALE * TILT @ (X - SHIFT), pycolmap.Track(), np.array([1, 2, 3], np.uint8))
    sparse = tmp / "sparse"
    sparse.mkdir(exist_ok=True)
    rec.write_text(str(sparse))
    return sparse, tmp / "images", cams, pts


def write_locations(path: Path, cams: dict, noise: float = 0.0, alt_error: float = 0.0, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    lines = ["name,easting,northing,up"]
    for name, (_, c) in cams.items():
        e, n = c[:2] + rng.normal(0, noise, 2) if noise else c[:2]
        lines.append(f"{name},{E0 + e:.4f},{N0 + n:.4f},{40 + c[2] + rng.uniform(-alt_error, alt_error):.3f}")
    path.write_text("\n".join(lines) + "\n")
    return path


def colmap_argv(sparse: Path, images: Path, out: Path, *extra: str) -> list[str]:
    return ["import", "colmap", str(sparse), "--images", str(images), "--out", str(out), *extra]


def check_against_truth(out: Path, cams: dict, pts: np.ndarray) -> tuple[float, float]:
    """The imported dataset's poses and SfM points in CRS coordinates against the truth: (max centre error m,
    max rotation error deg)."""
    cap = json.loads((out / "capture.json").read_text())
    assert cap["crs"] == CRS
    origin = np.array(cap["origin"])
    truth_origin = np.array([E0, N0, 40.0])
    dc, dr = 0.0, 0.0
    for v in cap["views"]:
        T = np.array(v["world_T_cam"], np.float64).reshape(4, 4)
        R_true, c = cams[v["id"]]
        dc = max(dc, float(np.linalg.norm(T[:3, 3] + origin - (c + truth_origin))))
        cosang = (np.trace(R_true.T @ T[:3, :3]) - 1) / 2
        dr = max(dr, math.degrees(math.acos(min(1.0, max(-1.0, cosang)))))
    with np.load(out / "points" / "sfm.npz") as z:
        xyz = z["xyz"] + origin
    d = np.linalg.norm(xyz[:, None, :] - (pts + truth_origin)[None], axis=-1).min(1)
    assert d.max() < max(0.05, 2 * dc)  # the points got the same transform as the cameras
    return dc, dr


def test_colmap_locations_recover_the_known_transform(tmp_path, capsys):
    sparse, images, cams, pts = synthetic_colmap(tmp_path)
    loc = write_locations(tmp_path / "loc.csv", cams)
    out = tmp_path / "ds"
    code = main(colmap_argv(sparse, images, out, "--locations", str(loc), "--crs", CRS))
    captured = capsys.readouterr()
    assert code == 0, captured.err
    dc, dr = check_against_truth(out, cams, pts)
    g = json.loads((out / "capture.json").read_text())["georeference"]
    print(f"exact locations: centre error {dc:.2e} m, rotation error {dr:.2e} deg, scale {g['scale']:.9f}")
    assert dc < 0.01 and dr < 0.01
    assert g["scale"] == pytest.approx(1 / SCALE, rel=1e-6)
    assert g["source"] == "locations" and g["crs"] == CRS and len(g["cameras"]) == 8
    assert g["median_residual_m"] < 1e-3 and all(c["inlier"] for c in g["cameras"])
    assert "georeferenced from locations loc.csv" in captured.out and "img00.png 0.00" in captured.out
    assert "not georeferenced" not in captured.out
    from snapseg.data.dataset import DatasetReader

    reader = DatasetReader(out)
    reader.validate()
    assert reader.georef.crs == CRS
    assert main(["layout", "--data", str(out), "--block", "32"]) == 0  # a re-layout keeps the fit
    assert json.loads((out / "capture.json").read_text())["georeference"] == g
    assert check_against_truth(out, cams, pts) == (dc, dr)


def test_colmap_noisy_locations_and_bad_altitudes(tmp_path, capsys):
    sparse, images, cams, pts = synthetic_colmap(tmp_path)
    loc = write_locations(tmp_path / "loc.csv", cams, noise=0.2, alt_error=30.0, seed=3)
    out = tmp_path / "ds"
    code = main(colmap_argv(sparse, images, out, "--locations", str(loc), "--crs", CRS))
    assert code == 0, capsys.readouterr().err
    g = json.loads((out / "capture.json").read_text())["georeference"]
    dc, dr = check_against_truth(out, cams, pts)
    scale_err = abs(g["scale"] * SCALE - 1)
    print(f"0.2 m noise, +-30 m altitudes: scale error {scale_err:.2e}, centre error {dc:.2f} m, rotation {dr:.3f} deg")
    assert scale_err < 0.02 and dr < 1.0  # altitudes never tilt: only the heading can be off
    assert g["median_residual_m"] < 0.5


def test_no_georeference_option_says_so(tmp_path, capsys):
    sparse, images, _, _ = synthetic_colmap(tmp_path)
    code = main(colmap_argv(sparse, images, tmp_path / "ds"))
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "not georeferenced, scale unknown" in captured.out
    assert "georeference" not in json.loads((tmp_path / "ds" / "capture.json").read_text())


def test_orthophoto_import_works_once_georeferenced(tmp_path, capsys):
    from affine import Affine

    from snapseg.data.dataset import DatasetReader

    sparse, images, cams, _ = synthetic_colmap(tmp_path)
    out = tmp_path / "ds"
    assert (
        main(
            colmap_argv(
                sparse, images, out, "--locations", str(write_locations(tmp_path / "l.csv", cams)), "--crs", CRS
            )
        )
        == 0
    )
    import rasterio

    tif = tmp_path / "ortho.tif"
    with rasterio.open(
        tif,
        "w",
        driver="GTiff",
        width=400,
        height=400,
        count=3,
        dtype="uint8",
        crs=CRS,
        transform=Affine(0.5, 0, E0 - 100, 0, -0.5, N0 + 100),
    ) as ds:
        ds.write(np.full((3, 400, 400), 90, np.uint8))
    capsys.readouterr()
    code = main(["import", "orthophoto", str(tif), "--data", str(out)])
    assert code == 0, capsys.readouterr().err
    assert any(s.aerial for s in DatasetReader(out).segments())


def cli_refusal(capsys, argv: list[str], out: Path, *needles: str) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    assert not out.exists() and not any(p.name.startswith(".ds") for p in out.parent.iterdir())  # nothing written
    return err


@pytest.mark.parametrize(
    "case,needles",
    [
        ("unknown", ["loc.csv", "not among the model's images", "ghost.png"]),
        ("nan", ["loc.csv", "line 3", "finite"]),
        ("two_rows", ["loc.csv", "2 location row(s)"]),
        ("clustered", ["loc.csv", "within twice their noise"]),
        ("scrambled", ["loc.csv", "agree with their locations"]),
        ("no_crs", ["loc.csv", "--crs"]),
        ("bad_line", ["loc.csv", "line 2", "expected name,easting,northing"]),
        ("missing", ["nothere.csv", "does not exist"]),
    ],
)
def test_locations_refusals(tmp_path, capsys, case, needles):
    sparse, images, cams, _ = synthetic_colmap(tmp_path)
    loc = write_locations(tmp_path / "loc.csv", cams)
    lines = loc.read_text().splitlines()
    extra = ["--crs", CRS]
    if case == "unknown":
        lines.append(f"ghost.png,{E0},{N0},40")
    elif case == "nan":
        lines[2] = lines[2].split(",")[0] + ",nan,5819900,40"
    elif case == "two_rows":
        lines = lines[:3]
    elif case == "clustered":
        lines = [lines[0]] + [f"{ln.split(',')[0]},{E0 + 0.1 * k},{N0},40" for k, ln in enumerate(lines[1:])]
    elif case == "scrambled":
        vals = [ln.split(",", 1)[1] for ln in lines[1:]]
        names = [ln.split(",", 1)[0] for ln in lines[1:]]
        order = [3, 6, 0, 5, 1, 7, 2, 4]
        lines = [lines[0]] + [f"{names[i]},{vals[j]}" for i, j in enumerate(order)]
    elif case == "no_crs":
        extra = []
    elif case == "bad_line":
        lines[1] = "img00.png,1"
    loc.write_text("\n".join(lines) + "\n")
    arg = tmp_path / "nothere.csv" if case == "missing" else loc
    cli_refusal(
        capsys, colmap_argv(sparse, images, tmp_path / "ds", "--locations", str(arg), *extra), tmp_path / "ds", *needles
    )


def test_coincident_camera_centres_refused(tmp_path, capsys):
    sparse, images, cams, _ = synthetic_colmap(tmp_path, coincident=True)
    loc = tmp_path / "loc.csv"
    loc.write_text("".join(f"{n},{E0 + 10 * k},{N0 + 3 * k * k},40\n" for k, n in enumerate(cams)))
    cli_refusal(
        capsys,
        colmap_argv(sparse, images, tmp_path / "ds", "--locations", str(loc), "--crs", CRS),
        tmp_path / "ds",
        "loc.csv",
        "coincide",
    )


def test_gps_exif_without_gps_refused(tmp_path, capsys):
    sparse, images, _, _ = synthetic_colmap(tmp_path)
    err = cli_refusal(capsys, colmap_argv(sparse, images, tmp_path / "ds", "--gps-exif"), tmp_path / "ds", "EXIF GPS")
    assert str(images) in err and ".tmp" not in err


# --------------------------------------------------------------------------------------------------
# the real Berlin photos
# --------------------------------------------------------------------------------------------------
@real
def test_berlin_gps_exif(tmp_path, capsys):
    recon = str(BERLIN / "reconstruction_example.json")
    plain, geo = tmp_path / "plain", tmp_path / "geo"
    assert main(["import", "opensfm", recon, "--images", str(BERLIN / "images"), "--out", str(plain)]) == 0
    capsys.readouterr()
    code = main(["import", "opensfm", recon, "--images", str(BERLIN / "images"), "--out", str(geo), "--gps-exif"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    g = json.loads((geo / "capture.json").read_text())["georeference"]
    res = {c["view"]: round(c["residual_m"], 2) for c in g["cameras"]}
    print(f"Berlin EXIF GPS: residuals {res} m, scale {g['scale']:.4f}, heading {g['heading_deg']:.2f} deg")
    assert g["crs"] == "EPSG:32633" and len(g["cameras"]) == 3 and all(c["inlier"] for c in g["cameras"])
    assert g["median_residual_m"] < 5.0 and max(res.values()) < 5.0  # GPSDOP 5
    assert abs(g["heading_deg"]) < 5.0  # OpenSfM's frame is already ENU: the EXIF fit turns it little
    assert "georeferenced from EXIF GPS" in captured.out and "01.jpg" in captured.out
    # cameras and points got the same transform: recompute it from the plain import
    a, b = (json.loads((d / "capture.json").read_text()) for d in (plain, geo))
    sim = Similarity2D(g["scale"], math.radians(g["heading_deg"]), tuple(g["translation"]))
    for va, vb in zip(a["views"], b["views"]):
        Ta, Tb = (np.array(v["world_T_cam"], np.float64).reshape(4, 4) for v in (va, vb))
        assert np.allclose(sim.apply(Ta[:3, 3])[0] - b["origin"], Tb[:3, 3], atol=1e-6)
    with np.load(plain / "points" / "sfm.npz") as za, np.load(geo / "points" / "sfm.npz") as zb:
        assert np.allclose(sim.apply(za["xyz"]) - b["origin"], zb["xyz"], atol=1e-6)
        assert (za["labels"] == zb["labels"]).all() and (za["colors"] == zb["colors"]).all()
    # the altitudes (27, 30, 39 m) set only the vertical offset: up stays up
    assert np.allclose(np.array(g["rotation"])[2], [0, 0, 1])


@real
def test_opensfm_crs_needs_a_georeference_option(tmp_path, capsys):
    argv = ["import", "opensfm", str(BERLIN / "reconstruction_example.json"), "--out", str(tmp_path / "ds")]
    cli_refusal(capsys, [*argv, "--crs", CRS], tmp_path / "ds", "--crs", "--gps-exif")
    cli_refusal(capsys, [*argv, "--position-noise", "3"], tmp_path / "ds", "--position-noise")


@real
def test_berlin_gps_exif_tight_noise_refused(tmp_path, capsys):
    """With 1 m noise the Berlin GPS (residuals 1.5 to 3.7 m) cannot pass: inliers within 3 m, median at most 2 m."""
    argv = ["import", "opensfm", str(BERLIN / "reconstruction_example.json"), "--out", str(tmp_path / "ds")]
    err = cli_refusal(capsys, [*argv, "--gps-exif", "--position-noise", "1"], tmp_path / "ds", "cameras agree")
    assert ".tmp" not in err and str(BERLIN / "images") in err
