"""`snapseg synth`: generate the built-in synthetic city dataset."""

from __future__ import annotations

import argparse

from snapseg.infra import settings as settings_io
from snapseg.infra.progress import bars_enabled
from snapseg.infra.settings import add_settings_arguments

from .config import SynthConfig
from .generate import synthesize


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output dataset folder (a rerun completes it)")
    add_settings_arguments(p, SynthConfig, SynthConfig())


def settings(args: argparse.Namespace) -> SynthConfig:
    return settings_io.resolve(SynthConfig, args, SynthConfig())


def run(args: argparse.Namespace) -> int:
    out = synthesize(args.out, settings(args), progress=bars_enabled()).root
    print(f"wrote {out} (contact sheets: {out}/segments/*/contact_sheet.png)")
    return 0
