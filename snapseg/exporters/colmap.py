"""The COLMAP part of `snapseg export`: every posed view as a COLMAP text model, its images and the cameras'
true positions (``locations.csv``).

Frames: the dataset's records are local metres (``x_crs = x_local + origin``). The model is written in the
CRS itself (``x_model = x_crs``: pycolmap's text files keep 17 significant digits, far below a millimetre at
UTM northings), or, with a model similarity (S, heading, t), in ``x_model = S Rz(heading) x_local + t``: an SfM
model without georeference, for ``snapseg import colmap --locations``. ``locations.csv`` always holds the true
CRS centres.

Pixels: COLMAP's camera models use snapseg's corner convention (docs/import.md), so fx, fy, cx, cy are
written as they are.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np
import pycolmap

from snapseg.data.capture import place_file
from snapseg.data.dataset import CameraSpec, DatasetReader, View
from snapseg.data.pointio import read_points
from snapseg.infra.atomic import write_text
from snapseg.infra.errors import InputError
from snapseg.infra.progress import bar


@dataclass(frozen=True)
class ModelFrame:
    """``x_model = scale * Rz(heading) @ x_local + translation`` (local = CRS - origin); the identity
    similarity with ``translation = origin`` writes the model in the CRS."""

    scale: float
    heading: float  # radians, counter-clockwise about +z
    translation: tuple[float, float, float]

    @property
    def rotation(self) -> np.ndarray:
        c, s = np.cos(self.heading), np.sin(self.heading)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def apply(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) local metres -> (N, 3) model coordinates."""
        return self.scale * np.asarray(xyz, np.float64) @ self.rotation.T + np.asarray(self.translation)


@dataclass
class ExportedView:
    name: str  # COLMAP image name, "<sequence>/<file name>"
    view: View
    source: Path  # the image file in the dataset


def camera_model(spec: CameraSpec, where: str) -> tuple[str, list[float]]:
    """The COLMAP model and parameters (models.h order) that express ``spec`` exactly; InputError otherwise.

    pinhole without distortion -> PINHOLE; pinhole ``[k1, k2, p1, p2, 0]`` -> OPENCV; pinhole with k3 ->
    FULL_OPENCV (k4 = k5 = k6 = 0: the same polynomial); fisheye ``[k1, k2, k3, k4]`` -> OPENCV_FISHEYE.
    """
    f = [float(spec.fx), float(spec.fy), float(spec.cx), float(spec.cy)]
    if spec.model == "pinhole":
        d = [float(v) for v in (spec.dist or [0.0] * 5)]
        if len(d) == 5 and not any(d):
            return "PINHOLE", f
        if len(d) == 5 and d[4] == 0:
            return "OPENCV", f + d[:4]
        if len(d) == 5:
            return "FULL_OPENCV", f + d[:4] + [d[4], 0.0, 0.0, 0.0]
    elif spec.model == "fisheye":
        d = [float(v) for v in (spec.dist or [0.0] * 4)]
        if len(d) == 4:
            return "OPENCV_FISHEYE", f + d
    raise InputError(
        where,
        f"camera model {spec.model!r} with {len(spec.dist or [])} distortion coefficients has no COLMAP "
        "equivalent (pinhole with 5 or fisheye with 4)",
    )


def _plain(name: str) -> str:
    return name.replace("/", "_").replace("\\", "_").strip() or "views"


def posed_views(reader: DatasetReader) -> list[ExportedView]:
    """Every view of every segment and every query (each image file once, the first record that names it),
    named ``<sequence>/<file name>`` (capture, else "views", when a view has no sequence); a name taken by
    another file gets a ``_2``, ``_3`` ... suffix."""
    out: list[ExportedView] = []
    seen: set[Path] = set()
    names: set[str] = set()
    views = [v for seg in reader.segments() for v in seg.views] + [q.view for q in reader.queries()]
    for v in views:
        src = reader.path(v.image).resolve()
        if src in seen:
            continue
        seen.add(src)
        pure = PurePosixPath(v.image)
        folder = _plain(v.sequence or v.capture or "views")
        name, k = f"{folder}/{pure.name}", 2
        while name in names:
            name, k = f"{folder}/{pure.stem}_{k}{pure.suffix}", k + 1
        names.add(name)
        out.append(ExportedView(name, v, src))
    return out


