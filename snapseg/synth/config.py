"""The settings of the synthetic city (:class:`SynthConfig`, the flags of `snapseg synth`)."""

from __future__ import annotations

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
