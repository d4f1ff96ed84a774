"""`snapseg import colmap SPARSE_DIR --images DIR --out DATASET`: a COLMAP (or hloc) sparse model.

The model (text or binary, read with pycolmap) gives one View per registered image and one SfM point file
``points/sfm.npz`` (docs/import.md). Conventions:

- Pixels: COLMAP's camera models put (0, 0) at the upper-left corner of the upper-left pixel, whose centre is
  (0.5, 0.5) (src/colmap/sensor/models.h) -- exactly snapseg's corner convention, so cx, cy and keypoint
  coordinates are taken as they are (no 0.5 shift, unlike an OpenCV K).
- Poses: COLMAP stores cam_from_world (OpenCV camera axes); world_T_cam is its inverse.
- World frame: COLMAP's has no scale, gravity or geographic guarantee. Units are taken as metres (make the
  model metric first, e.g. with ``colmap model_aligner``). ``--up`` rotates the world to z-up: ``z`` keeps it,
  ``-y`` maps -y to +z, ``auto`` estimates the up direction from the cameras (:func:`estimate_up`). World
  coordinates are recentred on the mean camera centre (the offset kept as the dataset origin) when that is
  more than 1e4 m from 0. ``--crs`` declares that the model's frame is already in a projected CRS.
- Time: COLMAP stores none; view i (images sorted by name) gets time = i seconds, so the order of names is the
  trajectory order. EXIF times are not used (local time without a time zone, often whole seconds).
"""

from __future__ import annotations

import argparse
from pathlib import Path, PurePosixPath

import numpy as np
from PIL import Image, UnidentifiedImageError

from snapseg.data.capture import Capture, place_file
from snapseg.data.dataset import CameraSpec, View
from snapseg.geo.georef import Georef, crs_string, parse_crs
from snapseg.infra.errors import InputError

from .colmap_files import check_model, model_format
from .sfm_labels import Observations, add_label_arguments, label_points, write_sfm_points

# COLMAP model -> (snapseg model, function of params -> (fx, fy, cx, cy, dist)); params as COLMAP's models.h.
_MODELS = {
    "SIMPLE_PINHOLE": ("pinhole", lambda p: (p[0], p[0], p[1], p[2], [0, 0, 0, 0, 0])),
    "PINHOLE": ("pinhole", lambda p: (p[0], p[1], p[2], p[3], [0, 0, 0, 0, 0])),
    "SIMPLE_RADIAL": ("pinhole", lambda p: (p[0], p[0], p[1], p[2], [p[3], 0, 0, 0, 0])),
    "RADIAL": ("pinhole", lambda p: (p[0], p[0], p[1], p[2], [p[3], p[4], 0, 0, 0])),
    "OPENCV": ("pinhole", lambda p: (p[0], p[1], p[2], p[3], [p[4], p[5], p[6], p[7], 0])),
    "OPENCV_FISHEYE": ("fisheye", lambda p: (p[0], p[1], p[2], p[3], [p[4], p[5], p[6], p[7]])),
    "SIMPLE_FISHEYE": ("fisheye", lambda p: (p[0], p[0], p[1], p[2], [0, 0, 0, 0])),
    "FISHEYE": ("fisheye", lambda p: (p[0], p[1], p[2], p[3], [0, 0, 0, 0])),
    # fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6: OpenCV's rational model; only k4 = k5 = k6 = 0 is snapseg's
    "FULL_OPENCV": ("pinhole", lambda p: (p[0], p[1], p[2], p[3], [p[4], p[5], p[6], p[7], p[8]])),
}
_NPARAMS = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
    "OPENCV_FISHEYE": 8,
    "SIMPLE_FISHEYE": 3,
    "FISHEYE": 4,
    "FULL_OPENCV": 12,
}
FAR = 1e4  # metres: recentre a world whose mean camera centre is farther than this from 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "sparse",
        type=Path,
        metavar="SPARSE_DIR",
        help="COLMAP sparse model folder (cameras, images, points3D as .bin or .txt)",
    )
    p.add_argument(
        "--images", type=Path, required=True, metavar="DIR", help="folder the model's image names are relative to"
    )
    p.add_argument("--platform", choices=("car", "backpack"), default="car", help="platform of every view")
    p.add_argument(
        "--sequence",
        default=None,
        help="sequence id of every view (default: each image's first subfolder, else 'colmap')",
    )
    p.add_argument(
        "--up",
        choices=("auto", "z", "-y"),
        default=None,
        help="the model's up axis (write --up=-y): auto = estimated from the cameras (default; z with --crs)",
    )
    p.add_argument(
        "--crs",
        default=None,
        help="the model's world frame is this projected CRS (EPSG:<code> or WKT), e.g. after model_aligner; "
        "with --locations / --gps-exif: the CRS of the positions instead",
    )
    add_label_arguments(p)


