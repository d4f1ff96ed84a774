"""`snapseg import opensfm RECONSTRUCTION.json --images DIR --out DATASET`: an OpenSfM reconstruction.

Conventions (OpenSfM doc/source/geometry.rst):

- Cameras project to *normalized* image coordinates (origin at the image centre, the larger image side = 1);
  OpenSfM's pixels (origin at the centre of the top-left pixel, OpenCV's convention) are
  ``u_px = max(w, h) * u_n + (w - 1) / 2``. snapseg's corner convention is OpenCV's plus 0.5, so
  ``u = max(w, h) * u_n + w / 2``: fx = focal * max(w, h), cx = w / 2 + c_x * max(w, h) (same for y with h).
- ``perspective`` (focal, k1, k2), ``simple_radial``/``radial`` (focal_x, focal_y, c_x, c_y, k1[, k2]) and
  ``brown`` (focal_x, focal_y, c_x, c_y, k1, k2, k3, p1, p2; tangential terms as OpenCV's) -> "pinhole" with
  dist [k1, k2, p1, p2, k3]; ``fisheye`` (focal, k1, k2: theta_d = theta (1 + k1 theta^2 + k2 theta^4)) ->
  "fisheye" [k1, k2, 0, 0]. Spherical / equirectangular and other projections are refused.
- Shots: ``rotation`` (axis-angle) and ``translation`` map world to camera (OpenCV axes): x_cam = R x + t.
- World: with ``reference_lla`` a topocentric ENU frame (metres) around it. snapseg's frame is then the UTM
  zone of the reference (EPSG:326xx north / 327xx south), origin = the reference's UTM coordinates and
  altitude; points and camera centres go ENU -> ECEF -> geodetic -> UTM exactly (pyproj), camera rotations
  turn by the rotation of the ENU axes in the UTM grid at the reference (meridian convergence; the closest
  rotation to the transform's Jacobian there). Without ``reference_lla`` the frame is kept (Georef()).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch

from snapseg.data.capture import Capture
from snapseg.data.dataset import CameraSpec, View
from snapseg.geo.georef import Georef
from snapseg.infra.atomic import read_json
from snapseg.infra.errors import InputError

from .colmap import place_image, pose_matrix, sequence_of
from .sfm_labels import Observations, add_label_arguments, label_points, write_sfm_points

SUPPORTED = ("perspective", "simple_radial", "radial", "brown", "fisheye")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("reconstruction", type=Path, metavar="RECONSTRUCTION.json", help="OpenSfM reconstruction file")
    p.add_argument(
        "--images",
        type=Path,
        default=None,
        metavar="DIR",
        help="folder of the shots' images (default: images/ beside the reconstruction file)",
    )
    p.add_argument(
        "--reconstruction",
        dest="index",
        type=int,
        default=None,
        metavar="K",
        help="which reconstruction of the file to import (0-based), needed when it holds several",
    )
    p.add_argument(
        "--tracks",
        type=Path,
        default=None,
        metavar="FILE",
        help="OpenSfM tracks.csv for track lengths and label observations "
        "(default: tracks.csv beside the reconstruction file, if present)",
    )
    p.add_argument("--platform", choices=("car", "backpack"), default="car", help="platform of every view")
    p.add_argument(
        "--sequence",
        default=None,
        help="sequence id of every view (default: each image's first subfolder, else 'opensfm')",
    )
    add_label_arguments(p)


# --------------------------------------------------------------------------------------------
# cameras and poses
# --------------------------------------------------------------------------------------------
def camera_spec(key: str, d: dict, where: Path) -> CameraSpec:
    """An OpenSfM camera as a snapseg camera (corner convention; see the module docstring)."""
    pt = d.get("projection_type", "perspective")
    if pt not in SUPPORTED:
        raise InputError(
            where,
            f"camera {key!r}: projection {pt!r} is not supported (snapseg needs pinhole or "
            f"fisheye cameras); supported: {', '.join(SUPPORTED)}",
        )
    try:
        w, h = int(d["width"]), int(d["height"])
        g = lambda k: float(d.get(k, 0.0))  # noqa: E731
        if pt in ("perspective", "fisheye"):
            fxn = fyn = float(d["focal"])
            cxn = cyn = 0.0
        else:
            fxn, fyn, cxn, cyn = float(d["focal_x"]), float(d["focal_y"]), g("c_x"), g("c_y")
    except KeyError as e:
        raise InputError(where, f"camera {key!r}: missing field {e.args[0]!r}") from None
    except (TypeError, ValueError):
        raise InputError(where, f"camera {key!r}: fields must be numbers") from None
    if w <= 0 or h <= 0:
        raise InputError(where, f"camera {key!r}: image size must be positive, got {w}x{h}")
    s = max(w, h)
    if pt == "fisheye":
        dist = [g("k1"), g("k2"), 0.0, 0.0]
    elif pt == "brown":
        dist = [g("k1"), g("k2"), g("p1"), g("p2"), g("k3")]
    else:  # perspective, simple_radial, radial: radial terms only
        dist = [g("k1"), g("k2"), 0.0, 0.0, 0.0]
    spec = CameraSpec(
        "fisheye" if pt == "fisheye" else "pinhole", w, h, fxn * s, fyn * s, w / 2 + cxn * s, h / 2 + cyn * s, dist
    )
    if not (spec.fx > 0 and spec.fy > 0) or not all(map(math.isfinite, [spec.cx, spec.cy, *dist])):
        raise InputError(where, f"camera {key!r}: focal lengths must be positive and parameters finite")
    return spec


def rotation_from_axis_angle(r: np.ndarray) -> np.ndarray:
    """Rodrigues: axis-angle (3,) -> rotation matrix (3, 3)."""
    r = np.asarray(r, np.float64)
    theta = float(np.linalg.norm(r))
    if theta < 1e-15:
        return np.eye(3)
    k = r / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * K + (1 - math.cos(theta)) * K @ K


# --------------------------------------------------------------------------------------------
# georeferencing: topocentric ENU -> UTM
# --------------------------------------------------------------------------------------------
def utm_epsg(lat: float, lon: float) -> int:
    """EPSG code of the WGS 84 UTM zone of (lat, lon) degrees, with the Norway and Svalbard exceptions."""
    lon = (lon + 180.0) % 360.0 - 180.0
    zone = int((lon + 180.0) // 6.0) % 60 + 1
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    elif 72.0 <= lat < 84.0 and 0.0 <= lon < 42.0:
        zone = 31 if lon < 9.0 else 33 if lon < 21.0 else 35 if lon < 33.0 else 37
    return (32600 if lat >= 0 else 32700) + zone


class EnuToUtm:
    """Maps a topocentric ENU frame at (lat0, lon0, alt0) (degrees, metres above the WGS 84 ellipsoid) to the
    UTM zone of that point: ``utm(enu)`` (N, 3) -> (N, 3) easting, northing, ellipsoidal height."""

    def __init__(self, lat0: float, lon0: float, alt0: float):
        from pyproj import Transformer  # lazy: pyproj (0.5 s), kept off `snapseg import --help`

        self.lat0, self.lon0, self.alt0 = lat0, lon0, alt0
        self.epsg = utm_epsg(lat0, lon0)
        self._to_ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
        self._to_lla = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)
        self._to_utm = Transformer.from_crs("EPSG:4326", f"EPSG:{self.epsg}", always_xy=True)
        self.ecef0 = np.array(self._to_ecef.transform(lon0, lat0, alt0), np.float64)
        la, lo = math.radians(lat0), math.radians(lon0)
        # columns: east, north, up unit vectors in ECEF
        self.ecef_R_enu = np.array(
            [
                [-math.sin(lo), -math.sin(la) * math.cos(lo), math.cos(la) * math.cos(lo)],
                [math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la) * math.sin(lo)],
                [0.0, math.cos(la), math.sin(la)],
            ]
        )
        e0, n0 = self._to_utm.transform(lon0, lat0)
        self.origin = (float(e0), float(n0), float(alt0))

    def utm(self, enu: np.ndarray) -> np.ndarray:
        enu = np.asarray(enu, np.float64).reshape(-1, 3)
        ecef = enu @ self.ecef_R_enu.T + self.ecef0
        lon, lat, h = self._to_lla.transform(ecef[:, 0], ecef[:, 1], ecef[:, 2])
        e, n = self._to_utm.transform(lon, lat)
        return np.column_stack([e, n, h])

    def local_R_enu(self, step: float = 10.0) -> np.ndarray:
        """(3, 3) rotation of the ENU axes into the UTM grid at the reference: about z by the convergence
        angle (the rotation closest to the horizontal Jacobian, by central differences of ``step`` metres)."""
        p = self.utm(np.array([[step, 0, 0], [-step, 0, 0], [0, step, 0], [0, -step, 0]]))
        J = np.column_stack([p[0, :2] - p[1, :2], p[2, :2] - p[3, :2]]) / (2 * step)
        U, _, Vt = np.linalg.svd(J)
        R2 = U @ Vt
        R = np.eye(3)
        R[:2, :2] = R2
        return R


# --------------------------------------------------------------------------------------------
# tracks.csv
# --------------------------------------------------------------------------------------------
def read_tracks(path: Path, shots: set[str]) -> list[tuple[str, str, float, float]]:
    """Rows (shot, track id, x, y) of an OpenSfM tracks.csv (tab-separated: image, track id, feature id,
    normalized x, y, ...; a first line OPENSFM_TRACKS_VERSION_* is skipped), for the given shots only."""
    rows = []
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read: {e}") from None
    for n, line in enumerate(lines, 1):
        if not line.strip() or line.startswith("OPENSFM_TRACKS_VERSION"):
            continue
        f = line.split("\t")
        try:
            if f[0] in shots:
                rows.append((f[0], f[1], float(f[3]), float(f[4])))
        except (IndexError, ValueError):
            raise InputError(path, f"line {n}: expected tab-separated image, track id, feature id, x, y, ...") from None
    return rows


# --------------------------------------------------------------------------------------------
# read
# --------------------------------------------------------------------------------------------
def _pick(recs, path: Path, index: int | None) -> dict:
    if not isinstance(recs, list) or not recs or not all(isinstance(r, dict) for r in recs):
        raise InputError(path, "not an OpenSfM reconstruction file (expected a non-empty list of reconstructions)")
    if index is None:
        if len(recs) > 1:
            sizes = ", ".join(str(len(r.get("shots", {}))) for r in recs)
            raise InputError(
                path,
                f"holds {len(recs)} reconstructions (shots: {sizes}); pick one with "
                f"--reconstruction K (0 to {len(recs) - 1})",
            )
        index = 0
    if not 0 <= index < len(recs):
        raise InputError(
            path, f"--reconstruction {index}: the file holds {len(recs)} reconstruction(s) (0 to {len(recs) - 1})"
        )
    return recs[index]


def read(args: argparse.Namespace, root: Path) -> Capture:
    """Read one reconstruction, place its images under ``root/images/`` and write ``root/points/sfm.npz``."""
    path: Path = args.reconstruction
    rec = _pick(read_json(path), path, args.index)
    conv = _reference_frame(rec, path)
    names = sorted(rec["shots"])
    views, shot_R, shot_t = _read_shots(args, rec, path, root, conv)
    pids, xyz_enu, colors = _read_points(rec, path)
    track, tracked_obs = _read_track_observations(args, path, pids, names, views)
    obs = Observations.empty()
    if getattr(args, "labels", None) is not None:
        obs = tracked_obs if tracked_obs is not None else reprojected_observations(xyz_enu, shot_R, shot_t, views)
    labels = label_points(args, len(pids), obs, [(n, v.camera.width, v.camera.height) for n, v in zip(names, views)])

    if conv is not None:
        xyz = conv.utm(xyz_enu) - np.array(conv.origin) if len(xyz_enu) else xyz_enu
        georef = Georef(f"EPSG:{conv.epsg}", conv.origin)
    else:
        xyz, georef = xyz_enu, Georef()
    cloud = write_sfm_points(root, xyz, labels, colors, track, np.zeros(len(pids), np.float32))
    name = args.out.name if getattr(args, "out", None) else "opensfm"
    return Capture(name=name, source="opensfm", georef=georef, views=views, points=[cloud])


def _reference_frame(rec: dict, path: Path) -> EnuToUtm | None:
    """The reconstruction's ENU -> UTM conversion from its ``reference_lla``, or None (a local frame); also
    checks that it has cameras and shots."""
    cams_json, shots_json = rec.get("cameras"), rec.get("shots")
    if not isinstance(cams_json, dict) or not isinstance(shots_json, dict) or not shots_json:
        raise InputError(path, "the reconstruction has no cameras or no shots")
    lla = rec.get("reference_lla")
    if lla is None:
        return None
    try:
        lat, lon, alt = float(lla["latitude"]), float(lla["longitude"]), float(lla.get("altitude", 0.0))
    except (KeyError, TypeError, ValueError):
        raise InputError(path, "reference_lla: expected latitude, longitude (and altitude) numbers") from None
    if not (-80.0 <= lat <= 84.0 and all(map(math.isfinite, (lon, alt)))):
        raise InputError(
            path,
            f"reference_lla: needs finite numbers and a latitude within the UTM zones "
            f"(80S to 84N), got ({lat}, {lon}, {alt})",
        )
    return EnuToUtm(lat, lon, alt)


def _read_shots(
    args: argparse.Namespace, rec: dict, path: Path, root: Path, conv: EnuToUtm | None
) -> tuple[list[View], list[np.ndarray], list[np.ndarray]]:
    """The shots as views in name order (images placed under ``root``), with OpenSfM's cam_R_world and
    cam_t_world of each."""
    cams_json, shots_json = rec["cameras"], rec["shots"]
    cams: dict[str, CameraSpec] = {}  # converted when a shot uses them: an unused camera is not refused
    local_R_enu = conv.local_R_enu() if conv is not None else np.eye(3)
    images_dir: Path = args.images or path.parent / "images"
    views, shot_R, shot_t = [], [], []
    for k, name in enumerate(sorted(shots_json)):
        s = shots_json[name]
        where = f"shot {name!r}"
        try:
            r = np.array(s["rotation"], np.float64).reshape(3)
            t = np.array(s["translation"], np.float64).reshape(3)
            cam_key = s["camera"]
        except (KeyError, TypeError, ValueError):
            raise InputError(
                path, f"{where}: expected rotation (3 numbers), translation (3 numbers) and camera"
            ) from None
        if not (np.isfinite(r).all() and np.isfinite(t).all()):
            raise InputError(
                path,
                f"{where}: rotation {s['rotation']} and translation {s['translation']} must be finite "
                f"numbers: not a pose",
            )
        R = rotation_from_axis_angle(r)
        if not isinstance(cams_json.get(cam_key), dict):
            raise InputError(path, f"{where}: unknown camera {cam_key!r}")
        if cam_key not in cams:
            cams[cam_key] = camera_spec(cam_key, cams_json[cam_key], path)
        spec = cams[cam_key]
        world_T_cam = pose_matrix(R.T, -R.T @ t)
        if conv is not None:
            centre = conv.utm(world_T_cam[:3, 3])[0] - np.array(conv.origin)
            world_T_cam = pose_matrix(local_R_enu @ world_T_cam[:3, :3], centre)
        ct = s.get("capture_time")
        time = (
            float(ct) if isinstance(ct, (int, float)) and not isinstance(ct, bool) and math.isfinite(ct) else float(k)
        )
        rel = place_image(images_dir / name, root, name, spec.width, spec.height, f"OpenSfM {where}")
        views.append(
            View(
                id=name,
                image=rel,
                camera=spec,
                world_T_cam=world_T_cam,
                time=time,
                platform=args.platform,
                sequence=args.sequence or sequence_of(name, "opensfm"),
            )
        )
        shot_R.append(R)
        shot_t.append(t)
    return views, shot_R, shot_t


def _read_points(rec: dict, path: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Point ids, coordinates (N, 3) in the reconstruction's frame and colours (N, 3)."""
    pts_json = rec.get("points") or {}
    pids = sorted(pts_json)
    try:
        xyz_enu = np.array([pts_json[p]["coordinates"] for p in pids], np.float64).reshape(-1, 3)
        colors = np.array([pts_json[p].get("color", [0, 0, 0]) for p in pids], np.float64).reshape(-1, 3)
    except (KeyError, TypeError, ValueError):
        raise InputError(path, "points: each point needs coordinates (3 numbers) and color (3 numbers)") from None
    return pids, xyz_enu, colors


