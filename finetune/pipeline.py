"""Fine-tuning end to end: check inputs, cache frozen maps, train the head, predict, score, write outputs.

:func:`finetune` writes one run folder (layout in docs/finetune.md); :func:`sweep` runs it for pretrained
and from-scratch models at several train fractions and tabulates recall against labelled tiles.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from snapseg.data.classes import NO_SURFACE
from snapseg.data.dataset import DatasetReader
from snapseg.data.outputs import PretrainRun
from snapseg.infra.atomic import atomic_dir, read_json, save_npz, write_json
from snapseg.infra.digests import file_digest, module_digest
from snapseg.infra.errors import InputError

from .callbacks import KeepBest
from .datamodule import CachedTileDataset, RawTileDataset, SemanticDataModule, dataset_frequencies, select_fraction
from .features import ViewChoice, extract_split, labelled_tiles, load_raster, tile_key
from .head import WEIGHT_SCHEMES, ClassWeights, HeadConfig, SemanticHead
from .metrics import AGGREGATION, SemanticMetrics, headline, trivial_metrics
from .module import SemanticModule
from .thresholds import ObjectThresholds, read_thresholds

MODES = ("pretrained", "random", "imagenet", "scratch")
REPORT_FORMAT = "snapseg.finetune.report"
REPORT_VERSION = 2  # 2: average precision, calibrated object thresholds, the trivial row
HEAD_FORMAT = "snapseg.finetune.head"
HEAD_VERSION = 2  # 2: object_thresholds (a version-1 head loads with 0.5 for every class)
PREDICTION_KEYS = ("surface", "surface_probs", "object_probs", "gt_surface", "gt_objects", "valid", "valid_objects")


@dataclass
class FinetuneOptions:
    """Training and evaluation settings (defaults are the CLI's)."""

    # "pretrained": the run's mapper, frozen, + head; "random": a mapper of the run's config with every weight fresh,
    # frozen, + head (the control for pretraining); "imagenet": the mapper as pretraining started it (its backbone
    # weights, e.g. ImageNet, the rest fresh from the pretraining seed), frozen, + head (what SNAP adds to ImageNet);
    # "scratch": the pretraining start (backbone weights included) + head trained end to end
    mode: str = "pretrained"
    max_steps: int = 5000  # optimizer steps
    max_minutes: float | None = None  # wall-time cap on training (feature caching and prediction excluded)
    train_fraction: float = 1.0  # share of the labelled train tiles used (deterministic subset)
    batch_size: int = 4  # tiles per step
    lr: float = 1e-3  # Adam learning rate (head, and mapper in scratch mode)
    hidden: int = 64  # channels of the head's 3x3 convs
    # loss weighting from the train labels: sqrt (inverse square-root frequency: the best val mean AP measured,
    # docs/benchmarks.md), paper (official inverse frequency), capped, posweight, focal, none
    class_weights: str = "sqrt"
    flips: bool = True  # random x/y flips of maps and labels at train time
    val_every: int = 250  # steps between validations (best val loss is kept)
    patience: int | None = None  # stop after this many validations without a lower val loss (None: never)
    seed: int = 0  # subset choice, initialisation, sampling, flips
    # seed of the fresh mapper weights in random, imagenet and scratch modes (None: seed; imagenet: the run's seed)
    init_seed: int | None = None
    splits: tuple[str, str, str] = ("train", "val", "test")  # train / val / test split names
    accelerator: str = "auto"  # Lightning accelerator ("auto": a GPU when there is one)
    devices: int = 1  # devices (processes) per node; > 1 trains with DDP, each rank drawing its own batches
    strategy: str = "auto"  # Lightning strategy ("ddp" is chosen for devices > 1)
    workers: int = 0  # DataLoader worker processes for the train/val tiles
    progress: bool = True  # tqdm / Lightning progress bars

    def to_dict(self) -> dict:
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


def _init_seed(cfg: Path, opts: FinetuneOptions) -> int:
    """The seed of a fresh mapper: ``init_seed``, else the pretraining run's seed in imagenet mode (the mapper
    exactly as pretraining started), else ``seed``."""
    if opts.init_seed is not None:
        return opts.init_seed
    settings = PretrainRun(cfg.parent).settings
    if opts.mode == "imagenet" and settings.is_file():
        return int(read_json(settings).get("seed", opts.seed))
    return opts.seed


def _load_mapper(cfg: Path, mode: str, seed: int):
    """The mapper a run starts from: the pretrained one, or a fresh one of its config drawn from ``seed``, with
    (imagenet, scratch) or without (random) the configured backbone weights."""
    from snapseg.model import NeuralMapper

    mapper = NeuralMapper.load(cfg)
    if mode == "pretrained":
        return mapper
    if mode == "imagenet" and not mapper.config.has_backbone_weights:
        raise InputError(cfg, "the mapper's backbones start from no weights (backbone_weights none): use --random-init")
    return NeuralMapper.fresh(mapper.config, seed, backbone_weights=mode != "random")


# --------------------------------------------------------------------------------------------
# prediction and scoring
# --------------------------------------------------------------------------------------------
@torch.no_grad()
def predict_tile(
    head: SemanticHead, features: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Neural map (C, R, W) + validity (R, W) -> surface (R, W) uint8 (argmax of the logits, 255 where the map
    is invalid), surface_probs (R, W, 5) float16 (softmax) and object_probs (R, W, 5) float16 (sigmoid), both 0
    where invalid. Objects are thresholded by the caller (:meth:`ObjectThresholds.apply` on these float16
    values, so the saved files reproduce every decision)."""
    dev = next(head.parameters()).device
    f = torch.from_numpy(features.astype(np.float32))[None].to(dev)
    v = torch.from_numpy(valid)[None].to(dev)
    s_logits, o_logits = head(f, v)
    v = v[0].cpu()
    surface = s_logits[0].argmax(0).cpu().to(torch.uint8)
    surface[~v] = NO_SURFACE
    keep = v[..., None]
    surface_probs = torch.softmax(s_logits[0].float(), 0).cpu().permute(1, 2, 0) * keep
    object_probs = torch.sigmoid(o_logits[0].float()).cpu().permute(1, 2, 0) * keep
    return surface.numpy(), surface_probs.half().numpy(), object_probs.half().numpy()


def predict_objects(object_probs: np.ndarray, valid: np.ndarray, thresholds: ObjectThresholds) -> np.ndarray:
    """(R, W, 5) probabilities + (R, W) map validity -> (R, W, 5) bool objects at ``thresholds`` (False where
    invalid): the predicted object map a user gets."""
    return thresholds.apply(object_probs) & valid[..., None]


def calibrate(head: SemanticHead, val: CachedTileDataset) -> ObjectThresholds:
    """The object thresholds of maximum F1 on the scored cells of the val tiles (:mod:`finetune.thresholds`),
    from the float16 probabilities :func:`predict_tile` gives. No val tile: 0.5 for every class."""
    if not len(val):
        return ObjectThresholds.default()
    was_training = head.training
    head.eval()
    scores, labels = [], []
    for t in val.tiles:
        _, _, object_probs = predict_tile(head, t.features, t.valid)
        _, valid_objects = t.scored()
        scores.append(object_probs[valid_objects])
        labels.append(t.objects[valid_objects])
    head.train(was_training)
    return ObjectThresholds.fit(torch.from_numpy(np.concatenate(scores)), torch.from_numpy(np.concatenate(labels)))


def write_predictions(
    head: SemanticHead, test: CachedTileDataset, out_dir: Path, thresholds: ObjectThresholds | None = None
) -> SemanticMetrics:
    """One NPZ per test tile (``<key>.npz``) in a folder swapped in atomically; returns the metrics
    accumulated from exactly the arrays written. Objects are at ``thresholds`` (None: 0.5)."""
    thresholds = thresholds or ObjectThresholds.default()
    metrics = SemanticMetrics(thresholds)
    was_training = head.training
    head.eval()
    with atomic_dir(out_dir) as tmp:
        for t in test.tiles:
            surface, surface_probs, object_probs = predict_tile(head, t.features, t.valid)
            valid, valid_objects = t.scored()
            arrays = dict(
                surface=surface,
                objects=predict_objects(object_probs, t.valid, thresholds),
                surface_probs=surface_probs,
                object_probs=object_probs,
                gt_surface=t.surface,
                gt_objects=t.objects,
                valid=valid,
                valid_objects=valid_objects,
                map_valid=t.valid,
                observed=t.observed,
                tile=t.tile.to_array(),
                segment=np.array(t.segment),
                tile_id=np.array(t.tile_id),
            )
            save_npz(tmp / f"{t.key}.npz", **arrays)
            metrics.update(surface, surface_probs, t.surface, valid, object_probs, t.objects, valid_objects)
    head.train(was_training)
    return metrics


def _read_prediction(p: Path) -> dict[str, np.ndarray]:
    """The arrays of one prediction file; InputError if unreadable or written before probabilities were saved."""
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = [k for k in PREDICTION_KEYS if k not in z.files]
            if missing:
                raise InputError(
                    p,
                    f"prediction file lacks {', '.join(missing)} (written before scores were saved): rerun "
                    "`snapseg finetune` with the same options to rewrite the predictions",
                )
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError) as e:
        raise InputError(p, f"not a readable prediction file: {e}") from None


def metrics_from_predictions(
    pred_dir: Path, thresholds: ObjectThresholds | None = None, majority_surface: int | None = None
) -> tuple[SemanticMetrics, int, dict | None]:
    """Re-accumulate the metrics from a predictions folder alone -> (metrics with objects at ``thresholds``,
    number of tiles, the trivial row of ``majority_surface`` on the same GT, or None without it)."""
    files = sorted(Path(pred_dir).glob("*.npz"))
    if not files:
        raise InputError(pred_dir, "no prediction files (*.npz) here")
    metrics = SemanticMetrics(thresholds)
    gts = []
    for p in files:
        z = _read_prediction(p)
        metrics.update(
            z["surface"],
            z["surface_probs"],
            z["gt_surface"],
            z["valid"],
            z["object_probs"],
            z["gt_objects"],
            z["valid_objects"],
        )
        gts.append((z["gt_surface"], z["valid"], z["gt_objects"], z["valid_objects"]))
    trivial = None if majority_surface is None else trivial_metrics(gts, majority_surface)
    return metrics, len(files), trivial


def trivial_row(test: CachedTileDataset, majority_surface: int) -> dict:
    """The trivial row (:func:`finetune.metrics.trivial_metrics`) on a test set's GT."""
    gts = []
    for t in test.tiles:
        valid, valid_objects = t.scored()
        gts.append((t.surface, valid, t.objects, valid_objects))
    return trivial_metrics(gts, majority_surface)


def build_report(metrics: SemanticMetrics, trivial: dict | None = None, **info) -> dict:
    """The report.json document: info fields, the metric summary (all 10 classes), its ``headline`` (mean AP,
    calibrated mean F1, mean recall) and the ``trivial`` row (:func:`finetune.metrics.trivial_metrics`, with
    its own headline) when given."""
    m = metrics.compute()
    report = {"format": REPORT_FORMAT, "version": REPORT_VERSION, "aggregation": AGGREGATION, **info, **m}
    report["headline"] = headline(m)
    if trivial is not None:
        report["trivial"] = {**trivial, "headline": headline(trivial)}
    return report


def load_head(run: Path) -> tuple[SemanticHead, ObjectThresholds, dict]:
    """A fine-tuning run's head (``run/head.json`` + ``run/head.safetensors``, eval mode) -> (head, its object
    thresholds, the head.json document). A head saved without thresholds loads at 0.5 (a one-line note); a
    thresholds entry that does not match the head's object classes is an InputError."""
    from safetensors.torch import load_file

    run = Path(run)
    doc = read_json(run / "head.json")
    if doc.get("format") != HEAD_FORMAT:
        raise InputError(run / "head.json", f"not a {HEAD_FORMAT} file")
    thresholds = read_thresholds(doc, run / "head.json")
    head = SemanticHead(HeadConfig.from_json(doc["config"]))
    try:
        head.load_state_dict(load_file(run / "head.safetensors"))
    except (OSError, RuntimeError) as e:
        raise InputError(run / "head.safetensors", f"not this head's weights: {e}") from None
    return head.eval(), thresholds, doc


# --------------------------------------------------------------------------------------------
# one run
# --------------------------------------------------------------------------------------------
def _trainer(opts: FinetuneOptions, keep: KeepBest, has_val: bool, ckpt_dir: Path):
    """One epoch per validation interval, checkpointed at its end into ``ckpt_dir/last.ckpt`` (atomically);
    curves in ``OUT/logs/version_<attempt>/metrics.csv`` and ``OUT/tensorboard/``."""
    from datetime import timedelta

    import lightning as L
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    from snapseg.infra.checkpoints import AtomicCheckpointIO, LastCheckpoint, quiet_lightning_logs

    quiet_lightning_logs()
    max_time = timedelta(minutes=opts.max_minutes) if opts.max_minutes else None
    callbacks: list = [keep, LastCheckpoint(ckpt_dir / "last.ckpt", at_epoch_end=True)]
    if opts.patience is not None and has_val:
        from lightning.pytorch.callbacks import EarlyStopping

        callbacks.append(EarlyStopping("val/loss", patience=opts.patience, mode="min", check_finite=True))
    from snapseg.infra.progress import trainer_progress

    show_bar, lines = trainer_progress(opts.progress)
    callbacks += lines
    out = ckpt_dir.parent
    log_every = max(1, min(50, opts.val_every, opts.max_steps))
    strategy = opts.strategy
    if opts.devices > 1 and strategy in ("auto", "ddp"):
        from lightning.pytorch.strategies import DDPStrategy

        strategy = DDPStrategy(find_unused_parameters=False)
    return L.Trainer(
        max_steps=opts.max_steps,
        max_epochs=-1,
        max_time=max_time,
        accelerator=opts.accelerator,
        devices=opts.devices,
        strategy=strategy,
        use_distributed_sampler=False,
        logger=[
            CSVLogger(out, name="logs", flush_logs_every_n_steps=log_every),  # a resume: version_1
            TensorBoardLogger(out, name="tensorboard", version=""),
        ],
        log_every_n_steps=log_every,
        default_root_dir=out,
        enable_checkpointing=False,
        plugins=[AtomicCheckpointIO()],
        enable_progress_bar=show_bar,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        callbacks=callbacks,
        limit_val_batches=1.0 if has_val else 0,
        reload_dataloaders_every_n_epochs=1,
        check_val_every_n_epoch=1,
    )


# options that change how long or where a run trains, not what one step does: they may differ on resume
RUNTIME_OPTIONS = (
    "max_steps",
    "max_minutes",
    "val_every",
    "patience",
    "workers",
    "accelerator",
    "devices",
    "strategy",
    "progress",
)


def resume_point(ckpt_dir: Path, identity: dict, fallback: bool = False) -> Path | None:
    """``ckpt_dir/last.ckpt`` if it belongs to a run with this ``identity`` (``ckpt_dir/run.json``: the
    options but the runtime ones, the mapper's digest and the train/val rasters' digests), else None after
    clearing ``ckpt_dir`` (a note is printed if a checkpoint is dropped). An unreadable last.ckpt is an
    InputError naming it, unless ``fallback`` (then: train afresh)."""
    import shutil

    from snapseg.infra.checkpoints import read_checkpoint

    last = ckpt_dir / "last.ckpt"
    resume = None
    if last.is_file():
        try:
            same = read_json(ckpt_dir / "run.json") == identity
        except InputError:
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


@dataclass
class _Plan:
    """What one run trains, validates and tests on, settled (and checked) before anything is written."""

    reader: DatasetReader
    cfg: Path  # the mapper run's mapper.json
    items: dict[str, list[tuple[str, str]]]  # the labelled (segment, tile) pairs of each split name
    train_items: list[tuple[str, str]]  # the chosen share of the train split's
    chosen: set[str]  # their tile keys


def _check_options(opts: FinetuneOptions) -> None:
    """Refuse an unknown mode, a train fraction outside (0, 1], a batch that does not split over the devices."""
    if opts.mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {opts.mode!r}")
    if opts.class_weights not in WEIGHT_SCHEMES:
        raise InputError("--class-weights", f"must be one of {', '.join(WEIGHT_SCHEMES)}, got {opts.class_weights!r}")
    if not 0 < opts.train_fraction <= 1:
        raise InputError(None, f"--train-fraction must be in (0, 1], got {opts.train_fraction}")
    if opts.devices < 1 or opts.batch_size % opts.devices:
        raise InputError(
            "--batch-size",
            f"the global batch ({opts.batch_size}) must be a multiple of --devices "
            f"({opts.devices}): each device takes an equal share",
        )


def _check_inputs(
    data: Path, mapper_run: Path, opts: FinetuneOptions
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


def _select_train_tiles(
    items: dict[str, list[tuple[str, str]]], opts: FinetuneOptions
) -> tuple[list[tuple[str, str]], set[str]]:
    """The train tiles used (``opts.train_fraction`` of the train split, :func:`select_fraction`) and their keys."""
    train = items[opts.splits[0]]
    chosen = set(select_fraction([tile_key(*i) for i in train], opts.train_fraction, opts.seed))
    return [i for i in train if tile_key(*i) in chosen], chosen


def _plan(data: Path, mapper_run: Path, opts: FinetuneOptions) -> _Plan:
    """Checked inputs and the train selection of one run."""
    reader, cfg, items = _check_inputs(data, mapper_run, opts)
    train_items, chosen = _select_train_tiles(items, opts)
    return _Plan(reader, cfg, items, train_items, chosen)


def _datasets(
    plan: _Plan, mapper, views: ViewChoice, opts: FinetuneOptions, features_dir: Path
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


def _semantic_module(mapper, train_set, opts: FinetuneOptions) -> SemanticModule:
    """The loss weights (from the train labels' frequencies, or uniform) and a fresh head (seeded by
    ``opts.seed``) in a :class:`SemanticModule`, which also trains the mapper in scratch mode."""
    weights = ClassWeights.from_frequencies(*dataset_frequencies(train_set), scheme=opts.class_weights)
    torch.manual_seed(opts.seed)
    head = SemanticHead(HeadConfig(in_dim=mapper.config.feature_dim, hidden=opts.hidden))
    return SemanticModule(head, weights, opts.lr, mapper if opts.mode == "scratch" else None, opts.flips, opts.seed)


def _data_module(plan: _Plan, train_set, val_set, opts: FinetuneOptions) -> SemanticDataModule:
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


def _identity(plan: _Plan, opts: FinetuneOptions, init_digest: str) -> dict:
    """What a checkpoint must match to be resumed (see :func:`resume_point`)."""
    val_items = plan.items[opts.splits[1]]
    return {
        "options": {k: v for k, v in opts.to_dict().items() if k not in RUNTIME_OPTIONS},
        "mapper_digest": init_digest,
        "train_tiles": sorted(plan.chosen),
        "rasters": {tile_key(*i): file_digest(plan.reader.raster_path(*i)) for i in plan.train_items + val_items},
    }


def _fit(
    module: SemanticModule,
    dm: SemanticDataModule,
    keep: KeepBest,
    identity: dict,
    has_val: bool,
    out: Path,
    created: bool,
    opts: FinetuneOptions,
    fallback: bool,
):
    """Train (resuming ``out/checkpoints/last.ckpt`` when it has this ``identity``); returns the trainer. A
    failure before the first checkpoint leaves no partial output (:func:`_discard_if_not_started`)."""
    ckpt = resume_point(out / "checkpoints", identity, fallback)
    trainer = _trainer(opts, keep, has_val, out / "checkpoints")
    try:
        trainer.fit(module, datamodule=dm, ckpt_path=ckpt)
    except BaseException:
        _discard_if_not_started(out, created)
        raise
    return trainer


@dataclass
class _Evaluation:
    """What :func:`_evaluate` settles: the test maps (and their cache folder), the calibrated thresholds, the
    test metrics and the trivial row."""

    test_set: CachedTileDataset
    cache: Path
    thresholds: ObjectThresholds
    metrics: SemanticMetrics
    trivial: dict


def _evaluate(
    plan: _Plan,
    module: SemanticModule,
    mapper,
    init_digest: str,
    views: ViewChoice,
    opts: FinetuneOptions,
    cache: Path,
    train_set,
    val_set,
    out: Path,
) -> _Evaluation:
    """The object thresholds calibrated on the val maps, the test maps, the metrics of the predictions
    written to ``out/predictions`` at those thresholds, and the trivial row (the train labels' majority
    surface). Maps: the frozen mapper's cache, or the trained scratch mapper's own (val and test, cached in
    ``cache``); the module must hold its kept (best) state."""
    module.cpu().eval()
    if opts.mode != "scratch" and module_digest(mapper) != init_digest:
        raise RuntimeError("the frozen mapper changed during fine-tuning")
    _, val_split, test_split = opts.splits

    def maps(split: str) -> CachedTileDataset:
        return CachedTileDataset.from_files(
            extract_split(plan.reader, mapper, split, cache, opts.progress, views=views)
        )

    val_maps = maps(val_split) if opts.mode == "scratch" and len(val_set) else val_set
    thresholds = calibrate(module.head, val_maps)
    test_set = maps(test_split)
    metrics = write_predictions(module.head, test_set, out / "predictions", thresholds)
    majority = int(dataset_frequencies(train_set)[0].argmax())
    return _Evaluation(test_set, cache, thresholds, metrics, trivial_row(test_set, majority))


def _write_run(
    out: Path,
    plan: _Plan,
    opts: FinetuneOptions,
    module: SemanticModule,
    mapper,
    keep: KeepBest,
    steps: int,
    init_seed: int,
    views: ViewChoice,
    ev: _Evaluation,
) -> dict:
    """The head (head.safetensors, head.json with its object thresholds), the scratch mapper (mapper/), then
    the report (report.json last); returns the report dict."""
    from safetensors.torch import save_file

    from snapseg.infra.atomic import atomic_path

    from .report import write_report

    head, weights = module.head, module.weights
    train_split, val_split, test_split = opts.splits
    with atomic_path(out / "head.safetensors") as tmp:
        save_file({k: v.detach().cpu().contiguous() for k, v in head.state_dict().items()}, str(tmp))
    if opts.mode == "scratch":
        mapper.save(out / "mapper")
    keys = {s: [tile_key(*i) for i in v] for s, v in plan.items.items()}
    write_json(
        out / "head.json",
        {
            "format": HEAD_FORMAT,
            "version": HEAD_VERSION,
            "config": head.config.to_dict(),
            "options": opts.to_dict(),
            "mapper": str(plan.cfg),
            "mapper_digest": module_digest(mapper),
            "class_weights": weights.to_dict(),
            "object_thresholds": ev.thresholds.to_dict(),
            "train_tiles": sorted(plan.chosen),
            "val_tiles": keys[val_split],
            "test_tiles": keys[test_split],
            "steps": steps,
            "best_step": keep.best_step,
            "best_val_loss": keep.best if keep.state is not None else None,
            "val_history": keep.history,
        },
    )
    mapper_weights = {
        "pretrained": "pretrained",
        "random": f"fresh (seed {init_seed})",
        "imagenet": f"backbone weights, the rest fresh (seed {init_seed})",
        "scratch": f"backbone weights, the rest fresh (seed {init_seed}), trained",
    }[opts.mode]
    report = build_report(
        ev.metrics,
        ev.trivial,
        mode=opts.mode,
        data=str(plan.reader.root),
        mapper=str(plan.cfg),
        mapper_weights=mapper_weights,
        mapper_digest=module_digest(mapper),
        map_inputs=views.tag,
        split=test_split,
        num_test_tiles=len(ev.test_set),
        num_train_tiles=len(plan.chosen),
        num_labelled_train_tiles=len(plan.items[train_split]),
        train_fraction=opts.train_fraction,
        steps=steps,
        best_step=keep.best_step,
        class_weights=opts.class_weights,
        features=os.path.relpath(ev.cache / test_split, out),
    )
    write_report(out, report)
    return report


def finetune(
    data: Path,
    mapper_run: Path,
    out: Path,
    opts: FinetuneOptions,
    features_dir: Path | None = None,
    fallback: bool = False,
) -> dict:
    """Train and evaluate one head; write the run folder ``out``; return the report dict.

    ``features_dir``: where cached frozen neural maps live (default ``out/features``; a sweep shares one).
    Inputs are checked before anything is written. A run killed during training resumes from
    ``out/checkpoints/last.ckpt`` (the last validation) when rerun with the same options (:func:`resume_point`;
    ``fallback``: train afresh if that checkpoint is unreadable). With DDP, ranks other than 0 return {} after
    training: rank 0 alone tests and writes.
    """
    _check_options(opts)
    out = Path(out)
    created = not out.exists()
    features_dir = Path(features_dir) if features_dir is not None else out / "features"
    plan = _plan(data, mapper_run, opts)

    init_seed = _init_seed(plan.cfg, opts)
    mapper = _load_mapper(plan.cfg, opts.mode, init_seed)
    init_digest = module_digest(mapper)  # the weights training starts from (and, frozen, must keep)
    views = replace(ViewChoice.of_run(plan.cfg), modalities=tuple(mapper.config.modalities))
    train_set, val_set = _datasets(plan, mapper, views, opts, features_dir)
    module = _semantic_module(mapper, train_set, opts)
    dm = _data_module(plan, train_set, val_set, opts)
    keep = KeepBest()
    trainer = _fit(module, dm, keep, _identity(plan, opts, init_digest), len(val_set) > 0, out, created, opts, fallback)
    if trainer.global_rank != 0:  # DDP: the other ranks only train; rank 0 evaluates and writes
        return {}
    keep.restore(module, trainer)
    cache = features_dir if opts.mode != "scratch" else out / "features"
    ev = _evaluate(plan, module, mapper, init_digest, views, opts, cache, train_set, val_set, out)
    return _write_run(out, plan, opts, module, mapper, keep, int(trainer.global_step), init_seed, views, ev)


# --------------------------------------------------------------------------------------------
# label-efficiency sweep
# --------------------------------------------------------------------------------------------
@dataclass
class SweepRow:
    """One sweep run (or, mode "trivial", the trivial row of a fraction): its headline numbers and per-class
    recall and AP."""

    mode: str
    fraction: float
    num_train_tiles: int
    mean_recall: float | None
    mean_iou: float | None
    mean_ap: float | None = None
    calibrated_mean_f1: float | None = None
    recall: dict[str, float | None] = field(default_factory=dict)
    ap: dict[str, float | None] = field(default_factory=dict)
    run: str = ""


def sweep_row(report: dict, run: str, trivial: bool = False) -> SweepRow:
    """The row of a run's report.json (``trivial``: of the report's trivial row instead)."""
    m = report["trivial"] if trivial else report
    return SweepRow(
        "trivial" if trivial else report["mode"],
        report["train_fraction"],
        report["num_train_tiles"],
        m["mean_recall"],
        m["mean_iou"],
        m.get("mean_ap"),
        (m.get("calibrated") or {}).get("mean_f1"),
        {k: v["recall"] for k, v in m["classes"].items()},
        {k: v.get("ap") for k, v in m["classes"].items()},
        run,
    )


def sweep(
    data: Path,
    mapper_run: Path,
    out: Path,
    fractions: list[float],
    opts: FinetuneOptions,
    modes: tuple[str, ...] | None = None,
) -> list[SweepRow]:
    """Run :func:`finetune` for every (mode, fraction) into ``out/<mode>_f<fraction>/`` (frozen features
    shared in ``out/features``, ``out/features-<mode>`` for the frozen controls; ``modes`` default: every mode,
    less imagenet for a mapper whose backbones started from no weights), then write
    ``out/sweep.json``. Returns the rows: one per run, then a trivial row per fraction (of the fraction's first
    run: the trivial row depends on the train tiles only through their majority surface)."""
    out = Path(out)
    if modes is None:
        from snapseg.model import NeuralMapper

        weights = NeuralMapper.read_config(check_mapper_run(mapper_run)).has_backbone_weights
        modes = tuple(m for m in MODES if weights or m != "imagenet")
    rows, trivial = [], {}
    for mode in modes:
        for f in sorted(fractions):
            name = f"{mode}_f{f:g}"
            report = finetune(
                data,
                mapper_run,
                out / name,
                replace(opts, mode=mode, train_fraction=f),
                features_dir=out / ("features" if mode == "pretrained" else f"features-{mode}"),
            )
            rows.append(sweep_row(report, name))
            trivial.setdefault(f, sweep_row(report, name, trivial=True))
    rows += [trivial[f] for f in sorted(trivial)]
    from .report import write_sweep_report

    dicts = [asdict(r) for r in rows]
    write_sweep_report(out, dicts)
    write_json(out / "sweep.json", {"format": "snapseg.finetune.sweep", "version": 1, "rows": dicts})
    return rows
