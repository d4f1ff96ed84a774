"""The demo's stages: each one's settings object, built on its stage's preset, and the call of its one typed entry
point in this process (:mod:`snapseg.app.demo` runs them in order under the time plan of
:mod:`snapseg.app.demo_plan`).

A stage's settings are what `snapseg <stage>` resolves from the same choices (its preset, then the demo's
values), so the demo's numbers are those of the stage commands; tests/app/test_demo_stages.py compares them with
the CLI's.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from finetune.config import FinetuneConfig, check_options
from finetune.pipeline import finetune
from localize.config import LocalizeConfig
from localize.run import localize
from pretrain.config import PretrainConfig
from pretrain.train import train
from rasterize.config import RasterConfig
from rasterize.dataset_mode import rasterize_dataset
from snapseg.data.outputs import DatasetFolder, FinetuneRun, LocalizeRun, PretrainRun
from snapseg.infra.errors import InputError
from snapseg.infra.progress import bars_enabled, log
from snapseg.model import NeuralMapper
from snapseg.synth import SynthConfig, synthesize

MAP_VARIANTS = ["multi", "streetview", "aerial"]  # every map variant localized


@dataclass(frozen=True)
class StageCall:
    """One run of a stage's entry point: the folder it writes (held locked while it runs), its settings object and
    the preset they start from (the console line shows what differs), its options outside the settings, and the
    call itself."""

    folder: Path
    settings: Any
    base: Any
    run: Callable[[], Any]  # the entry point with ``settings``; returns the stage's result
    options: dict[str, Any] = field(default_factory=dict)  # e.g. rasterize's workers

    def describe(self) -> str:
        """``SettingsClass preset P, key=value, ...``: each setting that differs from the preset's, then the options."""
        now, was = _flat(asdict(self.settings)), _flat(asdict(self.base))
        changed = {k: v for k, v in now.items() if k not in was or was[k] != v} | self.options
        preset = getattr(self.base, "preset_name", None)
        head = type(self.settings).__name__ + (f" preset {preset}" if preset else " defaults")
        return ", ".join([head, *(f"{k}={_text(v)}" for k, v in changed.items())])


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        out |= _flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v}
    return out


def _text(v: Any) -> str:
    return ",".join(map(str, v)) if isinstance(v, (list, tuple)) else f"{v:g}" if isinstance(v, float) else str(v)


@dataclass
class Stage:
    name: str
    done: Callable[[Path], bool]  # are the stage's outputs complete?
    call: Callable[[argparse.Namespace, Path, float], StageCall]  # (args, out, training minutes) -> its run
    share: float  # share of the budget left for training, once the fixed costs are set aside
    at_least_as_long_as: str | None = None  # a stage whose wall time is this stage's minimum budget
    skip: Callable[[Path], str | None] = lambda o: None  # why the stage does not apply to this run (None: it does)
    # expected wall time outside the training budget (start-up, maps, solves, predictions): priced on this machine
    # before the first training stage (demo_plan.price_fixed_work); the stages before it train nothing
    fixed_s: float = 0.0


def minutes_setting(m: float) -> float:
    """A training budget as the stages take it: minutes to the hundredth (stage_budgets.json shows it so)."""
    return float(f"{m:.2f}")


def backbone_overrides(backbone: str | None) -> dict[str, str | int]:
    """Mapper settings for ``--backbone``: EfficientNet-Lite with its ImageNet weights (frozen as the preset
    says), BiT without weights and trained whole."""
    if backbone is None:
        return {}
    if backbone == "bit_resnet":
        return {"backbone": backbone, "backbone_weights": "none", "backbone_frozen_stages": 0}
    return {"backbone": backbone, "backbone_weights": "imagenet"}


def pretrain_config(preset: str, backbone: str | None) -> PretrainConfig:
    """The pretraining config the demo trains with: ``preset`` with the mapper settings of ``--backbone``."""
    cfg = PretrainConfig.preset(preset)
    return replace(cfg, mapper=replace(cfg.mapper, **backbone_overrides(backbone)))


def synth_settings(a: argparse.Namespace) -> SynthConfig:
    """The demo's city (``--segments`` 0 or none: the preset's number)."""
    return SynthConfig(a.preset, a.segments or None, a.seed, a.workers)


def pretrain_settings(a: argparse.Namespace, minutes: float) -> PretrainConfig:
    """:func:`pretrain_config` for ``minutes`` (``--pretrain-steps``, unless 0 or none: a cap on its steps)."""
    cfg = replace(pretrain_config(a.pretrain_preset, a.backbone), max_minutes=minutes_setting(minutes))
    return replace(cfg, max_steps=a.pretrain_steps) if a.pretrain_steps else cfg


def localize_settings(a: argparse.Namespace, o: Path) -> LocalizeConfig:
    """The cpu preset (5k hypotheses + coarse-to-fine refinement, voting at 10 deg bins) with the demo's solvers,
    every modality variant, the random-init and ImageNet-init controls, the frozen units' outputs pretraining
    computed, and ``--max-queries`` (0 or none: every query)."""
    return LocalizeConfig.preset(
        "cpu",
        solvers=[s.strip() for s in a.solvers.split(",") if s.strip()],
        modalities=list(MAP_VARIANTS),
        random_control=True,
        imagenet_control=True,
        frozen_cache=str(PretrainRun(o / "pretrain").frozen_cache),
        **({"max_queries": a.max_queries} if a.max_queries else {}),
    )


