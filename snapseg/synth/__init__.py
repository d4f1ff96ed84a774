"""The synthetic city: procedural streets rendered with open3d ray casting into a snapseg dataset.

``generate(out, preset="tiny", segments=2, seed=0, workers=1) -> Path`` writes a dataset folder
(see docs/synth.md); the CLI is ``snapseg synth``.
"""

from .generate import generate
from .presets import PRESETS, SynthPreset, get_preset

__all__ = ["generate", "PRESETS", "SynthPreset", "get_preset"]
