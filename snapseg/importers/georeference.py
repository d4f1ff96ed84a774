"""Scale and georeference an imported SfM model: ``--locations FILE.csv --crs CRS`` or ``--gps-exif``.

The importer reads the model into its own levelled frame (z up, arbitrary scale and heading); this module
reads the cameras' measured positions, fits a robust horizontal similarity (:mod:`snapseg.geo.similarity`)
from the camera centres to them and applies it once to the whole capture: every view's pose and every SfM
point file (``points/*.npz``). The dataset then has the CRS and a new local origin (the rounded mean of the
inliers' positions and the vertical offset), and ``capture.json`` records the fit under ``georeference``.

- ``--locations FILE.csv``: one row per image, ``name,easting,northing[,up]`` in ``--crs`` (a header row
  starting with ``name`` and ``#`` comments are skipped; ``up`` may be left out or empty). Names are the
  model's image names. Default noise 0.5 m (surveyed, RTK or map-picked positions).
- ``--gps-exif``: each placed image's EXIF GPS (Pillow), projected with pyproj to ``--crs`` or to the UTM
  zone of their mean. Default noise 5 m (phone GPS). Images without GPS are left out of the fit.

The inlier threshold is 3 x noise and the largest accepted median horizontal residual 2 x noise (10 m for
GPS, 1 m for locations); ``--position-noise M`` sets the noise.
"""

from __future__ import annotations

import argparse
import csv
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from snapseg.data.capture import Capture
from snapseg.geo.georef import Georef, crs_string, parse_crs
from snapseg.geo.similarity import MIN_CAMERAS, Fit, Similarity2D, fit_similarity_2d
from snapseg.infra.atomic import save_npz
from snapseg.infra.errors import InputError

from .opensfm import utm_epsg

NOISE = {"locations": 0.5, "gps-exif": 5.0}  # metres, one sigma of the positions' horizontal error
GPS_IFD = 0x8825


def add_georeference_arguments(p: argparse.ArgumentParser, crs_flag: bool) -> None:
    """``--locations``, ``--gps-exif``, ``--position-noise`` (and ``--crs`` where the importer has none)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--locations",
        type=Path,
        default=None,
        metavar="FILE.csv",
        help="scale and georeference the model from camera positions: rows name,easting,northing[,up] in --crs",
    )
    g.add_argument(
        "--gps-exif",
        action="store_true",
        help="scale and georeference the model from the photos' EXIF GPS (UTM zone of their mean, or --crs)",
    )
    p.add_argument(
        "--position-noise",
        type=float,
        default=None,
        metavar="M",
        help="horizontal error of the positions, metres (default 0.5 for --locations, 5 for --gps-exif); "
        "inliers within 3x, median residual at most 2x",
    )
    if crs_flag:
        p.add_argument(
            "--crs",
            default=None,
            help="with --locations / --gps-exif: the projected CRS of the positions (EPSG:<code> or WKT)",
        )


def source_of(args: argparse.Namespace) -> str | None:
    """ "locations", "gps-exif" or None (no georeferencing asked)."""
    if getattr(args, "locations", None) is not None:
        return "locations"
    return "gps-exif" if getattr(args, "gps_exif", False) else None


def prepare(args: argparse.Namespace) -> tuple[argparse.Namespace, dict | None]:
    """Check the options before anything is read. Returns the arguments for the importer (its ``--crs``
    cleared: with a fit, ``--crs`` names the positions' frame, not the model's) and the request: source,
    target CRS (None: UTM of the GPS mean), noise and the locations rows."""
    source = source_of(args)
    if source is None:
        if getattr(args, "position_noise", None) is not None:
            raise InputError(None, "--position-noise needs --locations or --gps-exif")
        if getattr(args, "importer", None) == "opensfm" and getattr(args, "crs", None) is not None:
            raise InputError(None, "--crs (the positions' CRS) needs --locations or --gps-exif")
        return args, None
    noise = args.position_noise if args.position_noise is not None else NOISE[source]
    if not (math.isfinite(noise) and noise > 0):
        raise InputError(None, f"--position-noise must be a positive number of metres, got {noise}")
    crs = crs_string(parse_crs(args.crs, "--crs")) if getattr(args, "crs", None) is not None else None
    if source == "locations" and crs is None:
        raise InputError(args.locations, "--locations needs --crs, the projected CRS of its coordinates")
    images = getattr(args, "images", None)
    if images is None and getattr(args, "reconstruction", None) is not None:
        images = Path(args.reconstruction).parent / "images"  # OpenSfM's default
    request = {"source": source, "crs": crs, "noise": float(noise), "images": images}
    if source == "locations":
        request["rows"] = read_locations(args.locations)
        request["file"] = args.locations
    inner = argparse.Namespace(**vars(args))
    if hasattr(inner, "crs"):
        inner.crs = None
    return inner, request


def read_locations(path: Path) -> dict[str, tuple[float, float, float]]:
    """name -> (easting, northing, up or NaN) from a locations CSV (module docstring); InputError naming the
    file and line for a malformed row, a non-finite number, a repeated name or fewer than 3 rows."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(path, "locations file does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read the locations file: {e}") from None
    rows: dict[str, tuple[float, float, float]] = {}
    for n, row in enumerate(csv.reader(text.splitlines()), 1):
        row = [f.strip() for f in row]
        if not row or not any(row) or row[0].startswith("#") or (n == 1 and row[0].lower() == "name"):
            continue
        if len(row) not in (3, 4) or not row[0]:
            raise InputError(path, f"line {n}: expected name,easting,northing[,up], got {len(row)} field(s)")
        try:
            vals = [float(v) for v in row[1:3]] + [float(row[3]) if len(row) == 4 and row[3] else math.nan]
        except ValueError:
            raise InputError(path, f"line {n}: easting, northing and up must be numbers") from None
        if not all(map(math.isfinite, vals[:2])) or (len(row) == 4 and row[3] and not math.isfinite(vals[2])):
            raise InputError(path, f"line {n} ({row[0]}): coordinates must be finite numbers (NaN or inf given)")
        if row[0] in rows:
            raise InputError(path, f"line {n}: image {row[0]!r} is listed twice")
        rows[row[0]] = (vals[0], vals[1], vals[2])
    if len(rows) < MIN_CAMERAS:
        raise InputError(path, f"{len(rows)} location row(s): the fit needs at least {MIN_CAMERAS} cameras")
    return rows


