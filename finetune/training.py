"""Training the head: the inputs checked and the train tiles chosen (:class:`TrainingPlan`), the mapper a run
starts from, the datasets (frozen neural maps cached, or raw tiles in scratch mode), the Lightning module and
data, and the run lifecycle's fine-tuning parts (:class:`FinetuneLifecycle`: resumable identity, Trainer).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import EarlyStopping
from lightning.pytorch.strategies import DDPStrategy

from snapseg.data.dataset import DatasetReader
from snapseg.data.outputs import FinetuneRun, PretrainRun
from snapseg.data.rasters import load_raster
from snapseg.infra.atomic import read_json
from snapseg.infra.checkpoints import LastCheckpoint
from snapseg.infra.digests import file_digest
from snapseg.infra.errors import InputError
from snapseg.infra.run_lifecycle import RunLifecycle
from snapseg.model import NeuralMapper

from .callbacks import KeepBest
from .config import RUNTIME_OPTIONS, FinetuneConfig
from .datamodule import CachedTileDataset, RawTileDataset, SemanticDataModule, dataset_frequencies, select_fraction
from .features import ViewChoice, extract_split, labelled_tiles, tile_key
from .head import ClassWeights, HeadConfig, SemanticHead
from .module import SemanticModule


def check_mapper_run(path: Path) -> Path:
    """The mapper.json of a run folder (or the file itself); InputError naming the missing file."""
    path = Path(path)
    cfg = PretrainRun(path).mapper if path.is_dir() or not path.suffix else path
    if not cfg.is_file():
        raise InputError(cfg, "mapper config does not exist (pass a run folder written by `snapseg pretrain`)")
    weights = PretrainRun(cfg.parent).mapper_weights
    if not weights.is_file():
        raise InputError(weights, "mapper weights file does not exist")
    return cfg


def init_seed(cfg: Path, opts: FinetuneConfig) -> int:
    """The seed of a fresh mapper: ``init_seed``, else the pretraining run's seed in imagenet mode (the mapper
    exactly as pretraining started), else ``seed``."""
    if opts.init_seed is not None:
        return opts.init_seed
    settings = PretrainRun(cfg.parent).settings
    if opts.mode == "imagenet" and settings.is_file():
        return int(read_json(settings).get("seed", opts.seed))
    return opts.seed


def load_mapper(cfg: Path, mode: str, seed: int):
    """The mapper a run starts from: the pretrained one, or a fresh one of its config drawn from ``seed``, with
    (imagenet, scratch) or without (random) the configured backbone weights."""
    mapper = NeuralMapper.load(cfg)
    if mode == "pretrained":
        return mapper
    if mode == "imagenet" and not mapper.config.has_backbone_weights:
        raise InputError(cfg, "the mapper's backbones start from no weights (backbone_weights none): use --random-init")
    return NeuralMapper.fresh(mapper.config, seed, backbone_weights=mode != "random")


@dataclass
class TrainingPlan:
    """What one run trains, validates and tests on, settled (and checked) before anything is written."""

    reader: DatasetReader
    cfg: Path  # the mapper run's mapper.json
    items: dict[str, list[tuple[str, str]]]  # the labelled (segment, tile) pairs of each split name
    train_items: list[tuple[str, str]]  # the chosen share of the train split's
    chosen: set[str]  # their tile keys


def check_inputs(
    data: Path, mapper_run: Path, opts: FinetuneConfig
) -> tuple[DatasetReader, Path, dict[str, list[tuple[str, str]]]]:
    """(reader, mapper.json, labelled tiles of each split): every train/val/test raster is read once, and the
    train and test splits must have tiles, so that bad input stops the run before it writes anything."""
    reader = DatasetReader(data)
    cfg = check_mapper_run(mapper_run)
    train_split, _, test_split = opts.splits
    items = {s: labelled_tiles(reader, s) for s in opts.splits}
    for seg_id, tile_id in (i for v in items.values() for i in v):  # every raster checked before any output
        load_raster(reader.raster_path(seg_id, tile_id), reader.segment(seg_id).tile(tile_id).tile)
    if not items[train_split]:
        raise InputError(reader.root / "dataset.json", f"split {train_split!r} has no tiles to train on")
    if not items[test_split]:
        raise InputError(reader.root / "dataset.json", f"split {test_split!r} has no tiles to test on")
    return reader, cfg, items


def select_train_tiles(
    items: dict[str, list[tuple[str, str]]], opts: FinetuneConfig
) -> tuple[list[tuple[str, str]], set[str]]:
    """The train tiles used (``opts.train_fraction`` of the train split, :func:`select_fraction`) and their keys."""
    train = items[opts.splits[0]]
    chosen = set(select_fraction([tile_key(*i) for i in train], opts.train_fraction, opts.seed))
    return [i for i in train if tile_key(*i) in chosen], chosen


def plan_training(data: Path, mapper_run: Path, opts: FinetuneConfig) -> TrainingPlan:
    """Checked inputs and the train selection of one run."""
    reader, cfg, items = check_inputs(data, mapper_run, opts)
    train_items, chosen = select_train_tiles(items, opts)
    return TrainingPlan(reader, cfg, items, train_items, chosen)


def datasets(
    plan: TrainingPlan, mapper, views: ViewChoice, opts: FinetuneConfig, features_dir: Path
) -> tuple[CachedTileDataset | RawTileDataset, CachedTileDataset | RawTileDataset]:
    """Train and val datasets: raw tiles for the mapper in scratch mode; else the mapper is frozen and its
    neural maps are cached in ``features_dir`` (reused when already there)."""
    train_split, val_split, _ = opts.splits
    if opts.mode == "scratch":
        return (
            RawTileDataset(plan.reader, plan.train_items, views),
            RawTileDataset(plan.reader, plan.items[val_split], views),
        )
    mapper.requires_grad_(False)
    mapper.eval()
    train_set = CachedTileDataset.from_files(
        extract_split(plan.reader, mapper, train_split, features_dir, opts.progress, plan.train_items, views)
    )
    val_set = CachedTileDataset.from_files(
        extract_split(plan.reader, mapper, val_split, features_dir, opts.progress, views=views)
    )
    return train_set, val_set


def semantic_module(mapper, train_set, opts: FinetuneConfig) -> SemanticModule:
    """The loss weights (from the train labels' frequencies, or uniform) and a fresh head (seeded by
    ``opts.seed``) in a :class:`SemanticModule`, which also trains the mapper in scratch mode."""
    weights = ClassWeights.from_frequencies(*dataset_frequencies(train_set), scheme=opts.class_weights)
    torch.manual_seed(opts.seed)
    head = SemanticHead(HeadConfig(in_dim=mapper.config.feature_dim, hidden=opts.hidden))
    return SemanticModule(head, weights, opts.lr, mapper if opts.mode == "scratch" else None, opts.flips, opts.seed)


def data_module(plan: TrainingPlan, train_set, val_set, opts: FinetuneConfig) -> SemanticDataModule:
    """The train/val loaders (one tile per device and step when the train tiles differ in size: they do not
    stack)."""
    shapes = {plan.reader.segment(s).tile(t).tile.shape for s, t in plan.train_items}
    batch_size = opts.batch_size if len(shapes) == 1 else opts.devices
    return SemanticDataModule(
        train_set,
        val_set if len(val_set) else None,
        batch_size,
        opts.max_steps,
        opts.seed,
        opts.workers,
        epoch_steps=opts.val_every,
        ranks=opts.devices,
    )


def identity(plan: TrainingPlan, opts: FinetuneConfig, init_digest: str) -> dict:
    """What a checkpoint must match to be resumed (:attr:`FinetuneRun.resume_identity`)."""
    val_items = plan.items[opts.splits[1]]
    return {
        "options": {k: v for k, v in opts.to_dict().items() if k not in RUNTIME_OPTIONS},
        "mapper_digest": init_digest,
        "train_tiles": sorted(plan.chosen),
        "rasters": {tile_key(*i): file_digest(plan.reader.raster_path(*i)) for i in plan.train_items + val_items},
    }


class FinetuneLifecycle(RunLifecycle):
    """A fine-tuning run (:class:`FinetuneRun`): last.ckpt is resumed only with the same identity
    (:func:`identity`: the options but :data:`RUNTIME_OPTIONS`, the mapper's and rasters' digests), else the run
    trains afresh; notes go to stdout. Set ``identity`` before :meth:`plan`."""

    refuse_other_settings = False
    other_settings = "of other options, mapper or rasters"
    other_checkpoints = False  # last.ckpt only
    afresh = "train"
    note_leftovers = False

    def __init__(self, run: FinetuneRun, fallback: bool = False):
        super().__init__(run, {}, fallback)

    def note(self, text: str) -> None:
        print(f"note: {text}", flush=True)


def trainer(lifecycle: FinetuneLifecycle, opts: FinetuneConfig, keep: KeepBest, has_val: bool) -> L.Trainer:
    """One epoch per validation interval, checkpointed at its end into last.ckpt (atomically); curves in
    ``logs/version_<attempt>/metrics.csv`` and ``tensorboard/``; early stopping with ``opts.patience``."""
    callbacks: list = [keep, LastCheckpoint(lifecycle.folder.last_checkpoint, at_epoch_end=True)]
    if opts.patience is not None and has_val:
        callbacks.append(EarlyStopping("val/loss", patience=opts.patience, mode="min", check_finite=True))
    strategy = opts.strategy
    if opts.devices > 1 and strategy in ("auto", "ddp"):
        strategy = DDPStrategy(find_unused_parameters=False)
    return lifecycle.trainer(
        max_steps=opts.max_steps,
        log_every=max(1, min(50, opts.val_every, opts.max_steps)),
        progress=opts.progress,
        callbacks=callbacks,
        max_epochs=-1,
        max_time=timedelta(minutes=opts.max_minutes) if opts.max_minutes else None,
        accelerator=opts.accelerator,
        devices=opts.devices,
        strategy=strategy,
        use_distributed_sampler=False,
        enable_checkpointing=False,
        limit_val_batches=1.0 if has_val else 0,
        reload_dataloaders_every_n_epochs=1,
        check_val_every_n_epoch=1,
    )


def fit(
    lifecycle: FinetuneLifecycle,
    module: SemanticModule,
    dm: SemanticDataModule,
    keep: KeepBest,
    has_val: bool,
    opts: FinetuneConfig,
) -> L.Trainer:
    """Train, resuming last.ckpt when it has the lifecycle's identity; returns the trainer. A failure before
    the first checkpoint leaves no partial output."""
    plan = lifecycle.plan()
    lifecycle.prepare(plan)
    return lifecycle.fit(trainer(lifecycle, opts, keep, has_val), module, dm, plan)
