"""`snapseg finetune`: train the semantic head on frozen neural maps (or from scratch) and report.

Heavy imports (torch, Lightning) happen inside :func:`run`.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _fractions(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not vals or any(not 0 < v <= 1 for v in vals):
        raise argparse.ArgumentTypeError(f"fractions must be in (0, 1], got {text!r}")
    return sorted(set(vals))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=Path, help="dataset folder with rasters/ (snapseg rasterize --dataset)")
    p.add_argument("--mapper", required=True, type=Path, help="mapper run folder (mapper.json + mapper.safetensors)")
    p.add_argument("--out", required=True, type=Path, help="output run folder")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--from-scratch", action="store_true",
                      help="baseline: the same head on a fresh mapper of the same config, trained end to end")
    mode.add_argument("--random-init", action="store_true",
                      help="control: the same head on a FROZEN fresh mapper of the same config (what pretraining adds)")
    p.add_argument("--init-seed", type=int, default=None,
                   help="seed of the fresh mapper weights for --random-init / --from-scratch (default: --seed)")
    p.add_argument("--max-steps", type=int, default=5000, help="optimizer steps")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="wall-time cap on training; stops early keeping the best state so far")
    p.add_argument("--train-fraction", type=float, default=1.0, help="share of the labelled train tiles to use")
    p.add_argument("--sweep", type=_fractions, default=None, metavar="F1,F2,...",
                   help="label-efficiency sweep: train pretrained, random and scratch at each fraction into OUT/<mode>_f<F>/")
    p.add_argument("--batch-size", type=int, default=4, help="tiles per step")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    p.add_argument("--hidden", type=int, default=64, help="channels of the head's two 3x3 convs")
    p.add_argument("--val-every", type=int, default=250, help="steps between validations (lowest val loss kept)")
    p.add_argument("--patience", type=int, default=None,
                   help="stop after this many validations without a lower val loss (default: run all steps)")
    p.add_argument("--class-weighting", action=argparse.BooleanOptionalAction, default=True,
                   help="inverse class-frequency loss weights (official SNAP scheme) from the train labels")
    p.add_argument("--flips", action=argparse.BooleanOptionalAction, default=True, help="random x/y flips")
    p.add_argument("--splits", nargs=3, default=["train", "val", "test"], metavar=("TRAIN", "VAL", "TEST"),
                   help="dataset split names")
    p.add_argument("--seed", type=int, default=0, help="seed of the subset, init, sampling and flips")
    p.add_argument("--accelerator", default="auto", help="Lightning accelerator: auto, cpu, gpu, ...")
    p.add_argument("--devices", type=int, default=1, help="devices (processes) per node; > 1 trains with DDP")
    p.add_argument("--strategy", default="auto", help="Lightning strategy (ddp for --devices > 1)")
    p.add_argument("--workers", type=int, default=0, help="data-loader worker processes")
    p.add_argument("--fallback-checkpoint", action="store_true",
                   help="if OUT/checkpoints/last.ckpt is unreadable, train afresh instead of stopping")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from snapseg.errors import InputError

    from .pipeline import FinetuneOptions, finetune, sweep

    if min(args.max_steps, args.batch_size, args.val_every, 1 if args.patience is None else args.patience) < 1:
        raise InputError(None, "--max-steps, --batch-size, --val-every and --patience must be >= 1")
    if args.devices < 1 or (args.sweep and args.devices > 1):
        raise InputError(None, f"--devices must be >= 1 (and 1 with --sweep), got {args.devices}")
    if args.workers < 0:
        raise InputError(None, f"--workers must be >= 0, got {args.workers}")
    if args.max_minutes is not None and args.max_minutes <= 0:
        raise InputError(None, f"--max-minutes must be positive, got {args.max_minutes}")
    opts = FinetuneOptions(
        mode="scratch" if args.from_scratch else "random" if args.random_init else "pretrained",
        max_steps=args.max_steps, max_minutes=args.max_minutes, init_seed=args.init_seed,
        train_fraction=args.train_fraction, batch_size=args.batch_size, lr=args.lr, hidden=args.hidden,
        class_weighting=args.class_weighting, flips=args.flips, val_every=args.val_every, patience=args.patience,
        seed=args.seed,
        splits=tuple(args.splits), accelerator=args.accelerator, devices=args.devices, strategy=args.strategy,
        workers=args.workers, progress=not args.quiet)
    if args.sweep:
        rows = sweep(args.data, args.mapper, args.out, args.sweep, opts)
        for r in rows:
            mr = "n/a" if r.mean_recall is None else f"{r.mean_recall:.3f}"
            print(f"{r.mode:10s} fraction {r.fraction:<5g} tiles {r.num_train_tiles:4d} mean recall {mr}")
        print(f"sweep written to {args.out}/sweep.json")
        return 0
    report = finetune(args.data, args.mapper, args.out, opts, fallback=args.fallback_checkpoint)
    if not report:  # a DDP rank other than 0
        return 0
    mr = "n/a" if report["mean_recall"] is None else f"{report['mean_recall']:.3f}"
    print(f"{opts.mode}: mean recall {mr} over {report['num_test_tiles']} test tiles; report in {args.out}/report.md")
    return 0