def _rational(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return math.nan


def exif_gps(path: Path) -> tuple[float, float, float] | None:
    """(latitude, longitude degrees, altitude metres or NaN) from an image's EXIF GPS, or None without it."""
    try:
        with Image.open(path) as im:
            gps = dict(im.getexif().get_ifd(GPS_IFD))
    except (OSError, UnidentifiedImageError):
        return None
    try:
        lat = sum(_rational(x) / 60**k for k, x in enumerate(gps[2]))
        lon = sum(_rational(x) / 60**k for k, x in enumerate(gps[4]))
    except (KeyError, TypeError):
        return None
    lat = -lat if str(gps.get(1, "N")).upper().startswith("S") else lat
    lon = -lon if str(gps.get(3, "E")).upper().startswith("W") else lon
    alt = _rational(gps.get(6)) if 6 in gps else math.nan
    ref = gps.get(5, 0)
    if isinstance(ref, bytes):
        ref = ref[:1] == b"\x01"
    alt = -alt if ref in (1, True) else alt
    if not (math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90):
        return None
    return lat, lon, alt


def gps_positions(capture: Capture, root: Path, crs: str | None, where: object) -> tuple[dict, str]:
    """view id -> projected (e, n, up) of the views whose images (placed under ``root``) carry EXIF GPS, and
    the CRS used; InputError naming ``where`` with fewer than 3 such images."""
    from pyproj import Transformer  # lazy: pyproj (0.5 s), kept off `snapseg import --help`

    lla = {v.id: exif_gps(root / v.image) for v in capture.views}
    lla = {k: g for k, g in lla.items() if g is not None}
    if len(lla) < MIN_CAMERAS:
        raise InputError(
            where,
            f"--gps-exif: {len(lla)} of {len(capture.views)} images carry EXIF GPS; the fit needs at least "
            f"{MIN_CAMERAS}",
        )
    a = np.array(list(lla.values()), np.float64)
    if crs is None:
        lon0 = math.degrees(math.atan2(np.sin(np.radians(a[:, 1])).mean(), np.cos(np.radians(a[:, 1])).mean()))
        crs = f"EPSG:{utm_epsg(float(a[:, 0].mean()), lon0)}"
    tf = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    e, n = tf.transform(a[:, 1], a[:, 0])
    return {k: (float(e[i]), float(n[i]), float(a[i, 2])) for i, k in enumerate(lla)}, crs


def georeference(capture: Capture, root: Path, request: dict) -> Capture:
    """The capture mapped by the fit to the request's positions: poses, point files under ``root`` (rewritten
    in place), CRS, origin and the ``georeference`` record. InputError naming the positions' file (or the
    images folder for EXIF) when the fit is refused."""
    source, noise = request["source"], request["noise"]
    if source == "locations":
        where, crs, rows = request["file"], request["crs"], request["rows"]
        ids = {v.id for v in capture.views}
        unknown = [k for k in rows if k not in ids]
        if unknown:
            raise InputError(
                where,
                f"{len(unknown)} name(s) not among the model's images: {', '.join(unknown[:5])}"
                f"{' ...' if len(unknown) > 5 else ''}",
            )
        what = "locations"
    else:
        where, what = request.get("images") or root / "images", "GPS positions"  # the user's folder, not ours
        rows, crs = gps_positions(capture, root, request["crs"], where)
    used = [v for v in capture.views if v.id in rows]
    model = np.array([v.world_T_cam[:3, 3] for v in used], np.float64).reshape(-1, 3)
    target = np.array([rows[v.id] for v in used], np.float64).reshape(-1, 3)
    fit = fit_similarity_2d(model, target, noise, 2 * noise, where, what)
    sim = fit.transform
    inl = target[fit.inliers]
    origin = (float(np.round(inl[:, 0].mean())), float(np.round(inl[:, 1].mean())), float(np.round(sim.translation[2])))
    local = Similarity2D(sim.scale, sim.heading, tuple(np.asarray(sim.translation) - np.asarray(origin)))
    views = [replace(v, world_T_cam=local.apply_pose(v.world_T_cam)) for v in capture.views]
    for p in capture.points:
        _transform_points(root / p.file, local)
    record = _record(capture, source, request.get("file"), crs, noise, fit, used)
    return replace(capture, georef=Georef(crs, origin), views=views, georeference=record)


def _transform_points(path: Path, sim: Similarity2D) -> None:
    if path.suffix != ".npz":
        raise InputError(path, "only .npz point files can be georeferenced")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["xyz"] = sim.apply(arrays["xyz"]) if len(arrays["xyz"]) else arrays["xyz"]
    save_npz(path, **arrays)


def _record(capture: Capture, source: str, file, crs: str, noise: float, fit: Fit, used: list) -> dict:
    sim = fit.transform
    return {
        "source": source,
        "file": None if file is None else str(file),
        "crs": crs,
        "from": "the importer's levelled model frame (local, before georeferencing)",
        "from_origin": [float(v) for v in capture.georef.origin],
        "scale": sim.scale,
        "heading_deg": math.degrees(sim.heading),
        "rotation": sim.rotation.tolist(),
        "translation": list(sim.translation),
        "vertical": "median of altitudes" if np.isfinite(fit.up_residuals).any() else "none (0)",
        "noise_m": noise,
        "inlier_threshold_m": fit.threshold,
        "max_median_residual_m": 2 * noise,
        "median_residual_m": fit.median_residual,
        "cameras": [
            {
                "view": v.id,
                "residual_m": float(r),
                "up_residual_m": float(u) if math.isfinite(u) else None,
                "inlier": bool(i),
            }
            for v, r, u, i in zip(used, fit.residuals, fit.up_residuals, fit.inliers)
        ],
        "unused": [v.id for v in capture.views if v.id not in {u.id for u in used}],
    }


def summary_lines(capture: Capture) -> list[str]:
    """The import summary's georeferencing lines."""
    g = capture.georeference
    if g is None:
        if capture.georef.crs is None:
            return ["  not georeferenced, scale unknown (pass --locations FILE.csv --crs CRS or --gps-exif)"]
        return []
    cams = g["cameras"]
    src = "locations " + Path(g["file"]).name if g["source"] == "locations" else "EXIF GPS"
    lines = [
        f"  georeferenced from {src}: {sum(c['inlier'] for c in cams)} of {len(cams)} cameras inliers "
        f"({len(g['unused'])} without a position), scale {g['scale']:.4f}, heading {g['heading_deg']:.2f} deg, "
        f"median residual {g['median_residual_m']:.2f} m (at most {g['max_median_residual_m']:g} m)",
        "  horizontal residuals (m): "
        + ", ".join(f"{c['view']} {c['residual_m']:.2f}{'' if c['inlier'] else ' (outlier)'}" for c in cams[:20])
        + (" ..." if len(cams) > 20 else ""),
    ]
    return lines
