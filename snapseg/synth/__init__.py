"""The synthetic city: procedural streets rendered with open3d ray casting into a snapseg dataset.

``synthesize(out, SynthConfig(preset="tiny", segments=2)) -> DatasetFolder`` writes a dataset folder (see
docs/synth.md) through ``generate(out, preset="tiny", segments=2, seed=0, workers=1) -> Path``; the CLI is
``snapseg synth``.
"""

from .config import SynthConfig
from .generate import generate, synthesize
from .presets import PRESETS, SynthPreset, get_preset

__all__ = ["generate", "synthesize", "SynthConfig", "PRESETS", "SynthPreset", "get_preset"]