def sfm_points(reader: DatasetReader) -> tuple[np.ndarray, np.ndarray]:
    """The dataset's SfM points, each file once: xyz (N, 3) local metres, colours (N, 3) uint8 (an NPZ's
    ``colors`` when it has them, else grey)."""
    xyz, rgb, seen = [], [], set()
    origin = np.asarray(reader.georef.origin, np.float64)
    for seg in reader.segments():
        for p in seg.points:
            path = reader.path(p.file).resolve()
            if p.kind != "sfm" or path in seen:
                continue
            seen.add(path)
            pts, _ = read_points(path)
            if path.suffix.lower() in (".las", ".laz"):
                pts = pts - origin  # LAS/LAZ hold CRS coordinates
            colors = np.full((len(pts), 3), 128, np.uint8)
            if path.suffix.lower() == ".npz":
                with np.load(path, allow_pickle=False) as z:
                    if "colors" in z and z["colors"].shape == (len(pts), 3):
                        colors = z["colors"].astype(np.uint8)
            xyz.append(pts)
            rgb.append(colors)
    if not xyz:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    return np.concatenate(xyz), np.concatenate(rgb)


def check_cameras(reader: DatasetReader, views: list[ExportedView]) -> None:
    """InputError for the first view whose camera has no COLMAP model."""
    for ev in views:
        camera_model(ev.view.camera, f"{reader.root}: view {ev.view.id!r}")


def write_colmap(
    reader: DatasetReader, views: list[ExportedView], frame: ModelFrame, out: Path
) -> tuple[int, int, int]:
    """Write ``out/`` (cameras.txt, images.txt, points3D.txt, with pycolmap's rigs.txt and frames.txt) with
    every view of ``views`` posed in the model frame; returns (cameras, images, points)."""
    rec = pycolmap.Reconstruction()
    camera_ids: dict[tuple, int] = {}
    R_f = frame.rotation
    for image_id, ev in enumerate(views, 1):
        model, params = camera_model(ev.view.camera, f"{reader.root}: view {ev.view.id!r}")
        key = (model, ev.view.camera.width, ev.view.camera.height, *params)
        if key not in camera_ids:
            cid = camera_ids[key] = len(camera_ids) + 1
            cam = pycolmap.Camera(
                camera_id=cid, model=model, width=ev.view.camera.width, height=ev.view.camera.height, params=params
            )
            rec.add_camera_with_trivial_rig(cam)
        T = np.asarray(ev.view.world_T_cam, np.float64)
        model_R_cam = R_f @ T[:3, :3]
        centre = frame.apply(T[None, :3, 3])[0]
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(model_R_cam.T), -model_R_cam.T @ centre)
        im = pycolmap.Image(name=ev.name, camera_id=camera_ids[key], image_id=image_id)
        rec.add_image_with_trivial_frame(im, cam_from_world)
    xyz, rgb = sfm_points(reader)
    for p, c in zip(frame.apply(xyz), rgb):
        rec.add_point3D(p, pycolmap.Track(), c)
    out.mkdir(parents=True, exist_ok=True)
    rec.write_text(str(out))
    return len(camera_ids), len(views), len(xyz)


def place_images(views: list[ExportedView], root: Path) -> None:
    """Each view's image at ``root/images/<name>`` (a hard link where the file system allows, else a copy)."""
    for ev in bar(views, desc="images", unit="image", leave=False):
        place_file(ev.source, root, f"images/{ev.name}")


def write_locations(views: list[ExportedView], origin: np.ndarray, path: Path) -> None:
    """``name,easting,northing,up``: each camera's true centre in the CRS (micrometres), the format of
    ``snapseg import colmap --locations``."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["name", "easting", "northing", "up"])
    for ev in views:
        e, n, u = np.asarray(ev.view.world_T_cam, np.float64)[:3, 3] + origin
        w.writerow([ev.name, f"{e:.6f}", f"{n:.6f}", f"{u:.6f}"])
    write_text(path, buf.getvalue())
