"""`snapseg export DATASET --out DIR`: write a dataset as a COLMAP model with images, LAS/LAZ and a GeoTIFF
(snapseg.exporters.export, docs/import.md "Export"). Imports its modules in ``run``: ``snapseg --help`` stays
light."""

from __future__ import annotations

import argparse
from pathlib import Path

from snapseg.infra.settings import add_settings_arguments, resolve

from .config import ExportConfig


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", type=Path, metavar="DATASET", help="dataset folder to export")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing non-empty --out")
    add_settings_arguments(p, ExportConfig, ExportConfig(), title="export")


def settings(args: argparse.Namespace):
    return resolve(ExportConfig, args, ExportConfig())


def output_folder(args: argparse.Namespace) -> Path | None:
    return getattr(args, "out", None)


def run(args: argparse.Namespace) -> int:
    from .export import export_dataset, summary  # the dataset reader (torch) and the writers only when it runs

    doc = export_dataset(args.dataset, args.out, settings(args), overwrite=args.overwrite)
    print(summary(doc, args.out))
    return 0
