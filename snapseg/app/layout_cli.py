"""`snapseg layout --data DATASET`: redo the tile layout of an imported dataset (see snapseg.importers.layout)."""

from __future__ import annotations

import argparse
from pathlib import Path

from snapseg.data.capture import read_capture
from snapseg.importers.layout import add_layout_arguments, lay_out, layout_settings, summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--data", type=Path, required=True, help="dataset folder written by `snapseg import` (holds capture.json)"
    )
    add_layout_arguments(p)


def output_folder(args: argparse.Namespace) -> Path:
    return args.data


def settings(args: argparse.Namespace):
    return layout_settings(args)


def run(args: argparse.Namespace) -> int:
    capture = read_capture(args.data)
    print(summary(lay_out(args.data, capture, settings(args)), capture))
    return 0