# --------------------------------------------------------------------------------------------
# shared with the OpenSfM importer
# --------------------------------------------------------------------------------------------
def sequence_of(name: str, default: str) -> str:
    """The first folder of an image name ("seq1/0001.jpg" -> "seq1"), else ``default``."""
    parts = PurePosixPath(name).parts
    return parts[0] if len(parts) > 1 else default


def place_image(src: Path, root: Path, name: str, width: int, height: int, what: str) -> str:
    """Check the image ``src`` (exists, readable header of size width x height, no EXIF rotation) and place it
    at ``root/images/<name>``; returns that dataset-relative path. ``what`` names it in errors."""

    pure = PurePosixPath(name.replace("\\", "/"))
    if pure.is_absolute() or ".." in pure.parts or not pure.parts:
        raise InputError(src, f"{what}: image name {name!r} must be a relative path inside the image folder")
    if not src.is_file():
        raise InputError(src, f"{what}: image file does not exist")
    try:
        with Image.open(src) as im:
            size = im.size
            orientation = im.getexif().get(0x0112, 1)
    except (OSError, UnidentifiedImageError) as e:
        raise InputError(src, f"{what}: not a readable image: {e}") from None
    if size != (width, height):
        raise InputError(src, f"{what}: image is {size[0]}x{size[1]}, its camera is {width}x{height}")
    if orientation not in (1, None):
        raise InputError(
            src,
            f"{what}: EXIF orientation {orientation}: snapseg decodes images upright (the "
            f"orientation applied), so they would not match the camera; remove the tag first",
        )
    return place_file(src, root, f"images/{pure.as_posix()}")


def pose_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking the unit vector ``a`` to the unit vector ``b``."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-12:  # opposite: half a turn about any axis orthogonal to a
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def estimate_up(world_R_cam: np.ndarray) -> np.ndarray:
    """The world's up direction (3,) from camera rotations (V, 3, 3), for level-mounted cameras.

    Ground cameras have little roll, so their x axes (right) are horizontal: up is the direction most
    orthogonal to all of them (smallest eigenvector of sum x x^T), signed against the mean camera y axis (down).
    When the x axes do not span the horizontal plane (a straight drive: all parallel), up is the mean
    "minus camera down" projected onto the plane orthogonal to them. InputError when the cameras' down axes
    disagree (not upright cameras): pass --up then.
    """
    x, y = world_R_cam[:, :, 0], world_R_cam[:, :, 1]
    down = y.mean(0)
    if np.linalg.norm(down) < 0.5:
        raise InputError(
            None,
            f"--up auto: the cameras' down axes disagree (mean length {np.linalg.norm(down):.2f} "
            f"< 0.5), so the up direction cannot be estimated; pass --up z or --up -y",
        )
    evals, evecs = np.linalg.eigh(x.T @ x / len(x))  # ascending
    if evals[1] > 0.05:  # x axes span a plane: its normal
        up = evecs[:, 0]
    else:  # x axes (nearly) parallel: minus down, made orthogonal to them
        ax = evecs[:, 2]
        up = -down - (-down @ ax) * ax
    up = up / np.linalg.norm(up)
    return -up if up @ down > 0 else up


def level_and_recentre(
    world_T_cams: list[np.ndarray], xyz: np.ndarray, up: str | np.ndarray
) -> tuple[list[np.ndarray], np.ndarray, tuple[float, float, float]]:
    """Rotate the world so that ``up`` ("z", "-y", "auto" or a (3,) vector) is +z, then recentre it on the
    rounded mean camera centre when that is farther than FAR from 0. Returns the new (4, 4) poses, the (N, 3)
    points and the origin (the recentring offset, in the rotated frame)."""
    Rs = np.stack([T[:3, :3] for T in world_T_cams]) if world_T_cams else np.zeros((0, 3, 3))
    if isinstance(up, str):
        up = {"z": np.array([0.0, 0, 1]), "-y": np.array([0.0, -1, 0])}.get(up) if up != "auto" else estimate_up(Rs)
    R = rotation_between(np.asarray(up, np.float64), np.array([0.0, 0, 1]))
    poses = [pose_matrix(R @ T[:3, :3], R @ T[:3, 3]) for T in world_T_cams]
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3) @ R.T
    origin = np.zeros(3)
    if poses:
        centre = np.mean([T[:3, 3] for T in poses], 0)
        if np.linalg.norm(centre) > FAR:
            origin = np.round(centre)
    for T in poses:
        T[:3, 3] -= origin
    return poses, xyz - origin, (float(origin[0]), float(origin[1]), float(origin[2]))