def finetune_settings(a: argparse.Namespace, o: Path) -> FinetuneConfig:
    """The cpu preset (validation every 100 steps; the demo's budgets replace its 3 minutes) at the demo's train
    fraction, reading the frozen ImageNet units' outputs of pretraining, localization and the other heads."""
    return FinetuneConfig.preset(
        "cpu",
        train_fraction=a.train_fraction,
        frozen_cache=str(PretrainRun(o / "pretrain").frozen_cache),
        progress=bars_enabled(),
    )


def check_arguments(a: argparse.Namespace, o: Path) -> None:
    """InputError (one line, exit status 2) for a demo flag that a stage would refuse, before any stage runs."""
    for flag, value in (
        ("--pretrain-steps", a.pretrain_steps),
        ("--finetune-steps", a.finetune_steps),
        ("--max-queries", a.max_queries),
    ):
        if value is not None and value < 0:
            raise InputError(flag, f"must be >= 1 (0: no cap), got {value}")
    try:
        synth_settings(a)
        pretrain_settings(a, 1.0)
        localize_settings(a, o)
        check_options(finetune_settings(a, o))
    except ValueError as e:
        raise InputError(None, str(e)) from None


def _synth(a: argparse.Namespace, o: Path, m: float) -> StageCall:
    cfg = synth_settings(a)
    return StageCall(o / "data", cfg, SynthConfig(), lambda: synthesize(o / "data", cfg, progress=bars_enabled()))


def _rasterize(a: argparse.Namespace, o: Path, m: float) -> StageCall:
    """Every tile's rasters (those already there are kept)."""
    cfg, workers = RasterConfig(), a.workers or 1

    def run():
        result = rasterize_dataset(o / "data", "auto", workers, cfg, progress=bars_enabled())
        for line in result.warnings:
            log.warning(f"rasterize: warning: {line}")
        return result

    return StageCall(o / "data" / "rasters", cfg, RasterConfig(), run, {"workers": workers})


def _pretrain(a: argparse.Namespace, o: Path, m: float) -> StageCall:
    cfg = pretrain_settings(a, m)
    base = PretrainConfig.preset(a.pretrain_preset)
    return StageCall(o / "pretrain", cfg, base, lambda: train(o / "data", o / "pretrain", cfg, progress=bars_enabled()))


def _localize(a: argparse.Namespace, o: Path, m: float) -> StageCall:
    """The pretrained mapper and its controls (an earlier, unfinished output folder is replaced)."""
    cfg = localize_settings(a, o)
    return StageCall(
        o / "localize",
        cfg,
        LocalizeConfig.preset("cpu"),
        lambda: localize(o / "data", o / "pretrain", o / "localize", cfg, progress=bars_enabled()),
    )


def _finetune(name: str, mode: str = "pretrained", same_steps_as: str | None = None):
    """A fine-tuning stage in ``mode``: time-budgeted (``--finetune-steps``: a cap on its steps), or exactly as many
    head steps as the finished run ``same_steps_as``."""

    def call(a: argparse.Namespace, o: Path, m: float) -> StageCall:
        cfg = replace(finetune_settings(a, o), mode=mode)
        if same_steps_as:
            cfg = replace(cfg, max_steps=FinetuneRun(o / same_steps_as).steps)
        else:
            cfg = replace(cfg, max_minutes=minutes_setting(m))
            cfg = replace(cfg, max_steps=a.finetune_steps) if a.finetune_steps else cfg
        base = FinetuneConfig.preset("cpu")
        return StageCall(o / name, cfg, base, lambda: finetune(o / "data", o / "pretrain", o / name, cfg))

    return call


def _no_backbone_weights(o: Path) -> str | None:
    """Why the ImageNet-init control does not apply: the pretrained mapper's backbones started from no weights."""
    if not NeuralMapper.read_config(PretrainRun(o / "pretrain").mapper).has_backbone_weights:
        return "the mapper's backbones started from no weights: it would equal finetune-random"
    return None


def stages() -> list[Stage]:
    """The demo's stages in order: (name, done?, its run, share of the time left, ...)."""
    return [
        Stage("synth", lambda o: DatasetFolder(o / "data").complete, _synth, 0.0),
        Stage("rasterize", lambda o: False, _rasterize, 0.0),  # cheap, and skips the tiles already done
        Stage("pretrain", lambda o: PretrainRun(o / "pretrain").complete, _pretrain, 0.64),
        Stage("localize", lambda o: LocalizeRun(o / "localize").complete, _localize, 0.0),
        Stage(
            "finetune-pretrained",
            lambda o: FinetuneRun(o / "finetune-pretrained").complete,
            _finetune("finetune-pretrained"),
            0.09,
        ),
        Stage(
            "finetune-random",
            lambda o: FinetuneRun(o / "finetune-random").complete,
            _finetune("finetune-random", "random", same_steps_as="finetune-pretrained"),
            0.09,
        ),
        Stage(
            "finetune-imagenet",
            lambda o: FinetuneRun(o / "finetune-imagenet").complete,
            _finetune("finetune-imagenet", "imagenet", same_steps_as="finetune-pretrained"),
            0.09,
            skip=_no_backbone_weights,
        ),
        Stage(
            "finetune-scratch",
            lambda o: FinetuneRun(o / "finetune-scratch").complete,
            _finetune("finetune-scratch", "scratch"),
            0.09,
            at_least_as_long_as="finetune-pretrained",
        ),
    ]
