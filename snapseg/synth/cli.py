"""`snapseg synth`: generate the built-in synthetic city dataset."""

from __future__ import annotations

import argparse

from .presets import PRESETS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output dataset folder (a rerun completes it)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="default", help="size preset (see docs/synth.md)")
    p.add_argument("--segments", type=int, default=None, help="number of segments (default: the preset's)")
    p.add_argument("--seed", type=int, default=0, help="random seed: same seed + preset = identical files")
    p.add_argument("--workers", type=int, default=1, help="parallel processes, one segment each")


def run(args: argparse.Namespace) -> int:
    from .generate import generate

    out = generate(args.out, args.preset, args.segments, args.seed, args.workers, progress=True)
    print(f"wrote {out} (contact sheets: {out}/segments/*/contact_sheet.png)")
    return 0
