"""Pretraining one run folder: the stage's parts of the run lifecycle (:mod:`snapseg.infra.run_lifecycle`).

RUN/ (:class:`snapseg.data.outputs.PretrainRun`) holds: pretrain.json (the full config; a resume must match it
but for its runtime keys), mapper.safetensors + mapper.json (the best-validated mapper, or the final one when
there is no validation), last/mapper.* (the final mapper), checkpoints/ (best-*.ckpt and last.ckpt, written
atomically), logs/version_N/metrics.csv (one per attempt: a resume starts version N+1), tensorboard/.

A folder counts as started only once it holds a readable checkpoint: an attempt that failed before its first
one leaves only by-products, which the next run removes whatever config they had. A started folder resumes
from ``checkpoints/last.ckpt`` if its model and objective config equal the new one (:data:`RUNTIME_KEYS` may
change).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.strategies import DDPStrategy

from snapseg.data.outputs import PretrainRun
from snapseg.infra.checkpoints import LastCheckpoint
from snapseg.infra.errors import InputError
from snapseg.infra.progress import log
from snapseg.infra.run_lifecycle import Resume, RunLifecycle
from snapseg.infra.runlock import is_launching_rank
from snapseg.model.frozen_cache import FrozenPrefixCache

from .callbacks import ExportMapper, ShareErrors
from .config import PretrainConfig
from .datamodule import MapDataModule
from .module import PretrainModule

MONITOR = "val/loss"  # the smoothest read-out of held-out alignment (recall moves in steps of 1 query)
# settings that shape how long and how observably a run trains, not what it learns per step
RUNTIME_KEYS = frozenset(
    {"max_steps", "max_minutes", "num_workers", "val_every_steps", "log_every_steps", "preset_name", "frozen_cache"}
)


@dataclass
class PretrainResult:
    """What :func:`train` wrote (``run``), the optimizer steps it reached and the values the Trainer logged last;
    ``trainer`` is the fitted Trainer itself (its module and callbacks, for tests and benches)."""

    run: PretrainRun
    steps: int
    metrics: dict[str, float]  # the last logged scalars: val/loss, val/loss_chance, val/point_rank, train/loss, ...
    trainer: L.Trainer | None = field(default=None, repr=False, compare=False)

    @property
    def root(self) -> Path:
        return self.run.root


def last_metrics(trainer: L.Trainer) -> dict[str, float]:
    """The scalar values ``trainer`` logged last (its callback metrics)."""
    return {k: float(v) for k, v in trainer.callback_metrics.items() if getattr(v, "numel", lambda: 1)() == 1}


class PretrainLifecycle(RunLifecycle):
    """A pretraining run: resumable with the same config but for :data:`RUNTIME_KEYS`, any other config
    refused; best-* checkpoints are the fallback candidates; a DDP rank's project error reaches the user."""

    runtime_keys = RUNTIME_KEYS

    def __init__(self, run: PretrainRun, config: PretrainConfig, fallback: bool = False):
        super().__init__(run, json.loads(config.to_json()), fallback)
        self.share = ShareErrors(run.root / ".rank-errors")

    def prepare(self, plan: Resume) -> None:
        super().prepare(plan)
        if is_launching_rank():
            shutil.rmtree(self.share.folder, ignore_errors=True)

    def on_failure(self) -> BaseException | None:
        shared = self.share.recorded()  # DDP: the failing rank's own line, not this rank's broken collective
        if is_launching_rank():
            shutil.rmtree(self.share.folder, ignore_errors=True)
        return shared


def _trainer(
    lifecycle: PretrainLifecycle,
    config: PretrainConfig,
    has_val: bool,
    run_options: dict,
    callbacks: list,
    progress: bool,
    max_minutes: float | None,
) -> L.Trainer:
    """Validation every ``val_every_steps`` (or checkpoints at that interval without a val split), the best
    checkpoint and mapper kept by :data:`MONITOR`, last.ckpt at the end."""
    run: PretrainRun = lifecycle.folder
    monitor = MONITOR if has_val else None
    ckpt = ModelCheckpoint(
        dirpath=run.checkpoints,
        filename="best-{step}",
        monitor=monitor,
        mode="min",
        save_top_k=1,
        save_last=True,
        every_n_train_steps=None if has_val else config.val_every_steps,
        enable_version_counter=False,
    )  # last.ckpt is rewritten, never last-v1.ckpt
    strategy = run_options["strategy"]
    return lifecycle.trainer(
        max_steps=config.max_steps,
        log_every=config.log_every_steps,
        progress=progress,
        callbacks=[ckpt, ExportMapper(run.root, monitor), lifecycle.share, LastCheckpoint(run.last_checkpoint)],
        extra_callbacks=callbacks,
        max_time=None if max_minutes is None else {"seconds": max(1, round(max_minutes * 60))},
        accelerator=run_options["accelerator"],
        devices=run_options["devices"],
        num_nodes=run_options["num_nodes"],
        strategy=DDPStrategy(find_unused_parameters=True) if strategy == "ddp" else strategy,
        precision=config.precision,
        gradient_clip_val=config.grad_clip,
        val_check_interval=config.val_every_steps if has_val else None,
        check_val_every_n_epoch=None,
        limit_val_batches=None if has_val else 0,
    )


def train(
    data: Path,
    out: Path,
    config: PretrainConfig,
    devices: int = 1,
    strategy: str = "auto",
    accelerator: str = "auto",
    num_nodes: int = 1,
    callbacks: list | None = None,
    progress: bool = True,
    max_minutes: float | None = None,
    fallback: bool = False,
) -> PretrainResult:
    """Fit (or resume) the run folder ``out``; returns it with its steps, last metrics and Trainer. ``fallback``:
    resume from the newest readable checkpoint when last.ckpt is unreadable. Bad input (not a dataset, a refused resume, bad backbone
    weights) stops the run before the folder is touched. ``max_minutes``: overrides ``config.max_minutes``."""
    max_minutes = config.max_minutes if max_minutes is None else max_minutes
    run = PretrainRun(Path(out))
    lifecycle = PretrainLifecycle(run, config, fallback)
    if not (Path(data) / "dataset.json").is_file():
        raise InputError(data, "not a dataset folder (no dataset.json)")
    plan = lifecycle.plan()
    dm = MapDataModule(data, config)
    has_val = dm.has_val  # the dataset is checked before the folder is touched
    if not has_val and is_launching_rank():  # a small capture's layout may have no val split (docs/import.md)
        log.info(
            f"note: no query of a 'val'-split segment in {data}: no validation loss; checkpoints every "
            f"{config.val_every_steps} steps and the final mapper is kept"
        )
    L.seed_everything(config.seed, workers=True, verbose=False)
    # built before the folder is touched: bad backbone weights stop the run with nothing written
    model = PretrainModule(config, time_budget_s=None if max_minutes is None else max_minutes * 60)
    model.mapper.use_frozen_cache(FrozenPrefixCache(config.frozen_cache or run.frozen_cache))
    lifecycle.prepare(plan)  # DDP ranks re-run this function: only the launcher changes the folder
    run_options = dict(strategy=strategy, accelerator=accelerator, devices=devices, num_nodes=num_nodes)
    trainer = _trainer(lifecycle, config, has_val, run_options, callbacks or [], progress, max_minutes)
    fitted = lifecycle.fit(trainer, model, dm, plan)
    return PretrainResult(run, int(fitted.global_step), last_metrics(fitted), fitted)
