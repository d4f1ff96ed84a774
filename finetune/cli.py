"""`snapseg finetune`: train the semantic head on frozen neural maps (or from scratch) and report.

Heavy imports (torch, Lightning) happen inside :func:`run`.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from snapseg.data.outputs import FinetuneSweep
from snapseg.infra import settings as settings_io
from snapseg.infra.errors import InputError
from snapseg.infra.settings import add_preset_argument, add_settings_arguments

from .config import MODES, PRESETS, FinetuneConfig
from .head import WEIGHT_SCHEMES


def _fractions(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not vals or any(not 0 < v <= 1 for v in vals):
        raise argparse.ArgumentTypeError(f"fractions must be in (0, 1], got {text!r}")
    return sorted(set(vals))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=Path, help="dataset folder with rasters/ (snapseg rasterize --data)")
    p.add_argument("--mapper", required=True, type=Path, help="mapper run folder (mapper.json + mapper.safetensors)")
    p.add_argument("--out", required=True, type=Path, help="output run folder (an existing one is resumed)")
    mode = p.add_mutually_exclusive_group()
    for flag, const, text in (
        (
            "--from-scratch",
            "scratch",
            "baseline: the same head on a mapper of the same config from its backbone weights (the rest "
            "fresh), trained end to end",
        ),
        ("--random-init", "random", "control: the same head on a FROZEN mapper of the same config, every weight fresh"),
        (
            "--imagenet-init",
            "imagenet",
            "control: the same head on the FROZEN mapper as pretraining started it (ImageNet backbone, the rest "
            "fresh from the pretraining seed)",
        ),
    ):
        mode.add_argument(
            flag,
            dest="settings.mode",
            action="store_const",
            const=const,
            default=argparse.SUPPRESS,
            help=f"{text} (= --mode {const})",
        )
    p.add_argument(
        "--sweep",
        type=_fractions,
        default=None,
        metavar="F1,F2,...",
        help="label-efficiency sweep: train pretrained, random, imagenet (a mapper with backbone weights) and scratch at each fraction into OUT/<mode>_f<F>/",
    )
    p.add_argument(
        "--fallback-checkpoint",
        action="store_true",
        help="if OUT/checkpoints/last.ckpt is unreadable, train afresh instead of stopping",
    )
    add_preset_argument(
        p, PRESETS, "settings every other source overrides: cpu (3-minute budget), paper (5k steps, the paper's)"
    )
    add_settings_arguments(
        p,
        FinetuneConfig,
        FinetuneConfig.preset("cpu"),
        exclude=("progress", "preset_name"),
        base_name="the cpu preset",
    )


def settings(args: argparse.Namespace):
    """FinetuneConfig: --preset < --config (YAML/JSON, or a run's head.json) < flags < --set."""
    opts = settings_io.resolve(FinetuneConfig, args, settings_io.preset_base(FinetuneConfig, args), file_key="options")
    opts = replace(opts, progress=opts.progress and not getattr(args, "quiet", False))
    if opts.mode not in MODES:
        raise InputError("--mode", f"must be one of {', '.join(MODES)}, got {opts.mode!r}")
    if opts.class_weights not in WEIGHT_SCHEMES:
        raise InputError("--class-weights", f"must be one of {', '.join(WEIGHT_SCHEMES)}, got {opts.class_weights!r}")
    if min(opts.max_steps, opts.batch_size, opts.val_every, 1 if opts.patience is None else opts.patience) < 1:
        raise InputError(None, "--max-steps, --batch-size, --val-every and --patience must be >= 1")
    if opts.workers < 0:
        raise InputError("--workers", f"must be >= 0, got {opts.workers}")
    if opts.devices < 1 or (args.sweep and opts.devices > 1):
        raise InputError("--devices", f"must be >= 1 (and 1 with --sweep), got {opts.devices}")
    if opts.max_minutes is not None and opts.max_minutes <= 0:
        raise InputError("--max-minutes", f"must be positive, got {opts.max_minutes}")
    return opts


def run(args: argparse.Namespace) -> int:
    # the stage (Lightning, the training pipeline, the report's figures) only when it runs
    from .pipeline import finetune
    from .report import headline_text
    from .sweep import sweep

    opts = settings(args)
    if args.sweep:
        rows = sweep(args.data, args.mapper, args.out, args.sweep, opts)
        f = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
        for r in rows:
            print(
                f"{r.mode:10s} fraction {r.fraction:<5g} tiles {r.num_train_tiles:4d} mean AP {f(r.mean_ap)} "
                f"calibrated mean F1 {f(r.calibrated_mean_f1)} mean recall {f(r.mean_recall)}"
            )
        print(f"sweep written to {FinetuneSweep(args.out).sweep_file}")
        return 0
    result = finetune(args.data, args.mapper, args.out, opts, fallback=args.fallback_checkpoint)
    report = result.report
    if not report:  # a DDP rank other than 0
        return 0
    print(
        f"{opts.mode}: {headline_text(report)} over {report['num_test_tiles']} {report['split']} tiles; "
        f"report in {result.run.report_markdown}"
    )
    return 0
