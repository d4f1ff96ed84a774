"""`snapseg import orthophoto FILE --data DATASET`: crop an orthophoto around every segment of a dataset.

Sources (read with rasterio, only the window around each segment):

- ``geotiff``: a GeoTIFF / COG (or any raster GDAL georeferences): its geotransform and CRS.
- ``worldfile``: a PNG or JPEG with an ESRI world file beside it (``.wld``, ``.jgw``/``.pgw``/``.tfw``,
  ``.jpgw``/``.pngw``/``.tifw``): six lines A, D, B, E, C, F; the centre of pixel (col, row) is at
  X = A col + B row + C, Y = D col + E row + F, so the top-left corner of the image is at
  (C - A/2 - B/2, F - D/2 - E/2). Its CRS comes from ``--crs`` or a ``.prj`` beside the image.

Placement: each segment gets the north-up crop of the bounding box of its tiles' footprints plus
``--margin`` metres, as ``aerial/<segment>/<id>.png`` and an Aerial record whose ``origin`` (top-left
corner) is in the dataset's local metres (``local = crs coords - dataset origin``, :mod:`snapseg.geo.georef`).
A source that is north-up with square pixels in the dataset's CRS is cut on its own pixel grid (no
resampling); any other one (rotated or sheared geotransform, non-square pixels, another CRS, geographic or
non-metre units) is resampled bilinearly by ``rasterio.warp.reproject`` onto a north-up grid in the
dataset's CRS whose square GSD keeps the source's pixel area at the segment. A dataset without a CRS
accepts only a source without one (its coordinates are then the dataset's frame). A segment the source
does not reach is skipped; a partly covered one is filled with black there; both are reported.

8-bit sources only: 3+ bands use bands 1-3 as RGB, 1-2 bands are gray (band 1), palettes are expanded.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from snapseg.data.capture import FILE as CAPTURE
from snapseg.data.dataset import Aerial, DatasetReader, DatasetWriter
from snapseg.data.images import write_image
from snapseg.infra.atomic import read_json, write_json
from snapseg.infra.errors import InputError
from snapseg.infra.progress import log

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")  # a source of these is an image with a world file


def detect_kind(path: Path) -> str:
    return "worldfile" if path.suffix.lower() in IMAGE_SUFFIXES else "geotiff"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, metavar="FILE", help="GeoTIFF/COG, or PNG/JPEG with a world file")
    p.add_argument("--data", type=Path, required=True, metavar="DATASET", help="dataset folder to add it to")
    p.add_argument("--margin", type=float, default=8.0, metavar="M", help="metres around the segment's tiles")
    p.add_argument(
        "--crs",
        default=None,
        metavar="CRS",
        help="CRS of the file's coordinates (EPSG:<code> or WKT), for files without one",
    )
    p.add_argument("--time", type=float, default=None, metavar="T", help="capture time, Unix seconds")
    p.add_argument("--id", default=None, metavar="NAME", help="aerial id (default: the file's stem)")


def attach(root: Path, georef, segments: list, spec: dict) -> list[str]:
    """Crop the orthophoto ``spec`` around each segment, write ``root/aerial/<segment>/<id>.png`` and put an
    Aerial record with id ``spec["id"]`` into ``segment.aerial`` (in place, replacing one of the same id).

    ``georef``: the dataset's :class:`snapseg.geo.georef.Georef`; ``segments``: :class:`snapseg.data.dataset.Segment`
    list, tiles in local metres; ``spec``: ``{"file", "kind", "crs", "time", "id", "margin"}`` as recorded
    in capture.json. Returns notes (segments skipped or partly covered). The caller writes the segments.
    InputError when the file cannot be read or placed in the dataset's CRS.
    """

    # lazy: rasterio and pyproj (0.5 s), kept off `snapseg import --help`
    from .georaster import PixelMapper, check_spec, crop, open_source, tile_corners, tile_samples

    check_spec(spec)
    root = Path(root)
    aid, margin, time = spec["id"], float(spec.get("margin", 8.0)), float(spec.get("time") or 0.0)
    dst_crs = georef.pyproj_crs()
    origin = np.asarray(georef.origin[:2], np.float64)
    notes: list[str] = []
    with open_source(spec) as src:
        name = src.path.name
        if dst_crs is None and src.crs is not None:
            raise InputError(
                src.path,
                f"is in {src.crs.name!r} but the dataset has no CRS (a local frame), so "
                f"it cannot be placed; import the capture with a CRS",
            )
        if dst_crs is not None and src.crs is None:
            raise InputError(src.path, f"has no CRS of its own; pass --crs (the dataset is in {dst_crs.name!r})")
        m = PixelMapper(src, dst_crs)
        for seg in segments:
            seg.aerial = [a for a in seg.aerial if a.id != aid]
            if not seg.tiles:
                continue
            samples = np.concatenate([tile_samples(t.tile) for t in seg.tiles]) + origin
            cover = float(m.inside(samples).mean())
            if cover == 0:
                notes.append(f"segment {seg.id}: not covered by {name}; no aerial image")
                continue
            corners = np.concatenate([tile_corners(t.tile) for t in seg.tiles]) + origin
            lo, hi = corners.min(0) - margin, corners.max(0) + margin
            img, x0, y0, gsd = crop(m, (lo[0], lo[1], hi[0], hi[1]), dst_crs)
            if cover < 1:
                notes.append(
                    f"segment {seg.id}: {name} covers only {100 * cover:.0f}% of its tiles; "
                    f"the rest of its aerial image is black"
                )
            rel = f"aerial/{seg.id}/{aid}.png"
            write_image(root / rel, np.ascontiguousarray(img.transpose(1, 2, 0)))
            seg.aerial.append(Aerial(aid, rel, (float(x0 - origin[0]), float(y0 - origin[1])), float(gsd), time))
    return notes


def run(args: argparse.Namespace) -> int:
    """Attach FILE to every segment of --data, rewrite their segment.json and record it in capture.json."""

    root: Path = args.data
    reader = DatasetReader(root)
    path = args.file.resolve()
    if not path.is_file():
        raise InputError(args.file, "orthophoto file does not exist")
    spec = {
        "file": str(path),
        "kind": detect_kind(path),
        "crs": args.crs,
        "time": args.time,
        "id": args.id or path.stem,
        "margin": args.margin,
    }
    segments = reader.segments()
    notes = attach(root, reader.georef, segments, spec)
    done = [s for s in segments if any(a.id == spec["id"] for a in s.aerial)]
    if not done:
        raise InputError(args.file, f"covers none of the {len(segments)} segments of {root}")
    writer = DatasetWriter(root, reader.name)
    for seg in segments:
        writer.write_segment(seg)
    cap = root / CAPTURE
    if cap.is_file():
        d = read_json(cap)
        d["orthophotos"] = [o for o in d.get("orthophotos") or [] if o.get("id") != spec["id"]] + [spec]
        write_json(cap, d)
    for n in notes:
        log.info(n)
    gsd = done[0].aerial[-1].gsd
    print(
        f"{root}: orthophoto {spec['id']} ({spec['kind']}) attached to {len(done)} of {len(segments)} "
        f"segments, {gsd:.3g} m/pixel" + (f"; recorded in {CAPTURE}" if cap.is_file() else "")
    )
    return 0
