"""`snapseg import colmap|opensfm|kitti|orthophoto|points ...`: bring a capture into a snapseg dataset.

A capture import builds the whole dataset in a temporary folder beside ``--out`` and swaps it in only when
it is complete and valid (an existing non-empty ``--out`` is refused unless ``--overwrite``). It then lays
the capture out into tiles and splits (:mod:`snapseg.importers.layout`, the same options as ``snapseg layout``),
validates the result and prints a summary. ``import colmap|opensfm --locations FILE.csv | --gps-exif`` first
scales and georeferences the capture (:mod:`snapseg.importers.georeference`). ``import orthophoto`` adds an orthophoto, and ``import points`` labelled point files, to an existing dataset.
The reverse, ``snapseg export`` (:mod:`snapseg.exporters.cli`), writes a dataset in the formats these read.
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

from snapseg.data.capture import write_capture
from snapseg.infra.atomic import atomic_dir
from snapseg.infra.errors import InputError
from snapseg.infra.settings import HelpFormatter

from .georeference import add_georeference_arguments, georeference, prepare, summary_lines
from .layout import LayoutConfig, add_layout_arguments, lay_out, layout_settings, summary

# importer -> (module, one-line help); modules are imported only when used.
IMPORTERS: dict[str, tuple[str, str]] = {
    "colmap": ("snapseg.importers.colmap", "a COLMAP (or hloc) sparse model, text or binary, with its images"),
    "opensfm": ("snapseg.importers.opensfm", "an OpenSfM reconstruction.json with its images"),
    "kitti": ("snapseg.importers.kitti", "a KITTI odometry sequence: images, poses, calibration, LiDAR"),
    "orthophoto": ("snapseg.importers.orthophoto", "a GeoTIFF or world-file orthophoto, attached to every segment"),
    "points": (
        "snapseg.importers.points",
        "labelled LAS/LAZ, PLY, PCD, NPZ or SemanticKITTI points, added to a dataset",
    ),
}


ADD_TO_DATASET = ("orthophoto", "points")  # importers that add to an existing --data dataset


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="importer", metavar="SOURCE", required=True)
    for name, (module, help_) in IMPORTERS.items():  # importer modules keep heavy imports inside functions
        q = sub.add_parser(name, help=help_, description=help_, formatter_class=HelpFormatter)
        importlib.import_module(module).add_arguments(q)
        if name in ("colmap", "opensfm"):
            add_georeference_arguments(q, crs_flag=name == "opensfm")  # colmap has its own --crs
        if name not in ADD_TO_DATASET:
            q.add_argument("--out", type=Path, required=True, help="dataset folder to write")
            q.add_argument("--overwrite", action="store_true", help="replace an existing non-empty --out")
            add_layout_arguments(q)
        # -v/-q also after the importer's name (`import colmap ... -q`); SUPPRESS keeps a -q given before it
        noise = q.add_mutually_exclusive_group()
        noise.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS, help="more messages (debug)")
        noise.add_argument(
            "-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="warnings and results only"
        )


def settings(args: argparse.Namespace):
    """The layout settings of a capture import (an orthophoto or points import has none)."""
    return LayoutConfig() if args.importer in ADD_TO_DATASET else layout_settings(args)


def output_folder(args: argparse.Namespace) -> Path | None:
    return getattr(args, "out", None) or getattr(args, "data", None)


def run(args: argparse.Namespace) -> int:
    module = importlib.import_module(IMPORTERS[args.importer][0])
    if args.importer in ADD_TO_DATASET:
        return int(module.run(args) or 0)
    out: Path = args.out
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not args.overwrite:
        raise InputError(out, "exists and is not empty; pass --overwrite to replace it")
    read_args, request = prepare(args) if args.importer in ("colmap", "opensfm") else (args, None)
    with atomic_dir(out) as tmp:
        capture = module.read(read_args, tmp)
        if request is not None:  # one place for every SfM importer: poses and point files alike
            capture = georeference(capture, tmp, request)
        write_capture(tmp, capture)
        reader = lay_out(tmp, capture, settings(args))
        text = summary(reader, capture)
        if args.importer in ("colmap", "opensfm"):
            text = "\n".join([text, *summary_lines(capture)])
    print(text.replace(str(tmp), str(out)))
    return 0
