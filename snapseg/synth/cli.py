"""`snapseg synth`: generate the built-in synthetic city dataset."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from .presets import PRESETS


@dataclass
class SynthConfig:
    preset: str = "default"  # size preset: tiny, default, paper (see docs/synth.md)
    segments: int | None = None  # number of segments (None: the preset's)
    seed: int = 0  # random seed: same seed + preset = identical files
    workers: int = 1  # parallel processes, one segment each

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        if self.workers < 1 or (self.segments is not None and self.segments < 1):
            raise ValueError("workers and segments must be >= 1")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from snapseg.infra.settings import add_settings_arguments

    p.add_argument("--out", required=True, help="output dataset folder (a rerun completes it)")
    add_settings_arguments(p, SynthConfig, SynthConfig())


def settings(args: argparse.Namespace) -> SynthConfig:
    from snapseg.infra import settings as settings_io

    return settings_io.resolve(SynthConfig, args, SynthConfig())


def run(args: argparse.Namespace) -> int:
    from snapseg.infra.progress import bars_enabled

    from .generate import generate

    o = settings(args)
    out = generate(args.out, o.preset, o.segments, o.seed, o.workers, progress=bars_enabled())
    print(f"wrote {out} (contact sheets: {out}/segments/*/contact_sheet.png)")
    return 0