# --------------------------------------------------------------------------------------------
# COLMAP
# --------------------------------------------------------------------------------------------
def camera_spec(model: str, width: int, height: int, params: list[float], where: Path, camera_id: int) -> CameraSpec:
    """A COLMAP camera as a snapseg camera (corner convention = COLMAP's, so no shift); InputError if the
    model has no exact snapseg equivalent."""
    if model not in _MODELS:
        raise InputError(where, f"camera {camera_id}: model {model} is not supported; supported: {', '.join(_MODELS)}")
    if len(params) != _NPARAMS[model]:
        raise InputError(where, f"camera {camera_id}: {model} needs {_NPARAMS[model]} parameters, got {len(params)}")
    if model == "FULL_OPENCV" and any(float(v) != 0 for v in params[9:12]):
        raise InputError(
            where, f"camera {camera_id}: FULL_OPENCV with k4, k5, k6 {list(params[9:12])}: only 0, 0, 0 is supported"
        )
    kind, f = _MODELS[model]
    fx, fy, cx, cy, dist = f([float(v) for v in params])
    if not (fx > 0 and fy > 0) or not all(np.isfinite([fx, fy, cx, cy, *dist])):
        raise InputError(where, f"camera {camera_id}: focal lengths must be positive and parameters finite")
    return CameraSpec(kind, int(width), int(height), fx, fy, cx, cy, [float(d) for d in dist])


def find_model(sparse: Path) -> Path:
    """``sparse`` itself when it holds a model, else its only numbered subfolder holding one (COLMAP writes
    sparse/0, sparse/1, ...)."""

    def has_model(d: Path) -> bool:
        return any((d / f"cameras.{e}").is_file() for e in ("bin", "txt"))

    if not sparse.is_dir():
        raise InputError(sparse, "COLMAP sparse model folder does not exist")
    if has_model(sparse):
        return sparse
    subs = sorted(d for d in sparse.iterdir() if d.is_dir() and d.name.isdigit() and has_model(d))
    if len(subs) == 1:
        return subs[0]
    if subs:
        raise InputError(sparse, f"holds {len(subs)} models ({', '.join(d.name for d in subs)}); pass one of them")
    raise InputError(sparse, "not a COLMAP sparse model: no cameras.bin or cameras.txt")


def read_model(sparse: Path):
    """The pycolmap Reconstruction at ``sparse`` (text or binary); InputError if it cannot be read."""
    import pycolmap  # lazy: pycolmap (0.5 s), kept off `snapseg import --help`

    path = find_model(sparse)
    check_model(path)  # damaged files: one line here, not a crash inside pycolmap
    try:
        return path, pycolmap.Reconstruction(str(path))
    except Exception as e:  # anything the checks missed, as one line
        line = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if line.startswith("[") and "] " in line:
            line = line.split("] ", 1)[1]  # drop pycolmap's "[file.cc:123]" prefix
        raise InputError(path, f"cannot read the COLMAP model: {line}") from None


def _call(x):
    """pycolmap 3.12+ made some properties methods (Image.cam_from_world, Rigid3d.matrix)."""
    return x() if callable(x) else x


