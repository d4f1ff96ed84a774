"""`snapseg validate --data DIR`: parse every record of a dataset and check every referenced file."""

from __future__ import annotations

import argparse

from snapseg.data.images import read_image
from snapseg.infra.errors import InputError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--images", action="store_true", help="also decode every image and check its size")


def run(args: argparse.Namespace) -> int:
    from snapseg.data.dataset import DatasetReader  # torch (through the cameras): `validate --help` stays light

    reader = DatasetReader(args.data)
    reader.validate()
    if args.images:
        views = [v for s in reader.segments() for v in s.views] + [q.view for q in reader.queries()]
        for v in views:
            img = read_image(reader.path(v.image))
            if img.shape[:2] != (v.camera.height, v.camera.width):
                raise InputError(reader.path(v.image), f"size {img.shape[1]}x{img.shape[0]} differs from its camera")
    n_seg = len(reader.segment_ids)
    print(
        f"{reader.root}: ok ({n_seg} segments, {len(reader.queries())} queries, splits "
        + ", ".join(f"{k}={len(v)}" for k, v in reader.splits.items())
        + ")"
    )
    return 0
