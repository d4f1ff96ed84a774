"""`snapseg export DATASET --out DIR`: write a dataset as a COLMAP model with images, LAS/LAZ and a GeoTIFF
(snapseg.importers.export, docs/import.md "Export"). Imports its modules in ``run``: ``snapseg --help`` stays
light."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    from snapseg.infra.settings import add_settings_arguments

    from .export import ExportConfig

    p.add_argument("dataset", type=Path, metavar="DATASET", help="dataset folder to export")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing non-empty --out")
    add_settings_arguments(p, ExportConfig, ExportConfig(), title="export")


def settings(args: argparse.Namespace):
    from snapseg.infra.settings import resolve

    from .export import ExportConfig

    return resolve(ExportConfig, args, ExportConfig())


def output_folder(args: argparse.Namespace) -> Path | None:
    return getattr(args, "out", None)


def run(args: argparse.Namespace) -> int:
    from .export import export_dataset, summary

    doc = export_dataset(args.dataset, args.out, settings(args), overwrite=args.overwrite)
    print(summary(doc, args.out))
    return 0