def read(args: argparse.Namespace, root: Path) -> Capture:
    """Read the model, place its images under ``root/images/`` and write ``root/points/sfm.npz``."""
    path, rec = read_model(args.sparse)
    images = sorted((rec.images[i] for i in rec.reg_image_ids()), key=lambda im: im.name)
    if not images:
        raise InputError(path, "the model has no registered images")
    cameras = _camera_specs(rec, images, path)
    crs, up = _frame(args)

    poses, specs = [], []
    for im in images:
        R, t = _cam_from_world(im, path)
        poses.append(pose_matrix(R.T, -R.T @ t))
        specs.append(cameras[im.camera_id])

    pids = np.array(sorted(rec.points3D), np.int64)
    pts = [rec.points3D[int(p)] for p in pids]
    xyz = np.array([p.xyz for p in pts], np.float64).reshape(-1, 3)
    colors = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
    track = np.array([p.track.length() for p in pts], np.int32)
    err = np.array([max(float(p.error), 0.0) for p in pts], np.float32)  # COLMAP: -1 = not computed -> 0

    poses, xyz, origin = level_and_recentre(poses, xyz, up)

    views = []
    for k, (im, spec, T) in enumerate(zip(images, specs, poses)):
        rel = place_image(args.images / im.name, root, im.name, spec.width, spec.height, f"COLMAP image {im.image_id}")
        views.append(
            View(
                id=im.name,
                image=rel,
                camera=spec,
                world_T_cam=T,
                time=float(k),
                platform=args.platform,
                sequence=args.sequence or sequence_of(im.name, "colmap"),
            )
        )

    obs = _observations(images, pids) if getattr(args, "labels", None) is not None else Observations.empty()
    labels = label_points(args, len(pids), obs, [(im.name, s.width, s.height) for im, s in zip(images, specs)])
    cloud = write_sfm_points(root, xyz, labels, colors, track, err)
    name = args.out.name if getattr(args, "out", None) else "colmap"
    return Capture(name=name, source="colmap", georef=Georef(crs, origin), views=views, points=[cloud])


def _cam_from_world(im, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The image's cam_from_world rotation (3, 3) and translation (3,). pycolmap keeps a quaternion as it was
    read, and its matrix is a rotation only for a unit quaternion (else it scales and shears): a non-unit one
    is normalised here to the rotation it stands for; a zero or non-finite one cannot be a pose: refused."""
    pose = _call(im.cam_from_world)
    M = np.asarray(_call(pose.matrix), np.float64)  # (3, 4) cam_from_world
    q = np.asarray(pose.rotation.quat, np.float64)  # x, y, z, w
    norm = float(np.linalg.norm(q)) if np.isfinite(q).all() else float("nan")
    if not (norm > 1e-9) or not np.isfinite(M).all():
        fmt = model_format(path)
        where = path / (f"frames.{fmt}" if (path / f"frames.{fmt}").is_file() else f"images.{fmt}")
        raise InputError(
            where,
            f"image {im.image_id} {im.name!r}: its pose (quaternion {q[3]:g} {q[0]:g} {q[1]:g} {q[2]:g}, "
            f"translation {' '.join(f'{v:g}' for v in M[:, 3])}) cannot be a pose (zero or non-finite)",
        )
    if abs(norm - 1.0) > 1e-9:
        import pycolmap  # lazy: pycolmap (0.5 s), kept off `snapseg import --help`

        M = np.asarray(_call(pycolmap.Rigid3d(pycolmap.Rotation3d(q / norm), M[:, 3]).matrix), np.float64)
    return M[:3, :3], M[:3, 3]


def _camera_specs(rec, images: list, path: Path) -> dict[int, CameraSpec]:
    """The cameras of the registered images (an unused camera is not refused), by camera id."""
    cameras: dict[int, CameraSpec] = {}  # those of registered images only: an unused camera is not refused
    for cid in sorted({im.camera_id for im in images}):
        cam = rec.cameras[cid]
        model = getattr(cam, "model_name", None) or cam.model.name
        cameras[cid] = camera_spec(str(model), cam.width, cam.height, list(cam.params), path, cid)
    return cameras


def _frame(args: argparse.Namespace) -> tuple[str | None, str]:
    """The model frame's CRS (``--crs``, or None) and its up axis (``--up``; ``z`` with a CRS)."""
    crs = None
    if args.crs is not None:
        crs = crs_string(parse_crs(args.crs, "--crs"))
        if args.up not in (None, "z"):
            raise InputError(
                None, "--crs declares the model's frame as it is: it cannot be combined with --up auto or -y"
            )
    up = args.up or ("z" if crs else "auto")
    return crs, up


def _observations(images: list, pids: np.ndarray) -> Observations:
    """Every registered image's observed pixels of the model's 3D points (rows of ``pids`` order)."""
    index = {int(p): i for i, p in enumerate(pids)}
    parts = []
    for k, im in enumerate(images):
        rows = [(index[int(p.point3D_id)], p.xy[0], p.xy[1]) for p in im.points2D if p.has_point3D()]
        if rows:
            a = np.array(rows, np.float64)
            parts.append(Observations(a[:, 0].astype(np.int64), np.full(len(a), k, np.int64), a[:, 1:3]))
    return Observations.concat(parts)
