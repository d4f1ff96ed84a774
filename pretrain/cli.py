"""`snapseg pretrain`: contrastive pretraining of the neural mapper on a dataset folder.

RUN/ holds: pretrain.json (the full config; a resume must match it but for its runtime keys),
mapper.safetensors + mapper.json (the best-validated mapper, or the final one when there is no validation),
last/mapper.* (the final mapper), checkpoints/ (Lightning: best-*.ckpt and last.ckpt, written atomically),
logs/version_N/metrics.csv (one per attempt: a resume starts version N+1), tensorboard/. How a folder is
reused (fresh, resumed, refused) is :mod:`pretrain.run_folder`'s.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from snapseg.infra.errors import InputError
from snapseg.infra.progress import log

MONITOR = "val/loss"  # the smoothest read-out of held-out alignment (recall moves in steps of 1 query)


# PretrainConfig field -> flag, where the flag uses the name every subcommand shares
FLAG_NAMES = {"num_workers": "workers", "val_every_steps": "val_every", "log_every_steps": "log_every"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    from snapseg.infra.settings import add_settings_arguments

    from .config import PRESETS, PretrainConfig

    p.add_argument("--data", required=True, type=Path, help="dataset folder (snapseg format)")
    p.add_argument("--out", required=True, type=Path, help="run folder (created; an existing one is resumed)")
    p.add_argument(
        "--preset",
        default="cpu",
        choices=sorted(PRESETS),
        help="settings every other source overrides: cpu (2 cores, minutes), paper (SNAP's recipe, GPU), tiny (tests)",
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
    r.add_argument("--max-minutes", type=float, default=None, help="stop training after this wall time")
    r.add_argument(
        "--fallback-checkpoint",
        action="store_true",
        help="if checkpoints/last.ckpt is unreadable, resume from the newest readable checkpoint",
    )
    add_settings_arguments(
        p, PretrainConfig, PretrainConfig.preset("cpu"), FLAG_NAMES, exclude=("mapper",), base_name="the cpu preset"
    )


def settings(args: argparse.Namespace):
    """The run's PretrainConfig: --preset < --config (e.g. a run's pretrain.json) < flags < --set."""
    from dataclasses import replace

    from snapseg.infra import settings as settings_io

    from .config import PretrainConfig

    cfg = settings_io.resolve(PretrainConfig, args, PretrainConfig.preset(args.preset))
    if args.modalities:
        mods = [m.strip() for m in args.modalities.split(",") if m.strip()]
        try:
            cfg = replace(cfg, mapper=replace(cfg.mapper, modalities=mods))
        except ValueError as e:
            raise InputError("--modalities", str(e)) from None
    if cfg.max_steps < 1:
        raise InputError("--max-steps", "must be >= 1")
    return cfg


def train(
    data: Path,
    out: Path,
    config,
    devices: int = 1,
    strategy: str = "auto",
    accelerator: str = "auto",
    num_nodes: int = 1,
    callbacks: list | None = None,
    progress: bool = True,
    max_minutes: float | None = None,
    fallback: bool = False,
):
    """Fit (or resume) a run; returns the Trainer. Lightning is imported here, not at CLI start-up.
    ``fallback``: resume from the newest readable checkpoint when last.ckpt is unreadable."""
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    from snapseg.infra.atomic import write_text
    from snapseg.infra.checkpoints import AtomicCheckpointIO, LastCheckpoint, quiet_lightning_logs
    from snapseg.infra.runlock import is_launching_rank

    from .callbacks import ExportMapper, ShareErrors
    from .datamodule import MapDataModule
    from .module import PretrainModule
    from .run_folder import discard_if_not_started, plan_resume, prepare

    quiet_lightning_logs()
    out = Path(out)
    created = not out.exists()
    if not (Path(data) / "dataset.json").is_file():
        raise InputError(data, "not a dataset folder (no dataset.json)")
    plan = plan_resume(out, config, fallback)
    dm = MapDataModule(data, config)
    has_val = dm.has_val  # the dataset is checked before the folder is touched
    L.seed_everything(config.seed, workers=True, verbose=False)
    # built before the folder is touched: bad backbone weights stop the run with nothing written
    model = PretrainModule(config, time_budget_s=None if max_minutes is None else max_minutes * 60)
    share = ShareErrors(out / ".rank-errors")
    if is_launching_rank():  # DDP ranks re-run this function: only the launcher changes the folder
        prepare(out, plan)
        shutil.rmtree(share.folder, ignore_errors=True)
        for note in plan.notes:
            log.info(f"note: {note}")
    if strategy == "ddp":
        from lightning.pytorch.strategies import DDPStrategy

        strategy = DDPStrategy(find_unused_parameters=True)
    ckpt = ModelCheckpoint(
        dirpath=out / "checkpoints",
        filename="best-{step}",
        monitor=MONITOR if has_val else None,
        mode="min",
        save_top_k=1,
        save_last=True,
        every_n_train_steps=None if has_val else config.val_every_steps,
        enable_version_counter=False,
    )  # last.ckpt is rewritten, never last-v1.ckpt
    from snapseg.infra.progress import trainer_progress

    show_bar, lines = trainer_progress(progress)
    trainer = L.Trainer(
        default_root_dir=out,
        max_steps=config.max_steps,
        max_time=None if max_minutes is None else {"seconds": max(1, round(max_minutes * 60))},
        accelerator=accelerator,
        devices=devices,
        num_nodes=num_nodes,
        strategy=strategy,
        precision=config.precision,
        gradient_clip_val=config.grad_clip,
        logger=[
            CSVLogger(out, name="logs", flush_logs_every_n_steps=config.log_every_steps),  # a kill loses little
            TensorBoardLogger(out, name="tensorboard", version=""),
        ],
        callbacks=[
            ckpt,
            ExportMapper(out, MONITOR if has_val else None),
            share,
            LastCheckpoint(out / "checkpoints" / "last.ckpt"),
            *lines,
            *(callbacks or []),
        ],
        val_check_interval=config.val_every_steps if has_val else None,
        check_val_every_n_epoch=None,
        limit_val_batches=None if has_val else 0,
        num_sanity_val_steps=0,
        log_every_n_steps=config.log_every_steps,
        enable_progress_bar=show_bar,
        enable_model_summary=False,
        plugins=[AtomicCheckpointIO()],
    )
    if trainer.is_global_zero:
        write_text(out / "pretrain.json", config.to_json())
    try:
        trainer.fit(model, datamodule=dm, ckpt_path=plan.checkpoint)
    except BaseException:
        shared = share.recorded()  # DDP: the failing rank's own line, not this rank's broken collective
        if is_launching_rank():
            shutil.rmtree(share.folder, ignore_errors=True)
            discard_if_not_started(out, created)
        if shared is not None:
            raise shared from None
        raise
    return trainer


def run(args: argparse.Namespace) -> int:
    config = settings(args)
    if args.max_minutes is not None and args.max_minutes <= 0:
        raise InputError(None, "--max-minutes must be positive")
    train(
        args.data,
        args.out,
        config,
        devices=args.devices,
        strategy=args.strategy,
        accelerator=args.accelerator,
        num_nodes=args.num_nodes,
        max_minutes=args.max_minutes,
        fallback=args.fallback_checkpoint,
    )
    print(f"mapper written to {args.out / 'mapper.json'}")
    return 0
