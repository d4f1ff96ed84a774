"""`snapseg import colmap|opensfm`: camera mapping against COLMAP's / OpenSfM's own projections, poses,
georeferencing, refusals and the SfM label vote. Synthetic COLMAP models are built with pycolmap; the
OpenSfM checks use the real Berlin reconstruction in ../shared/realdata."""

from __future__ import annotations

import argparse
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pycolmap  # a dependency (pyproject): a missing one must fail, not skip
import pytest
import torch

from snapseg.app.cli import main
from snapseg.data.classes import get_class_map
from snapseg.importers import colmap as colmap_imp
from snapseg.importers import opensfm as opensfm_imp
from snapseg.importers.sfm_labels import Observations, vote_labels

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
BERLIN = REAL / "opensfm_berlin"
real = pytest.mark.skipif(not BERLIN.is_dir(), reason=f"real data folder {BERLIN} is absent (fresh clone)")


# --------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------
def project(spec, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Our projection (float64) of camera-frame points (N, 3): pixels (N, 2) and validity (N,)."""
    uv, valid = spec.to_camera(torch.float64).project(torch.as_tensor(p_cam, dtype=torch.float64))
    return uv.numpy(), valid.numpy()


def level_camera(yaw: float, pitch: float = 0.0) -> np.ndarray:
    """world_R_cam (3, 3) of an OpenCV camera in a z-up world, heading ``yaw``, pitched down by ``pitch``."""
    fwd = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), -math.sin(pitch)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(fwd, right)
    return np.column_stack([right, down, fwd])


def write_png(path: Path, w: int, h: int, value: int = 0, mode: str = "RGB") -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    shape = (h, w, 3) if mode == "RGB" else (h, w)
    Image.fromarray(np.full(shape, value, np.uint8), mode).save(path)


CAMS = [  # (id, model, w, h, params)
    (1, "OPENCV", 640, 480, [500.0, 510.0, 321.3, 242.7, -0.1, 0.02, 0.001, -0.002]),
    (2, "OPENCV_FISHEYE", 320, 240, [150.0, 152.0, 160.5, 119.2, 0.05, -0.01, 0.002, -0.0005]),
]
# (image id, name, camera id, yaw, centre) in a z-up world
IMAGES = [
    (1, "seqA/000.png", 1, 0.0, (0.0, 0.0, 1.5)),
    (2, "seqA/001.png", 1, 0.1, (2.0, 0.1, 1.5)),
    (3, "seqA/002.png", 2, 0.2, (4.0, 0.3, 1.6)),
    (4, "seqB/000.png", 2, 1.6, (3.0, -2.0, 1.5)),
]


def build_model(
    world_R: np.ndarray | None = None,
    offset=(0.0, 0.0, 0.0),
    cams=CAMS,
    images=IMAGES,
    pitch: float = 0.0,
    seed: int = 0,
):
    """A pycolmap Reconstruction: the cameras, posed images (world = world_R @ z-up world + offset) and 3D
    points with tracks at their exact COLMAP projections. Returns (reconstruction, points (N, 3))."""
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    for cid, model, w, h, params in cams:
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=w, height=h, params=params, camera_id=cid))
    off = np.asarray(offset, np.float64)
    world_R = np.eye(3) if world_R is None else world_R
    pts = np.column_stack([rng.uniform(3, 12, 40), rng.uniform(-4, 4, 40), rng.uniform(0, 4, 40)]) @ world_R.T + off
    obs: dict[int, list[tuple[int, np.ndarray]]] = {}
    for iid, name, cid, yaw, c in images:
        R_wc = world_R @ level_camera(yaw, pitch)
        C = world_R @ np.asarray(c) + off
        cfw = pycolmap.Rigid3d(pycolmap.Rotation3d(R_wc.T), -R_wc.T @ C)
        cam = rec.cameras[cid]
        kps = []
        for j, X in enumerate(pts):
            xc = R_wc.T @ (X - C)
            if xc[2] < 0.5:
                continue
            uv = cam.img_from_cam(xc)
            if uv is not None and 0 <= uv[0] < cam.width and 0 <= uv[1] < cam.height:
                kps.append((j, np.asarray(uv, np.float64)))
        obs[iid] = kps
        im = pycolmap.Image(
            name=name,
            points2D=pycolmap.Point2DList([pycolmap.Point2D(uv) for _, uv in kps]),
            camera_id=cid,
            image_id=iid,
        )
        rec.add_image_with_trivial_frame(im, cfw)
    for j, X in enumerate(pts):
        track = pycolmap.Track()
        for iid, kps in obs.items():
            for k, (jj, _) in enumerate(kps):
                if jj == j:
                    track.add_element(iid, k)
        if track.length():
            rec.add_point3D_with_id(
                j + 1, pycolmap.Point3D(xyz=X, track=track, color=np.array([j, 2 * j, 3], np.uint8), error=0.25)
            )
    return rec, pts


def write_model(tmp: Path, rec, binary: bool, images=IMAGES, cams=CAMS) -> tuple[Path, Path]:
    """The model in ``tmp/sparse_{bin|txt}`` and its images in ``tmp/images``."""
    sparse = tmp / ("sparse_bin" if binary else "sparse_txt")
    sparse.mkdir(parents=True, exist_ok=True)
    (rec.write_binary if binary else rec.write_text)(str(sparse))
    size = {cid: (w, h) for cid, _, w, h, _ in cams}
    for _, name, cid, _, _ in images:
        if not (tmp / "images" / name).exists():
            write_png(tmp / "images" / name, *size[cid])
    return sparse, tmp / "images"


def args_for(module, argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    module.add_arguments(p)
    return p.parse_args(argv)


def cli_error(capsys, argv: list[str]) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    return err


# --------------------------------------------------------------------------------------------------
# COLMAP
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "model,params",
    [
        ("SIMPLE_PINHOLE", [300.0, 160.2, 119.7]),
        ("PINHOLE", [300.0, 310.0, 158.0, 121.0]),
        ("SIMPLE_RADIAL", [300.0, 160.2, 119.7, -0.08]),
        ("RADIAL", [300.0, 160.2, 119.7, -0.08, 0.01]),
        ("OPENCV", [300.0, 310.0, 158.0, 121.0, -0.08, 0.01, 0.002, -0.001]),
        ("OPENCV_FISHEYE", [200.0, 205.0, 158.0, 121.0, 0.04, -0.01, 0.003, -0.001]),
        ("SIMPLE_FISHEYE", [200.0, 158.0, 121.0]),
        ("FISHEYE", [200.0, 205.0, 158.0, 121.0]),
    ],
)
def test_colmap_camera_projects_like_colmap(model, params):
    cam = pycolmap.Camera(model=model, width=320, height=240, params=params, camera_id=7)
    spec = colmap_imp.camera_spec(model, 320, 240, list(cam.params), Path("m"), 7)
    rng = np.random.default_rng(1)
    p = np.column_stack([rng.uniform(-0.6, 0.6, 200), rng.uniform(-0.45, 0.45, 200), np.ones(200)]) * rng.uniform(
        1, 20, (200, 1)
    )
    ours, valid = project(spec, p)
    theirs = cam.img_from_cam(p)
    inside = (theirs >= 0).all(1) & (theirs < [320, 240]).all(1)
    assert inside.sum() > 100
    np.testing.assert_allclose(ours, theirs, atol=1e-6)
    np.testing.assert_array_equal(valid, inside)


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_import_poses_points_and_projection(tmp_path, binary):
    rec, _ = build_model()
    sparse, images = write_model(tmp_path, rec, binary)
    cap = colmap_imp.read(args_for(colmap_imp, [str(sparse), "--images", str(images), "--up", "z"]), tmp_path / "out")
    assert [v.id for v in cap.views] == sorted(n for _, n, *_ in IMAGES)
    assert [v.sequence for v in cap.views] == ["seqA", "seqA", "seqA", "seqB"]
    assert [v.time for v in cap.views] == [0.0, 1.0, 2.0, 3.0]
    assert cap.georef.crs is None and cap.georef.origin == (0.0, 0.0, 0.0)
    back = pycolmap.Reconstruction(str(sparse))
    by_name = {im.name: im for im in back.images.values()}
    for v in cap.views:
        im = by_name[v.id]
        assert (tmp_path / "out" / v.image).is_file() and v.image == f"images/{v.id}"
        # world_T_cam round trip: its inverse is COLMAP's cam_from_world
        np.testing.assert_allclose(np.linalg.inv(v.world_T_cam)[:3], im.cam_from_world().matrix(), atol=1e-12)
        # every observed point projects through our camera + pose where COLMAP put its keypoint
        for p2 in im.points2D:
            X = back.points3D[p2.point3D_id].xyz
            Xc = np.linalg.inv(v.world_T_cam) @ np.append(X, 1.0)
            uv, ok = project(v.camera, Xc[None, :3])
            assert ok[0]
            np.testing.assert_allclose(uv[0], p2.xy, atol=1e-6)
            np.testing.assert_allclose(uv[0], im.project_point(X), atol=1e-6)
    d = np.load(tmp_path / "out" / "points" / "sfm.npz")
    assert d["xyz"].dtype == np.float64 and d["labels"].dtype == np.int32 and d["colors"].dtype == np.uint8
    assert d["track_length"].dtype == np.int32 and d["reprojection_error"].dtype == np.float32
    ids = sorted(back.points3D)
    np.testing.assert_allclose(d["xyz"], [back.points3D[i].xyz for i in ids])
    np.testing.assert_array_equal(d["track_length"], [back.points3D[i].track.length() for i in ids])
    np.testing.assert_array_equal(d["colors"], [back.points3D[i].color for i in ids])
    np.testing.assert_allclose(d["reprojection_error"], 0.25)
    assert (d["labels"] == 255).all()
    assert cap.points[0].kind == "sfm" and cap.points[0].file == "points/sfm.npz"


def test_colmap_text_and_binary_import_alike(tmp_path):
    rec, _ = build_model()
    out = {}
    for binary in (False, True):
        sparse, images = write_model(tmp_path, rec, binary)
        root = tmp_path / f"out{binary}"
        out[binary] = (
            colmap_imp.read(args_for(colmap_imp, [str(sparse), "--images", str(images)]), root),
            dict(np.load(root / "points" / "sfm.npz")),
        )
    (a, pa), (b, pb) = out[False], out[True]
    assert [v.to_dict() for v in a.views] == [v.to_dict() for v in b.views]
    for k in pa:
        np.testing.assert_array_equal(pa[k], pb[k])


def test_colmap_up_axis(tmp_path):
    """A world whose up is -y (COLMAP's frame of an upright first camera), cameras pitched down 8 degrees and
    turning: --up auto recovers the z-up world exactly, like --up -y; the mean 'down' alone would be 8 degrees off."""
    Rx = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # z-up world -> world whose up is -y
    assert np.allclose(Rx @ [0, 0, 1], [0, -1, 0])
    rec, _ = build_model(world_R=Rx, pitch=math.radians(8))
    sparse, images = write_model(tmp_path, rec, False)
    poses = {}
    for up in ("auto", "-y"):
        cap = colmap_imp.read(args_for(colmap_imp, [str(sparse), "--images", str(images), f"--up={up}"]), tmp_path / up)
        poses[up] = np.stack([v.world_T_cam for v in cap.views])
    np.testing.assert_allclose(poses["auto"], poses["-y"], atol=1e-9)
    for T, (_, _, _, yaw, c) in zip(poses["auto"], sorted(IMAGES, key=lambda i: i[1])):
        np.testing.assert_allclose(T[:3, :3], level_camera(yaw, math.radians(8)), atol=1e-9)
        np.testing.assert_allclose(T[:3, 3], c, atol=1e-9)
    # a straight drive (all x axes parallel, no pitch): up from the mean down, orthogonal to the x axes
    straight = [
        (1, "a.png", 1, 0.3, (0, 0, 1.5)),
        (2, "b.png", 1, 0.3, (1, 0.3, 1.5)),
        (3, "c.png", 1, 0.3, (2, 0.6, 1.5)),
    ]
    rec, _ = build_model(world_R=Rx, images=straight)
    sparse, images = write_model(tmp_path / "s", rec, True, images=straight)
    cap = colmap_imp.read(args_for(colmap_imp, [str(sparse), "--images", str(images)]), tmp_path / "s_out")
    for v in cap.views:
        np.testing.assert_allclose(v.world_T_cam[:3, :3], level_camera(0.3), atol=1e-9)


def test_colmap_recentres_a_far_world(tmp_path):
    off = (512345.6, 5401234.4, 80.2)
    rec, pts = build_model(offset=off)
    sparse, images = write_model(tmp_path, rec, True)
    cap = colmap_imp.read(
        args_for(colmap_imp, [str(sparse), "--images", str(images), "--crs", "EPSG:32632"]), tmp_path / "out"
    )
    centres = np.array([c for *_, c in sorted(IMAGES, key=lambda i: i[1])]) + off
    origin = np.asarray(cap.georef.origin)
    assert cap.georef.crs == "EPSG:32632"
    np.testing.assert_array_equal(origin, np.round(centres.mean(0)))
    np.testing.assert_allclose([v.world_T_cam[:3, 3] for v in cap.views], centres - origin, atol=1e-6)
    xyz = np.load(tmp_path / "out" / "points" / "sfm.npz")["xyz"]
    assert np.abs(xyz).max() < 100


def test_colmap_unsupported_model_refused(tmp_path, capsys):
    cams = [(1, "FOV", 64, 48, [50.0, 50.0, 32.0, 24.0, 0.5])]
    images = [(1, "a.png", 1, 0.0, (0, 0, 1.5))]
    rec, _ = build_model(cams=cams, images=images)
    sparse, imgs = write_model(tmp_path, rec, False, images=images, cams=cams)
    err = cli_error(capsys, ["import", "colmap", str(sparse), "--images", str(imgs), "--out", str(tmp_path / "out")])
    assert "camera 1: model FOV is not supported; supported: SIMPLE_PINHOLE, PINHOLE" in err
    assert not (tmp_path / "out").exists()


def test_colmap_missing_image_refused(tmp_path, capsys):
    rec, _ = build_model()
    sparse, images = write_model(tmp_path, rec, True)
    (images / "seqA" / "001.png").unlink()
    err = cli_error(capsys, ["import", "colmap", str(sparse), "--images", str(images), "--out", str(tmp_path / "out")])
    assert "seqA/001.png" in err and "does not exist" in err
    assert not (tmp_path / "out").exists()


def test_colmap_bad_inputs_refused(tmp_path, capsys):
    err = cli_error(
        capsys, ["import", "colmap", str(tmp_path), "--images", str(tmp_path), "--out", str(tmp_path / "o")]
    )
    assert "not a COLMAP sparse model" in err
    rec, _ = build_model()
    sparse, images = write_model(tmp_path, rec, False)
    write_png(images / "seqA" / "000.png", 100, 100)  # wrong size for its camera
    err = cli_error(capsys, ["import", "colmap", str(sparse), "--images", str(images), "--out", str(tmp_path / "o")])
    assert "seqA/000.png" in err and "100x100" in err and "640x480" in err


# --------------------------------------------------------------------------------------------------
# label vote
# --------------------------------------------------------------------------------------------------
def test_vote_labels_hand_made():
    road, sidewalk, tree = 0, 1, 4
    m0 = np.zeros((4, 6), np.int64)  # image 0: columns 0-2 road, 3-5 tree
    m0[:, 3:] = tree
    m1 = np.full((4, 6), sidewalk)
    m1[0, 0] = 12  # an id the snapseg map ignores
    obs = [  # (point, image, u, v)
        (0, 0, 0.5, 0.5),
        (0, 0, 1.5, 2.5),
        (0, 0, 2.99, 3.99),
        (0, 0, 3.0, 0.0),  # 3 road (floor 2.99 -> col 2), 1 tree
        (1, 0, 0.5, 0.5),
        (1, 0, 4.5, 0.5),  # 1 road, 1 tree: tie
        (2, 1, 2.5, 2.5),  # one vote: too few
        (3, 1, 0.5, 0.5),
        (3, 1, 0.2, 0.9),
        (3, 1, 5.5, 3.5),
        (3, 1, 1.5, 1.5),  # 2 ignored, 2 sidewalk
        (4, 0, 6.0, 1.0),
        (4, 0, -0.1, 1.0),
        (4, 2, 1.0, 1.0),
        (4, 0, 0.5, 0.5),  # outside, outside, no mask, 1 road
    ]
    a = np.array(obs, np.float64)
    o = Observations(a[:, 0].astype(np.int64), a[:, 1].astype(np.int64), a[:, 2:])
    labels = vote_labels(6, o, [m0, m1, None], get_class_map("snapseg"), min_votes=2)
    assert labels.dtype == np.int32
    np.testing.assert_array_equal(labels, [road, 255, 255, sidewalk, 255, 255])
    np.testing.assert_array_equal(
        vote_labels(6, o, [m0, m1, None], get_class_map("snapseg"), 1), [road, 255, sidewalk, sidewalk, road, 255]
    )


def test_colmap_labels_from_masks(tmp_path):
    """Masks: left half of every image road, right half building (ids of a JSON class map); a point's label is
    where its keypoints fall, looked up as <name>.png or <stem>.png."""
    rec, _ = build_model()
    sparse, images = write_model(tmp_path, rec, False)
    labels_dir = tmp_path / "labels"
    size = {cid: (w, h) for cid, _, w, h, _ in CAMS}
    for k, (_, name, cid, _, _) in enumerate(IMAGES):
        w, h = size[cid]
        m = np.full((h, w), 7, np.uint8)
        m[:, w // 2 :] = 9
        target = labels_dir / (f"{name}.png" if k % 2 else str(Path(name).with_suffix(".png")))
        target.parent.mkdir(parents=True, exist_ok=True)
        from PIL import Image

        Image.fromarray(m, "L").save(target)
    cmap = tmp_path / "map.json"
    cmap.write_text(json.dumps({"map": {"7": "road", "9": "building"}}))
    cap = colmap_imp.read(
        args_for(
            colmap_imp,
            [
                str(sparse),
                "--images",
                str(images),
                "--labels",
                str(labels_dir),
                "--class-map",
                str(cmap),
                "--min-votes",
                "2",
            ],
        ),
        tmp_path / "out",
    )
    labels = np.load(tmp_path / "out" / "points" / "sfm.npz")["labels"]
    back = pycolmap.Reconstruction(str(sparse))
    expect = []
    for pid in sorted(back.points3D):
        votes = []
        for el in back.points3D[pid].track.elements:
            im = back.images[el.image_id]
            u = im.points2D[el.point2D_idx].xy[0]
            votes.append(0 if u < back.cameras[im.camera_id].width // 2 else 3)
        n0, n3 = votes.count(0), votes.count(3)
        expect.append(255 if len(votes) < 2 or n0 == n3 else (0 if n0 > n3 else 3))
    np.testing.assert_array_equal(labels, expect)
    assert {0, 3} <= set(labels.tolist())
    assert cap.points[0].class_map == "snapseg"


# --------------------------------------------------------------------------------------------------
# OpenSfM
# --------------------------------------------------------------------------------------------------
def opensfm_pixel(cam: dict, p_cam: np.ndarray) -> np.ndarray:
    """OpenSfM's projection (doc/source/geometry.rst), written independently: camera-frame points (N, 3) ->
    normalized coordinates -> OpenSfM pixels (origin at the top-left pixel's centre) -> corner convention."""
    w, h = cam["width"], cam["height"]
    x, y, z = p_cam.T
    pt = cam.get("projection_type", "perspective")
    if pt == "fisheye":
        r = np.hypot(x, y)
        th = np.arctan2(r, z)
        d = 1 + cam["k1"] * th**2 + cam["k2"] * th**4
        un, vn = cam["focal"] * d * th * x / r, cam["focal"] * d * th * y / r
    else:
        xn, yn = x / z, y / z
        r2 = xn**2 + yn**2
        if pt == "perspective":
            d = 1 + cam["k1"] * r2 + cam["k2"] * r2**2
            un, vn = cam["focal"] * d * xn, cam["focal"] * d * yn
        else:  # brown
            dr = 1 + cam["k1"] * r2 + cam["k2"] * r2**2 + cam["k3"] * r2**3
            dtx = 2 * cam["p1"] * xn * yn + cam["p2"] * (r2 + 2 * xn**2)
            dty = 2 * cam["p2"] * xn * yn + cam["p1"] * (r2 + 2 * yn**2)
            un = cam["focal_x"] * (dr * xn + dtx) + cam["c_x"]
            vn = cam["focal_y"] * (dr * yn + dty) + cam["c_y"]
    s = max(w, h)
    return np.column_stack([s * un + (w - 1) / 2, s * vn + (h - 1) / 2]) + 0.5


@pytest.mark.parametrize(
    "cam",
    [
        {
            "projection_type": "brown",
            "width": 640,
            "height": 480,
            "focal_x": 0.8,
            "focal_y": 0.82,
            "c_x": 0.012,
            "c_y": -0.007,
            "k1": -0.12,
            "k2": 0.03,
            "k3": 0.004,
            "p1": 0.002,
            "p2": -0.003,
        },
        {"projection_type": "fisheye", "width": 480, "height": 640, "focal": 0.45, "k1": 0.03, "k2": -0.006},
        {"projection_type": "perspective", "width": 3264, "height": 2448, "focal": 0.87, "k1": 0.088, "k2": -0.23},
    ],
)
def test_opensfm_camera_projects_like_opensfm(cam):
    spec = opensfm_imp.camera_spec("c", cam, Path("r.json"))
    rng = np.random.default_rng(2)
    p = np.column_stack([rng.uniform(-0.5, 0.5, 300), rng.uniform(-0.5, 0.5, 300), np.ones(300)]) * rng.uniform(
        1, 30, (300, 1)
    )
    ours, _ = project(spec, p)
    np.testing.assert_allclose(ours, opensfm_pixel(cam, p), atol=1e-6)


def test_opensfm_spherical_and_others_refused(tmp_path, capsys):
    shot = {"rotation": [0, 0, 0], "translation": [0, 0, 0], "camera": "pano"}
    doc = [
        {"cameras": {"pano": {"projection_type": "spherical", "width": 2000, "height": 1000}}, "shots": {"a.jpg": shot}}
    ]
    (tmp_path / "r.json").write_text(json.dumps(doc))
    err = cli_error(capsys, ["import", "opensfm", str(tmp_path / "r.json"), "--out", str(tmp_path / "out")])
    assert "camera 'pano': projection 'spherical' is not supported" in err and "perspective, " in err
    (tmp_path / "r.json").write_text("[]")
    err = cli_error(capsys, ["import", "opensfm", str(tmp_path / "r.json"), "--out", str(tmp_path / "out")])
    assert "not an OpenSfM reconstruction file" in err
    assert not (tmp_path / "out").exists()


def test_utm_zone_and_enu_to_utm():
    assert opensfm_imp.utm_epsg(52.5, 13.4) == 32633
    assert opensfm_imp.utm_epsg(-33.9, 151.2) == 32756  # Sydney
    assert opensfm_imp.utm_epsg(60.4, 5.3) == 32632  # Bergen (Norway exception)
    lat0, lon0 = 52.51896296296295, 13.400376851851851
    conv = opensfm_imp.EnuToUtm(lat0, lon0, 34.0)
    d = conv.utm(np.array([[100.0, 0, 0], [0, 100.0, 0]])) - np.asarray(conv.origin)
    # the meridian convergence, first order: east turns by (lon - lon_central) * sin(lat) in the grid
    gamma = math.radians(lon0 - 15.0) * math.sin(math.radians(lat0))
    assert math.degrees(gamma) == pytest.approx(-1.2694, abs=1e-3)
    for v, ang in ((d[0], gamma), (d[1], gamma + math.pi / 2)):
        assert 99.95 < np.hypot(v[0], v[1]) < 100.05  # UTM scale factor 0.9996..1.0004
        assert math.atan2(v[1], v[0]) == pytest.approx(ang, abs=math.radians(0.002))
        assert abs(v[2]) < 2e-3  # the earth's curvature over 100 m: 0.8 mm
    R = conv.local_R_enu()
    assert math.atan2(R[1, 0], R[0, 0]) == pytest.approx(gamma, abs=math.radians(0.002))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


@real
def test_opensfm_berlin(tmp_path):
    from pyproj import Proj, Transformer

    recon = json.loads((BERLIN / "reconstruction_example.json").read_text())[0]
    cap = opensfm_imp.read(args_for(opensfm_imp, [str(BERLIN / "reconstruction_example.json")]), tmp_path)
    assert len(cap.views) == 3 and [v.id for v in cap.views] == ["01.jpg", "02.jpg", "03.jpg"]
    (cam_json,) = recon["cameras"].values()
    for v in cap.views:
        c = v.camera
        assert (c.model, c.width, c.height) == ("pinhole", 3264, 2448)
        assert c.fx == pytest.approx(cam_json["focal"] * 3264) and c.fy == c.fx
        assert (c.cx, c.cy) == (1632.0, 1224.0)
        assert c.dist == [cam_json["k1"], cam_json["k2"], 0.0, 0.0, 0.0]
        assert v.time == recon["shots"][v.id]["capture_time"]
    lla = recon["reference_lla"]
    assert cap.georef.crs == "EPSG:32633"
    e, n = Transformer.from_crs("EPSG:4326", "EPSG:32633", always_xy=True).transform(lla["longitude"], lla["latitude"])
    np.testing.assert_allclose(cap.georef.origin, (e, n, lla["altitude"]), atol=1e-6)

    # OpenSfM's own projection of its points (ENU frame) == ours of the imported points (local UTM frame)
    pids = sorted(recon["points"])
    enu = np.array([recon["points"][p]["coordinates"] for p in pids])
    xyz = np.load(tmp_path / "points" / "sfm.npz")["xyz"]
    assert xyz.shape == enu.shape
    seen = 0
    for v in cap.views:
        s = recon["shots"][v.id]
        R = opensfm_imp.rotation_from_axis_angle(np.array(s["rotation"]))
        p_cam = enu @ R.T + np.array(s["translation"])
        want = opensfm_pixel(cam_json, p_cam)
        local_cam = (np.linalg.inv(v.world_T_cam) @ np.column_stack([xyz, np.ones(len(xyz))]).T).T[:, :3]
        got, valid = project(v.camera, local_cam)
        inside = (p_cam[:, 2] > 0) & (want >= 0).all(1) & (want < [3264, 2448]).all(1)
        assert inside.sum() > 500
        np.testing.assert_array_equal(valid, inside)
        # The UTM grid scales horizontal distances by k (pyproj's scale factor) but not heights, so no rigid
        # pose maps ENU rays exactly: elevation angles move by up to |1 - k| / 2 rad (0.36 px here); x1.3 for
        # the lens distortion's gain towards the image edges.
        k = Proj("EPSG:32633").get_factors(lla["longitude"], lla["latitude"]).parallel_scale
        tol = 1.3 * abs(1 - k) / 2 * v.camera.fx + 0.01
        assert np.abs(got[inside] - want[inside]).max() < tol
        assert np.median(np.abs(got[inside] - want[inside])) < tol / 2
        seen += inside.sum()
    assert seen > 1500


@real
def test_opensfm_tracks_and_labels(tmp_path):
    """tracks.csv gives track lengths and the label observations. Mask columns < 1000 are road, >= 1000 tree;
    observations at corner-convention u = 999.8 / 1000.2 (from normalized x = (u - w/2) / max(w, h)), so a
    half-pixel error in the conversion flips the votes."""
    from PIL import Image

    recon = json.loads((BERLIN / "reconstruction_example.json").read_text())[0]
    (cam,) = recon["cameras"].values()
    w, h = cam["width"], cam["height"]
    xn = {u: (u - w / 2) / max(w, h) for u in (999.8, 1000.2)}
    pids = sorted(recon["points"])[:5]
    plan = {1: [1000.2], 2: [999.8, 1000.2], 3: [1000.2] * 3, 4: [999.8, 999.8, 1000.2]}  # point k -> its u's
    rows = ["OPENSFM_TRACKS_VERSION_v2"]
    for k, us in plan.items():
        for j, u in enumerate(us):
            rows.append(f"{['01.jpg', '02.jpg', '03.jpg'][j]}\t{pids[k]}\t{j}\t{xn[u]!r}\t0.1\t0.004\t0\t0\t0\t-1\t-1")
    rows.append(f"99.jpg\t{pids[0]}\t0\t0\t0\t0.004\t0\t0\t0\t-1\t-1")  # a shot not in the reconstruction
    (tmp_path / "tracks.csv").write_text("\n".join(rows) + "\n")
    masks = tmp_path / "masks"
    masks.mkdir()
    m = np.zeros((h, w), np.uint8)
    m[:, 1000:] = 4
    for shot in ("01.jpg", "02.jpg", "03.jpg"):
        Image.fromarray(m, "L").save(masks / f"{shot}.png")
    args = args_for(
        opensfm_imp,
        [
            str(BERLIN / "reconstruction_example.json"),
            "--images",
            str(BERLIN / "images"),
            "--tracks",
            str(tmp_path / "tracks.csv"),
            "--labels",
            str(masks),
        ],
    )
    opensfm_imp.read(args, tmp_path / "out")
    d = np.load(tmp_path / "out" / "points" / "sfm.npz")
    index = {p: i for i, p in enumerate(sorted(recon["points"]))}
    assert [int(d["track_length"][index[p]]) for p in pids] == [0, 1, 2, 3, 3]
    # k=1: one vote (too few); k=2: road + tree (tie); k=3: 3 x tree; k=4: 2 road, 1 tree
    assert [int(d["labels"][index[p]]) for p in pids] == [255, 255, 255, 4, 0]
    assert (d["track_length"] == 0).sum() == len(recon["points"]) - 4


@real
def test_opensfm_labels_by_reprojection(tmp_path):
    """Without tracks.csv a point votes in every shot it projects into (OpenSfM's projection, independently).
    Masks: 01 and 03 all road, 02 all tree (03's found as 03.png)."""
    from PIL import Image

    recon = json.loads((BERLIN / "reconstruction_example.json").read_text())[0]
    (cam,) = recon["cameras"].values()
    w, h = cam["width"], cam["height"]
    masks = tmp_path / "masks"
    masks.mkdir()
    cls = {"01.jpg": 0, "02.jpg": 4, "03.jpg": 0}
    for shot, c in cls.items():
        Image.fromarray(np.full((h, w), c, np.uint8), "L").save(
            masks / (f"{shot}.png" if shot != "03.jpg" else "03.png")
        )
    rec_json = tmp_path / "reconstruction.json"  # a copy, so that no tracks.csv lies beside it
    shutil.copy(BERLIN / "reconstruction_example.json", rec_json)
    args = args_for(opensfm_imp, [str(rec_json), "--images", str(BERLIN / "images"), "--labels", str(masks)])
    opensfm_imp.read(args, tmp_path / "out")
    labels = np.load(tmp_path / "out" / "points" / "sfm.npz")["labels"]
    enu = np.array([recon["points"][p]["coordinates"] for p in sorted(recon["points"])])
    votes = {0: np.zeros(len(enu), int), 4: np.zeros(len(enu), int)}
    for name, s in recon["shots"].items():
        p_cam = enu @ opensfm_imp.rotation_from_axis_angle(np.array(s["rotation"])).T + np.array(s["translation"])
        uv = opensfm_pixel(cam, p_cam)
        votes[cls[name]] += (p_cam[:, 2] > 0) & (uv >= 0).all(1) & (uv < [w, h]).all(1)
    road, tree = votes[0], votes[4]
    expect = np.where(road + tree < 2, 255, np.where(road > tree, 0, np.where(tree > road, 4, 255)))
    np.testing.assert_array_equal(labels, expect)
    assert {0, 255} <= set(labels.tolist())


@real
def test_opensfm_several_reconstructions(tmp_path, capsys):
    recon = json.loads((BERLIN / "reconstruction_example.json").read_text())[0]
    two = [recon, {**recon, "shots": {"01.jpg": recon["shots"]["01.jpg"]}}]
    (tmp_path / "r.json").write_text(json.dumps(two))
    argv = [
        "import",
        "opensfm",
        str(tmp_path / "r.json"),
        "--images",
        str(BERLIN / "images"),
        "--out",
        str(tmp_path / "out"),
    ]
    err = cli_error(capsys, argv)
    assert "holds 2 reconstructions (shots: 3, 1); pick one with --reconstruction K (0 to 1)" in err
    err = cli_error(capsys, argv + ["--reconstruction", "2"])
    assert "--reconstruction 2" in err
    cap = opensfm_imp.read(
        args_for(opensfm_imp, argv[2:3] + ["--images", str(BERLIN / "images"), "--reconstruction", "1"]),
        tmp_path / "one",
    )
    assert [v.id for v in cap.views] == ["01.jpg"]


@real
def test_opensfm_import_end_to_end(tmp_path, capsys):
    from snapseg.data.capture import read_capture
    from snapseg.data.dataset import DatasetReader

    out = tmp_path / "berlin"
    code = main(
        [
            "import",
            "opensfm",
            str(BERLIN / "reconstruction_example.json"),
            "--images",
            str(BERLIN / "images"),
            "--out",
            str(out),
        ]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    reader = DatasetReader(out)
    reader.validate()
    assert reader.georef.crs == "EPSG:32633"
    seg = reader.segments()[0]
    assert {p.kind for p in seg.points} == {"sfm"}
    assert len(read_capture(out).views) == 3
    assert "EPSG:32633" in captured.out


def test_colmap_import_end_to_end(tmp_path, capsys):
    from snapseg.data.dataset import DatasetReader

    rec, _ = build_model()
    sparse, images = write_model(tmp_path, rec, True)
    out = tmp_path / "ds"
    code = main(["import", "colmap", str(sparse), "--images", str(images), "--out", str(out), "--platform", "backpack"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    reader = DatasetReader(out)
    reader.validate()
    views = [v for s in reader.segments() for v in s.views] + [q.view for q in reader.queries()]
    assert {v.platform for v in views} == {"backpack"} and len({v.id for v in views}) == 4
    shutil.rmtree(out)
