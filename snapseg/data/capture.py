"""What an importer read, before it is laid out into tiles and segments: ``DATASET/capture.json``.

A capture holds every posed view (local metres, see :mod:`snapseg.geo.georef`), every labelled point file and
the orthophotos to attach, with the dataset's georeferencing. ``snapseg layout`` reads it to (re)build
``segments/``, ``queries.jsonl`` and ``dataset.json``, so a layout can be redone with other options without
importing again. Paths are dataset-relative, like every record (docs/format.md); orthophoto sources may be
absolute, since they can be too large to copy.

    {"format": "snapseg.capture", "version": 1, "name": str, "source": str,
     "crs": str | null, "origin": [e0, n0, u0],
     "views": [View, ...], "points": [Points, ...], "orthophotos": [Orthophoto, ...],
     "imported_points": [Points, ...],   # optional: the files of `snapseg import points`
     "georeference": {...}}   # optional: the fit of `import --locations/--gps-exif` (docs/format.md)

``points`` go to every segment; ``imported_points`` (relative or absolute paths, docs/format.md) only to the
segments whose tiles they cover, and ``snapseg layout`` re-attaches them so (snapseg.importers.points).

Orthophoto: ``{"file": path, "kind": "geotiff" | "worldfile", "time": number}``.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from snapseg.geo.georef import Georef, parse_georef
from snapseg.infra.atomic import atomic_path, read_json, write_json
from snapseg.infra.errors import InputError

from .dataset import PointCloud, RecordContext, View, check_unique, parse_points, parse_view

FORMAT = "snapseg.capture"
VERSION = 1
FILE = "capture.json"


@dataclass
class Capture:
    name: str
    source: str  # the importer: "colmap", "opensfm", "kitti", ...
    georef: Georef = field(default_factory=Georef)
    views: list[View] = field(default_factory=list)
    points: list[PointCloud] = field(default_factory=list)
    orthophotos: list[dict] = field(default_factory=list)
    georeference: dict | None = None  # the fit of --locations / --gps-exif (snapseg.importers.georeference)
    imported_points: list[PointCloud] = field(default_factory=list)  # `snapseg import points` files

    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "name": self.name,
            "source": self.source,
            **self.georef.to_dict(),
            "views": [v.to_dict() for v in self.views],
            "points": [p.to_dict() for p in self.points],
            "orthophotos": list(self.orthophotos),
            **({} if self.georeference is None else {"georeference": self.georeference}),
            **({"imported_points": [p.to_dict() for p in self.imported_points]} if self.imported_points else {}),
        }


def write_capture(root: str | Path, capture: Capture) -> Path:
    path = Path(root) / FILE
    write_json(path, capture.to_dict())
    return path


def read_capture(root: str | Path, check_files: bool = True) -> Capture:
    """Read and validate ``root/capture.json`` (InputError naming the file and field)."""
    root = Path(root)
    path = root / FILE
    if not path.exists():
        raise InputError(root, f"no {FILE}: not an imported dataset (run `snapseg import ...` first)")
    d = read_json(path)
    ctx = RecordContext(path, root, check_files)
    if ctx.get(d, "format", "capture", str) != FORMAT:
        ctx.fail("capture.format", f"expected {FORMAT!r}")
    if ctx.get(d, "version", "capture", int) != VERSION:
        ctx.fail("capture.version", f"this snapseg reads version {VERSION}")
    views = [parse_view(ctx, v, f"views[{i}]") for i, v in enumerate(ctx.get(d, "views", "capture", list))]
    points = [
        parse_points(ctx, p, f"points[{i}]")
        for i, p in enumerate(ctx.get(d, "points", "capture", list, optional=True, default=[]))
    ]
    check_unique(ctx, [v.id for v in views], "views")
    check_unique(ctx, [p.id for p in points], "points")
    imported = [
        parse_points(ctx, p, f"imported_points[{i}]")
        for i, p in enumerate(ctx.get(d, "imported_points", "capture", list, optional=True, default=[]))
    ]
    orthos = ctx.get(d, "orthophotos", "capture", list, optional=True, default=[])
    georeference = ctx.get(d, "georeference", "capture", dict, optional=True, default=None)
    return Capture(
        ctx.get(d, "name", "capture", str),
        ctx.get(d, "source", "capture", str),
        parse_georef(d, path),
        views,
        points,
        orthos,
        georeference,
        imported,
    )


def place_file(src: str | Path, root: str | Path, rel: str) -> str:
    """Put the file ``src`` at ``root/rel`` (a hard link where the file system allows, else an atomic copy)
    and return ``rel``. An existing identical target (same inode) is kept."""
    src, dst = Path(src), Path(root) / rel
    if not src.is_file():
        raise InputError(src, "file does not exist")
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        if os.path.samefile(src, dst):
            return rel
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)
    return rel
