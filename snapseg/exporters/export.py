"""`snapseg export DATASET --out DIR`: a dataset in the formats other tools read, and the importers read back.

``DIR`` (built in a temporary sibling folder and renamed into place as a whole; docs/import.md, Export):

- ``colmap/``: a COLMAP text model of every posed view (:mod:`.colmap`), ``images/`` its images,
  ``locations.csv`` the cameras' true centres in the CRS (``snapseg import colmap --locations``);
- ``lidar/<segment>.laz`` (or ``.las`` without a LAZ backend) and ``classes.json`` (:mod:`.points`);
- ``orthophoto.tif``: a GeoTIFF mosaic of the aerial tiles (:mod:`.ortho`);
- ``export.json``: CRS, origin, counts, the files written and the model similarity.

The CRS is the dataset's (``dataset.json``); a dataset without one (the synthetic city) needs ``--crs`` and
``--origin``, the CRS coordinates of its local (0, 0, 0).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from snapseg.data.dataset import DatasetReader
from snapseg.geo.georef import Georef, crs_string, parse_crs
from snapseg.infra.atomic import atomic_dir, write_json
from snapseg.infra.errors import InputError

from .colmap import ModelFrame, check_cameras, place_images, posed_views, write_colmap, write_locations
from .config import ExportConfig
from .ortho import plan_mosaic, write_orthophoto
from .points import SCALE, write_lidar

FORMAT = "snapseg.export"
VERSION = 1


def dataset_georef(reader: DatasetReader, opt: ExportConfig) -> Georef:
    """The dataset's own CRS and origin, or ``--crs``/``--origin`` for a dataset without a CRS."""
    dataset_json = reader.root / "dataset.json"
    if reader.georef.crs is not None:
        if opt.crs is not None or opt.origin is not None:
            raise InputError(
                dataset_json, f"has its own CRS {reader.georef.crs}: --crs and --origin are only for one without"
            )
        return reader.georef
    if opt.crs is None or opt.origin is None:
        raise InputError(
            dataset_json,
            "has no CRS: pass --crs (a projected CRS) and --origin E,N[,H] (the CRS coordinates of its local 0,0,0)",
        )
    o = [float(v) for v in opt.origin] + [0.0] * (3 - len(opt.origin))
    return Georef(crs_string(parse_crs(opt.crs, "--crs")), (o[0], o[1], o[2]))


def model_frame(georef: Georef, opt: ExportConfig) -> ModelFrame:
    """The COLMAP model's frame: the CRS (identity, translated by the origin) or ``--model-similarity``."""
    if opt.model_similarity is None:
        return ModelFrame(1.0, 0.0, tuple(float(v) for v in georef.origin))
    s, heading_deg, tx, ty, tz = opt.model_similarity
    return ModelFrame(float(s), math.radians(heading_deg), (float(tx), float(ty), float(tz)))


def check_out(out: Path, overwrite: bool, root: Path) -> None:
    """Refuse a non-empty ``out`` without ``overwrite``, and an ``out`` that is the dataset or holds it
    (replacing it would delete the dataset)."""
    if root.resolve().is_relative_to(out.resolve()):
        raise InputError(out, f"is the dataset {root} or a folder holding it: export to another folder")
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not overwrite:
        raise InputError(out, "exists and is not empty; pass --overwrite to replace it")


def export_dataset(root: Path, out: Path, opt: ExportConfig, overwrite: bool = False) -> dict:
    """Write the export of the dataset ``root`` to ``out`` (atomically, as a whole); returns export.json."""
    check_out(out, overwrite, root)
    reader = DatasetReader(root)
    reader.validate()
    georef = dataset_georef(reader, opt)
    frame = model_frame(georef, opt)
    views = posed_views(reader)
    check_cameras(reader, views)  # every refusal before anything is written
    mosaic = plan_mosaic(reader)
    origin = np.asarray(georef.origin, np.float64)
    with atomic_dir(out) as tmp:
        n_cameras, n_images, n_points = write_colmap(reader, views, frame, tmp / "colmap")
        place_images(views, tmp)
        write_locations(views, origin, tmp / "locations.csv")
        lidar = write_lidar(reader, georef, tmp)
        ortho = None if mosaic is None else write_orthophoto(mosaic, georef, tmp / "orthophoto.tif")
        files = [f"colmap/{n}.txt" for n in ("cameras", "images", "points3D", "rigs", "frames")] + ["locations.csv"]
        files += [f"images/{v.name}" for v in views] + list(lidar) + (["classes.json"] if lidar else [])
        files += [] if ortho is None else ["orthophoto.tif"]
        doc = {
            "format": FORMAT,
            "version": VERSION,
            "dataset": str(root.resolve()),
            "crs": georef.crs,
            "origin": [float(v) for v in georef.origin],
            "model_similarity": _similarity_doc(opt, frame),
            "counts": {
                "cameras": n_cameras,
                "images": n_images,
                "sfm_points": n_points,
                "lidar_points": sum(lidar.values()),
                "lidar_files": lidar,
                "orthophoto_cells": 0 if ortho is None else ortho["size"][0] * ortho["size"][1],
            },
            "orthophoto": ortho,
            "las": {"scale_m": SCALE, "point_format": 6, "version": "1.4", "classes": "classes.json"}
            if lidar
            else None,
            "files": files,
        }
        write_json(tmp / "export.json", doc)
    return doc


def _similarity_doc(opt: ExportConfig, frame: ModelFrame) -> dict:
    """export.json's "model_similarity": ``x_model = scale * rotation @ x_local + translation``."""
    return {
        "frame": "crs" if opt.model_similarity is None else "similarity",
        "scale": frame.scale,
        "heading_deg": math.degrees(frame.heading),
        "rotation": frame.rotation.tolist(),
        "translation": list(frame.translation),
        "from": "dataset local metres (CRS - origin)",
    }


def summary(doc: dict, out: Path) -> str:
    c = doc["counts"]
    lines = [
        f"{out}: exported {c['images']} images ({c['cameras']} cameras), {c['sfm_points']} SfM points, "
        f"{c['lidar_points']} LiDAR points in {len(c['lidar_files'])} file(s), "
        + (
            "no orthophoto"
            if doc["orthophoto"] is None
            else f"a {'x'.join(map(str, doc['orthophoto']['size']))} orthophoto"
        ),
        f"  CRS {doc['crs']}, origin ({', '.join(f'{v:.3f}' for v in doc['origin'])})",
    ]
    s = doc["model_similarity"]
    if s["frame"] == "similarity":
        lines.append(
            f"  COLMAP model in x = {s['scale']:g} Rz({s['heading_deg']:g} deg) x_local + "
            f"({', '.join(f'{v:g}' for v in s['translation'])}); locations.csv holds the CRS centres"
        )
    else:
        lines.append("  COLMAP model in CRS coordinates")
    return "\n".join(lines)
