"""`snapseg pretrain`: contrastive pretraining of the neural mapper on a dataset folder.

The run folder and how it is reused (fresh, resumed, refused) are :mod:`pretrain.train`'s; this module holds
the flags and imports the stage (Lightning) only in :func:`run`.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from snapseg.infra import settings as settings_io
from snapseg.infra.errors import InputError
from snapseg.infra.settings import add_preset_argument, add_settings_arguments

from .config import PRESETS, PretrainConfig

# PretrainConfig field -> flag, where the flag uses the name every subcommand shares
FLAG_NAMES = {"num_workers": "workers", "val_every_steps": "val_every", "log_every_steps": "log_every"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=Path, help="dataset folder (snapseg format)")
    p.add_argument("--out", required=True, type=Path, help="run folder (created; an existing one is resumed)")
    add_preset_argument(
        p,
        PRESETS,
        "settings every other source overrides: cpu (2 cores, 5 minutes), paper (SNAP's recipe, GPU), tiny (tests)",
    )
    p.add_argument(
        "--modalities",
        default=None,
        help="map modalities, comma-separated subset of streetview,aerial (= --set mapper.modalities=[...])",
    )
    r = p.add_argument_group("run (not part of the settings; may change on resume)")
    r.add_argument("--devices", type=int, default=1, help="devices (processes) per node")
    r.add_argument("--num-nodes", type=int, default=1, help="nodes (multi-node through Lightning's launcher)")
    r.add_argument("--strategy", default="auto", help="Lightning strategy, e.g. ddp")
    r.add_argument("--accelerator", default="auto", help="Lightning accelerator: auto, cpu, gpu")
    r.add_argument(
        "--fallback-checkpoint",
        action="store_true",
        help="if checkpoints/last.ckpt is unreadable, resume from the newest readable checkpoint",
    )
    add_settings_arguments(
        p,
        PretrainConfig,
        PretrainConfig.preset("cpu"),
        FLAG_NAMES,
        exclude=("mapper", "preset_name"),
        base_name="the cpu preset",
    )


def settings(args: argparse.Namespace):
    """The run's PretrainConfig: --preset < --config (e.g. a run's pretrain.json) < flags < --set."""
    cfg = settings_io.resolve(PretrainConfig, args, settings_io.preset_base(PretrainConfig, args))
    if args.modalities:
        mods = [m.strip() for m in args.modalities.split(",") if m.strip()]
        try:
            cfg = replace(cfg, mapper=replace(cfg.mapper, modalities=mods))
        except ValueError as e:
            raise InputError("--modalities", str(e)) from None
    if cfg.max_steps < 1:
        raise InputError("--max-steps", "must be >= 1")
    if cfg.max_minutes is not None and cfg.max_minutes <= 0:
        raise InputError("--max-minutes", "must be positive")
    return cfg


def run(args: argparse.Namespace) -> int:
    from .train import train  # the stage (Lightning) only when it runs

    config = settings(args)
    result = train(
        args.data,
        args.out,
        config,
        devices=args.devices,
        strategy=args.strategy,
        accelerator=args.accelerator,
        num_nodes=args.num_nodes,
        fallback=args.fallback_checkpoint,
    )
    print(f"mapper written to {result.run.mapper}")
    return 0
