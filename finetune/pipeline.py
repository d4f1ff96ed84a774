"""Fine-tuning end to end: check inputs, cache frozen maps, train the head, predict, score, write outputs.

:func:`finetune` writes one run folder (layout in docs/finetune.md); :func:`sweep` runs it for pretrained
and from-scratch models at several train fractions and tabulates recall against labelled tiles.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from snapseg.atomic import atomic_dir, save_npz, write_json
from snapseg.classes import NO_SURFACE
from snapseg.dataset import DatasetReader
from snapseg.errors import InputError

from .features import (ViewChoice, extract_split, file_digest, labelled_tiles, load_raster, module_digest,
                       tile_key)
from .head import ClassWeights, HeadConfig, SemanticHead
from .metrics import AGGREGATION, SemanticMetrics
from .module import (CachedTileDataset, KeepBest, RawTileDataset, SemanticDataModule, SemanticModule,
                     dataset_frequencies, select_fraction)


MODES = ("pretrained", "random", "scratch")
REPORT_FORMAT = "snapseg.finetune.report"
HEAD_FORMAT = "snapseg.finetune.head"


@dataclass
class FinetuneOptions:
    """Training and evaluation settings (defaults are the CLI's)."""

    # "pretrained": the run's mapper, frozen, + head; "random": a freshly initialised mapper of the run's config,
    # frozen, + head (the control for pretraining); "scratch": a fresh mapper + head trained end to end
    mode: str = "pretrained"
    max_steps: int = 5000  # optimizer steps
    max_minutes: float | None = None  # wall-time cap on training (feature caching and prediction excluded)
    train_fraction: float = 1.0  # share of the labelled train tiles used (deterministic subset)
    batch_size: int = 4  # tiles per step
    lr: float = 1e-3  # Adam learning rate (head, and mapper in scratch mode)
    hidden: int = 64  # channels of the head's 3x3 convs
    class_weighting: bool = True  # official inverse-frequency weights from the train labels
    flips: bool = True  # random x/y flips of maps and labels at train time
    val_every: int = 250  # steps between validations (best val loss is kept)
    patience: int | None = None  # stop after this many validations without a lower val loss (None: never)
    seed: int = 0  # subset choice, initialisation, sampling, flips
    init_seed: int | None = None  # seed of the fresh mapper weights in random and scratch modes (None: seed)
    splits: tuple[str, str, str] = ("train", "val", "test")  # train / val / test split names
    accelerator: str = "auto"  # Lightning accelerator ("auto": a GPU when there is one)
    devices: int = 1  # devices (processes) per node; > 1 trains with DDP, each rank drawing its own batches
    strategy: str = "auto"  # Lightning strategy ("ddp" is chosen for devices > 1)
    workers: int = 0  # DataLoader worker processes for the train/val tiles
    progress: bool = True  # tqdm / Lightning progress bars

    def to_json(self) -> dict:
        d = asdict(self)
        d["splits"] = list(self.splits)
        return d


def check_mapper_run(path: Path) -> Path:
    """The mapper.json of a run folder (or the file itself); InputError naming the missing file."""
    path = Path(path)
    cfg = path / "mapper.json" if path.is_dir() or not path.suffix else path
    if not cfg.is_file():
        raise InputError(cfg, "mapper config does not exist (pass a run folder written by `snapseg pretrain`)")
    if not (cfg.parent / "mapper.safetensors").is_file():
        raise InputError(cfg.parent / "mapper.safetensors", "mapper weights file does not exist")
    return cfg


def _load_mapper(cfg: Path, fresh: bool, seed: int):
    from snapseg.model import NeuralMapper

    mapper = NeuralMapper.load(cfg)
    return NeuralMapper.fresh(mapper.config, seed) if fresh else mapper


# --------------------------------------------------------------------------------------------
# prediction and scoring
# --------------------------------------------------------------------------------------------
@torch.no_grad()
def predict_tile(head: SemanticHead, features: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Neural map (C, R, W) + validity (R, W) -> surface (R, W) uint8 (argmax, 255 where the map is invalid)
    and objects (R, W, 5) bool (sigmoid > 0.5, False where invalid)."""
    dev = next(head.parameters()).device
    f = torch.from_numpy(features.astype(np.float32))[None].to(dev)
    v = torch.from_numpy(valid)[None].to(dev)
    s_logits, o_logits = head(f, v)
    v = v[0].cpu()
    surface = s_logits[0].argmax(0).cpu().to(torch.uint8)
    surface[~v] = NO_SURFACE
    objects = (torch.sigmoid(o_logits[0]) > 0.5).cpu().permute(1, 2, 0) & v[..., None]
    return surface.numpy(), objects.numpy()


def write_predictions(head: SemanticHead, test: CachedTileDataset, out_dir: Path) -> SemanticMetrics:
    """One NPZ per test tile (``<key>.npz``) in a folder swapped in atomically; returns the metrics
    accumulated from exactly the arrays written."""
    metrics = SemanticMetrics()
    was_training = head.training
    head.eval()
    with atomic_dir(out_dir) as tmp:
        for t in test.tiles:
            surface, objects = predict_tile(head, t.features, t.valid)
            valid, valid_objects = t.scored()
            arrays = dict(surface=surface, objects=objects, gt_surface=t.surface, gt_objects=t.objects,
                          valid=valid, valid_objects=valid_objects, map_valid=t.valid, observed=t.observed,
                          tile=t.tile.to_array(), segment=np.array(t.segment), tile_id=np.array(t.tile_id))
            save_npz(tmp / f"{t.key}.npz", **arrays)
            metrics.update(surface, t.surface, valid, objects, t.objects, valid_objects)
    head.train(was_training)
    return metrics


def metrics_from_predictions(pred_dir: Path) -> tuple[SemanticMetrics, int]:
    """Re-accumulate the metrics from a predictions folder alone -> (metrics, number of tiles)."""
    files = sorted(Path(pred_dir).glob("*.npz"))
    if not files:
        raise InputError(pred_dir, "no prediction files (*.npz) here")
    metrics = SemanticMetrics()
    for p in files:
        try:
            with np.load(p, allow_pickle=False) as z:
                metrics.update(z["surface"], z["gt_surface"], z["valid"], z["objects"], z["gt_objects"], z["valid_objects"])
        except (OSError, ValueError, KeyError) as e:
            raise InputError(p, f"not a readable prediction file: {e}") from None
    return metrics, len(files)


def build_report(metrics: SemanticMetrics, **info) -> dict:
    """The report.json document: info fields + the metric summary (all 10 classes)."""
    return {"format": REPORT_FORMAT, "version": 1, "aggregation": AGGREGATION, **info, **metrics.compute()}


# --------------------------------------------------------------------------------------------
# one run
# --------------------------------------------------------------------------------------------
def _trainer(opts: FinetuneOptions, keep: KeepBest, has_val: bool, ckpt_dir: Path):
    """One epoch per validation interval, checkpointed at its end into ``ckpt_dir/last.ckpt`` (atomically);
    curves in ``OUT/logs/version_<attempt>/metrics.csv`` and ``OUT/tensorboard/``."""
    from datetime import timedelta

    import lightning as L
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    from snapseg.checkpoints import AtomicCheckpointIO, LastCheckpoint, quiet_lightning_logs

    quiet_lightning_logs()
    max_time = timedelta(minutes=opts.max_minutes) if opts.max_minutes else None
    callbacks: list = [keep, LastCheckpoint(ckpt_dir / "last.ckpt", at_epoch_end=True)]
    if opts.patience is not None and has_val:
        from lightning.pytorch.callbacks import EarlyStopping

        callbacks.append(EarlyStopping("val/loss", patience=opts.patience, mode="min", check_finite=True))
    out = ckpt_dir.parent
    log_every = max(1, min(50, opts.val_every))
    strategy = opts.strategy
    if opts.devices > 1 and strategy in ("auto", "ddp"):
        from lightning.pytorch.strategies import DDPStrategy

        strategy = DDPStrategy(find_unused_parameters=False)
    return L.Trainer(max_steps=opts.max_steps, max_epochs=-1, max_time=max_time, accelerator=opts.accelerator,
                     devices=opts.devices, strategy=strategy, use_distributed_sampler=False,
                     logger=[CSVLogger(out, name="logs", flush_logs_every_n_steps=log_every),  # a resume: version_1
                             TensorBoardLogger(out, name="tensorboard", version="")],
                     log_every_n_steps=log_every, default_root_dir=out, enable_checkpointing=False,
                     plugins=[AtomicCheckpointIO()], enable_progress_bar=opts.progress, enable_model_summary=False,
                     num_sanity_val_steps=0, callbacks=callbacks, limit_val_batches=1.0 if has_val else 0,
                     reload_dataloaders_every_n_epochs=1, check_val_every_n_epoch=1)


# options that change how long or where a run trains, not what one step does: they may differ on resume
RUNTIME_OPTIONS = ("max_steps", "max_minutes", "val_every", "patience", "workers", "accelerator", "devices",
                   "strategy", "progress")


def resume_point(ckpt_dir: Path, identity: dict, fallback: bool = False) -> Path | None:
    """``ckpt_dir/last.ckpt`` if it belongs to a run with this ``identity`` (``ckpt_dir/run.json``: the
    options but the runtime ones, the mapper's digest and the train/val rasters' digests), else None after
    clearing ``ckpt_dir`` (a note is printed if a checkpoint is dropped). An unreadable last.ckpt is an
    InputError naming it, unless ``fallback`` (then: train afresh)."""
    import shutil

    from snapseg.checkpoints import read_checkpoint

    last = ckpt_dir / "last.ckpt"
    resume = None
    if last.is_file():
        try:
            same = json.loads((ckpt_dir / "run.json").read_text()) == identity
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            same = False
        if not same:
            print(f"note: {last} is of other options, mapper or rasters: training afresh", flush=True)
        else:
            try:
                read_checkpoint(last)
                resume = last
            except InputError as e:
                if not fallback:
                    raise InputError(last, f"{e.problem}; rerun with --fallback-checkpoint to train afresh") from None
                print(f"note: {last} is unreadable: training afresh", flush=True)
    if resume is None:
        for old in (ckpt_dir, ckpt_dir.parent / "logs", ckpt_dir.parent / "tensorboard"):
            shutil.rmtree(old, ignore_errors=True)
        write_json(ckpt_dir / "run.json", identity)
    return resume


def _discard_if_not_started(out: Path, created: bool) -> None:
    """After a failed training: without a checkpoint to resume, remove the checkpoint folder (and ``out``
    itself if this run created it and nothing else is there), so a failure leaves no partial output."""
    import shutil

    if not (out / "checkpoints" / "last.ckpt").is_file():
        for name in ("checkpoints", "logs", "tensorboard"):
            shutil.rmtree(out / name, ignore_errors=True)
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()


def finetune(data: Path, mapper_run: Path, out: Path, opts: FinetuneOptions,
             features_dir: Path | None = None, fallback: bool = False) -> dict:
    """Train and evaluate one head; write the run folder ``out``; return the report dict.

    ``features_dir``: where cached frozen neural maps live (default ``out/features``; a sweep shares one).
    Inputs are checked before anything is written. A run killed during training resumes from
    ``out/checkpoints/last.ckpt`` (the last validation) when rerun with the same options (:func:`resume_point`;
    ``fallback``: train afresh if that checkpoint is unreadable).
    """
    from safetensors.torch import save_file

    from snapseg.atomic import atomic_path

    if opts.mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {opts.mode!r}")
    if not 0 < opts.train_fraction <= 1:
        raise InputError(None, f"--train-fraction must be in (0, 1], got {opts.train_fraction}")
    out = Path(out)
    created = not out.exists()
    features_dir = Path(features_dir) if features_dir is not None else out / "features"
    reader = DatasetReader(data)
    cfg = check_mapper_run(mapper_run)
    train_split, val_split, test_split = opts.splits
    items = {s: labelled_tiles(reader, s) for s in opts.splits}
    for seg_id, tile_id in (i for v in items.values() for i in v):  # every raster checked before any output
        load_raster(reader.raster_path(seg_id, tile_id), reader.segment(seg_id).tile(tile_id).tile)
    if not items[train_split]:
        raise InputError(reader.root / "dataset.json", f"split {train_split!r} has no tiles to train on")
    if not items[test_split]:
        raise InputError(reader.root / "dataset.json", f"split {test_split!r} has no tiles to test on")
    chosen = set(select_fraction([tile_key(*i) for i in items[train_split]], opts.train_fraction, opts.seed))
    train_items = [i for i in items[train_split] if tile_key(*i) in chosen]

    scratch = opts.mode == "scratch"
    init_seed = opts.seed if opts.init_seed is None else opts.init_seed
    mapper = _load_mapper(cfg, fresh=opts.mode != "pretrained", seed=init_seed)
    init_digest = module_digest(mapper)  # the weights training starts from (and, frozen, must keep)
    views = replace(ViewChoice.of_run(cfg), modalities=tuple(mapper.config.modalities))
    if scratch:
        train_set = RawTileDataset(reader, train_items, views)
        val_set = RawTileDataset(reader, items[val_split], views)
    else:
        mapper.requires_grad_(False)
        mapper.eval()
        train_set = CachedTileDataset.from_files(extract_split(reader, mapper, train_split, features_dir,
                                                               opts.progress, train_items, views))
        val_set = CachedTileDataset.from_files(extract_split(reader, mapper, val_split, features_dir, opts.progress,
                                                             views=views))

    weights = ClassWeights.from_frequencies(*dataset_frequencies(train_set)) if opts.class_weighting \
        else ClassWeights.uniform()
    torch.manual_seed(opts.seed)
    head_cfg = HeadConfig(in_dim=mapper.config.feature_dim, hidden=opts.hidden)
    head = SemanticHead(head_cfg)
    module = SemanticModule(head, weights, opts.lr, mapper if scratch else None, opts.flips, opts.seed)
    shapes = {reader.segment(s).tile(t).tile.shape for s, t in train_items}
    batch_size = opts.batch_size if len(shapes) == 1 else 1  # tiles of different sizes do not stack
    dm = SemanticDataModule(train_set, val_set if len(val_set) else None, batch_size, opts.max_steps, opts.seed,
                            opts.workers, epoch_steps=opts.val_every, ranks=opts.devices)
    keep = KeepBest()
    identity = {"options": {k: v for k, v in opts.to_json().items() if k not in RUNTIME_OPTIONS},
                "mapper_digest": init_digest, "train_tiles": sorted(chosen),
                "rasters": {tile_key(*i): file_digest(reader.raster_path(*i)) for i in train_items + items[val_split]}}
    ckpt = resume_point(out / "checkpoints", identity, fallback)
    trainer = _trainer(opts, keep, len(val_set) > 0, out / "checkpoints")
    try:
        trainer.fit(module, datamodule=dm, ckpt_path=ckpt)
    except BaseException:
        _discard_if_not_started(out, created)
        raise
    if trainer.global_rank != 0:  # DDP: the other ranks only train; rank 0 evaluates and writes
        return {}
    keep.restore(module, trainer)
    module.cpu().eval()
    if not scratch and module_digest(mapper) != init_digest:
        raise RuntimeError("the frozen mapper changed during fine-tuning")
    mapper_weights = "pretrained" if opts.mode == "pretrained" else f"fresh (seed {init_seed})"

    # test maps: the frozen mapper's cache, or the trained scratch mapper's own maps
    test_cache = features_dir if not scratch else out / "features"
    test_set = CachedTileDataset.from_files(extract_split(reader, mapper, test_split, test_cache, opts.progress,
                                                          views=views))
    metrics = write_predictions(head, test_set, out / "predictions")

    with atomic_path(out / "head.safetensors") as tmp:
        save_file({k: v.detach().cpu().contiguous() for k, v in head.state_dict().items()}, str(tmp))
    if scratch:
        mapper.save(out / "mapper")
    keys = {s: [tile_key(*i) for i in v] for s, v in items.items()}
    write_json(out / "head.json", {
        "format": HEAD_FORMAT, "version": 1, "config": head_cfg.to_json(), "options": opts.to_json(),
        "mapper": str(cfg), "mapper_digest": module_digest(mapper), "class_weights": weights.to_json(),
        "train_tiles": sorted(chosen), "val_tiles": keys[val_split], "test_tiles": keys[test_split],
        "steps": int(trainer.global_step), "best_step": keep.best_step,
        "best_val_loss": keep.best if keep.state is not None else None, "val_history": keep.history,
    })
    report = build_report(metrics, mode=opts.mode, data=str(reader.root), mapper=str(cfg),
                          mapper_weights=mapper_weights, mapper_digest=module_digest(mapper), map_inputs=views.tag,
                          split=test_split,
                          num_test_tiles=len(test_set), num_train_tiles=len(chosen),
                          num_labelled_train_tiles=len(items[train_split]), train_fraction=opts.train_fraction,
                          steps=int(trainer.global_step), best_step=keep.best_step,
                          features=os.path.relpath(test_cache / test_split, out))
    from .report import write_report

    write_report(out, report)
    return report


# --------------------------------------------------------------------------------------------
# label-efficiency sweep
# --------------------------------------------------------------------------------------------
@dataclass
class SweepRow:
    mode: str
    fraction: float
    num_train_tiles: int
    mean_recall: float | None
    mean_iou: float | None
    recall: dict[str, float | None] = field(default_factory=dict)
    run: str = ""


def sweep_row(report: dict, run: str) -> SweepRow:
    return SweepRow(report["mode"], report["train_fraction"], report["num_train_tiles"], report["mean_recall"],
                    report["mean_iou"], {k: v["recall"] for k, v in report["classes"].items()}, run)


def sweep(data: Path, mapper_run: Path, out: Path, fractions: list[float], opts: FinetuneOptions,
          modes: tuple[str, ...] = MODES) -> list[SweepRow]:
    """Run :func:`finetune` for every (mode, fraction) into ``out/<mode>_f<fraction>/`` (frozen features
    shared in ``out/features``, ``out/features-random`` for the random control), then write
    ``out/sweep.json``. Returns the rows."""
    out = Path(out)
    rows = []
    for mode in modes:
        for f in sorted(fractions):
            name = f"{mode}_f{f:g}"
            report = finetune(data, mapper_run, out / name, replace(opts, mode=mode, train_fraction=f),
                              features_dir=out / ("features" if mode == "pretrained" else f"features-{mode}"))
            rows.append(sweep_row(report, name))
    from .report import write_sweep_report

    dicts = [asdict(r) for r in rows]
    write_sweep_report(out, dicts)
    write_json(out / "sweep.json", {"format": "snapseg.finetune.sweep", "version": 1, "rows": dicts})
    return rows


def read_json(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file does not exist")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(path, f"not valid JSON: {e}") from None