def _read_track_observations(
    args: argparse.Namespace, path: Path, pids: list[str], names: list[str], views: list[View]
) -> tuple[np.ndarray, Observations | None]:
    """Per-point observation counts (N,) and the observed pixels from tracks.csv (None without the file)."""
    tracks_path = args.tracks or (path.parent / "tracks.csv")
    if args.tracks is not None and not tracks_path.is_file():
        raise InputError(tracks_path, "tracks file does not exist")
    index = {p: i for i, p in enumerate(pids)}
    track = np.zeros(len(pids), np.int32)
    tracked_obs = None
    if tracks_path.is_file():
        rows = [r for r in read_tracks(tracks_path, set(names)) if r[1] in index]
        shot_index = {n: i for i, n in enumerate(names)}
        pi = np.array([index[r[1]] for r in rows], np.int64)
        np.add.at(track, pi, 1)
        ii = np.array([shot_index[r[0]] for r in rows], np.int64)
        uv = np.array([[r[2], r[3]] for r in rows], np.float64).reshape(-1, 2)
        for i in np.unique(ii):  # normalized -> corner-convention pixels
            c = views[i].camera
            uv[ii == i] = uv[ii == i] * max(c.width, c.height) + np.array([c.width / 2, c.height / 2])
        tracked_obs = Observations(pi, ii, uv)
    return track, tracked_obs


def reprojected_observations(
    xyz: np.ndarray, shot_R: list[np.ndarray], shot_t: list[np.ndarray], views: list[View]
) -> Observations:
    """Observations of the world points ``xyz`` (N, 3) (OpenSfM's frame) in every shot where they project in
    front, within the field of view and inside the image (snapseg's camera model; no occlusion test)."""
    parts = []
    for i, (R, t, v) in enumerate(zip(shot_R, shot_t, views)):
        p_cam = torch.as_tensor(xyz @ R.T + t, dtype=torch.float64)
        uv, valid = v.camera.to_camera(torch.float64).project(p_cam)
        keep = valid.numpy()
        parts.append(Observations(np.nonzero(keep)[0], np.full(int(keep.sum()), i), uv.numpy()[keep]))
    return Observations.concat(parts)
