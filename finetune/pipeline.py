"""Fine-tuning end to end: check inputs, cache frozen maps, train the head, predict, score, write outputs.

:func:`finetune` writes one run folder (:class:`snapseg.data.outputs.FinetuneRun`, layout in docs/finetune.md)
as a chain of the steps of :mod:`finetune.training`, :mod:`finetune.prediction`, :mod:`finetune.scoring` and
:mod:`finetune.report`; :func:`finetune.sweep.sweep` runs it for every mode at several train fractions.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from snapseg.data.dataset import DatasetReader
from snapseg.data.outputs import FinetuneRun
from snapseg.infra.digests import module_digest
from snapseg.model.frozen_cache import FrozenPrefixCache

from .callbacks import KeepBest
from .config import FinetuneConfig, check_options
from .datamodule import CachedTileDataset, dataset_frequencies
from .features import ViewChoice, extract_split, labelled_tiles, tile_key
from .metrics import SemanticMetrics
from .module import SemanticModule
from .prediction import calibrate, save_head, write_predictions
from .report import write_report
from .scoring import build_report, trivial_row
from .splits import settle_splits, splits_record
from .thresholds import ObjectThresholds
from .training import (
    FinetuneLifecycle,
    TrainingPlan,
    data_module,
    datasets,
    fit,
    identity,
    init_seed,
    load_mapper,
    plan_training,
    select_train_tiles,
    semantic_module,
)

MAPPER_WEIGHTS = {  # how report.json describes the mapper of each mode ({seed}: its fresh weights' seed)
    "pretrained": "pretrained",
    "random": "fresh (seed {seed})",
    "imagenet": "backbone weights, the rest fresh (seed {seed})",
    "scratch": "backbone weights, the rest fresh (seed {seed}), trained",
}


@dataclass
class FinetuneResult:
    """What :func:`finetune` wrote: the run folder and its report.json document ({} on a DDP rank but 0)."""

    run: FinetuneRun
    report: dict[str, Any]  # report.json: per-class AP / F1 / recall / IoU, means, the run's information

    @property
    def root(self) -> Path:
        return self.run.root


@dataclass
class Evaluation:
    """What :func:`evaluate_head` settles: the test maps (and their cache folder), the calibrated thresholds, the
    test metrics and the trivial row."""

    test_set: CachedTileDataset
    cache: Path
    thresholds: ObjectThresholds
    metrics: SemanticMetrics
    trivial: dict


@dataclass
class Trained:
    """What training settled for the outputs: the plan, the module (its kept state), the mapper and the seed of
    its fresh weights, the map inputs, the kept state's record and the steps trained."""

    plan: TrainingPlan
    module: SemanticModule
    mapper: Any
    init_seed: int
    views: ViewChoice
    keep: KeepBest
    steps: int


def evaluate_head(
    trained: Trained, init_digest: str, opts: FinetuneConfig, cache: Path, train_set, val_set, run: FinetuneRun
):
    """The object thresholds calibrated on the val maps, the test maps, the metrics of the predictions
    written to ``run.predictions`` at those thresholds, and the trivial row (the train labels' majority
    surface). Maps: the frozen mapper's cache, or the trained scratch mapper's own (val and test, cached in
    ``cache``); the module must hold its kept (best) state."""
    module, mapper, plan = trained.module, trained.mapper, trained.plan
    module.cpu().eval()
    if opts.mode != "scratch" and module_digest(mapper) != init_digest:
        raise RuntimeError("the frozen mapper changed during fine-tuning")
    _, val_split, test_split = opts.splits

    def maps(split: str) -> CachedTileDataset:
        return CachedTileDataset.from_files(
            extract_split(plan.reader, mapper, split, cache, opts.progress, views=trained.views)
        )

    val_maps = maps(val_split) if opts.mode == "scratch" and len(val_set) else val_set
    thresholds = calibrate(module.head, val_maps)
    test_set = maps(test_split)
    metrics = write_predictions(module.head, test_set, run.predictions, thresholds)
    majority = int(dataset_frequencies(train_set)[0].argmax())
    return Evaluation(test_set, cache, thresholds, metrics, trivial_row(test_set, majority))


def head_info(trained: Trained, opts: FinetuneConfig, ev: Evaluation) -> dict:
    """head.json's run information: options, mapper, class weights, thresholds, tiles, steps, validation."""
    plan, keep = trained.plan, trained.keep
    keys = {s: [tile_key(*i) for i in v] for s, v in plan.items.items()}
    return {
        "options": opts.to_dict(),
        "mapper": str(plan.cfg),
        "mapper_digest": module_digest(trained.mapper),
        "class_weights": trained.module.weights.to_dict(),
        "object_thresholds": ev.thresholds.to_dict(),
        "train_tiles": sorted(plan.chosen),
        "val_tiles": keys[opts.splits[1]],
        "test_tiles": keys[opts.splits[2]],
        "steps": trained.steps,
        "best_step": keep.best_step,
        "best_val_loss": keep.best if keep.state is not None else None,
        "val_history": keep.history,
    }


def run_report(
    trained: Trained, opts: FinetuneConfig, ev: Evaluation, run: FinetuneRun, splits_note: str | None = None
) -> dict:
    """The report.json document of the run: its information (with the splits used and ``splits_note``, the
    line saying which split stood in for a missing one) beside the test metrics and the trivial row."""
    plan = trained.plan
    train_split, _, test_split = opts.splits
    return build_report(
        ev.metrics,
        ev.trivial,
        mode=opts.mode,
        data=str(plan.reader.root),
        mapper=str(plan.cfg),
        mapper_weights=MAPPER_WEIGHTS[opts.mode].format(seed=trained.init_seed),
        mapper_digest=module_digest(trained.mapper),
        map_inputs=trained.views.tag,
        split=test_split,
        splits=splits_record(opts, splits_note),
        num_test_tiles=len(ev.test_set),
        num_train_tiles=len(plan.chosen),
        num_labelled_train_tiles=len(plan.items[train_split]),
        train_fraction=opts.train_fraction,
        steps=trained.steps,
        best_step=trained.keep.best_step,
        class_weights=opts.class_weights,
        features=os.path.relpath(ev.cache / test_split, run.root),
    )


def write_run(
    run: FinetuneRun, trained: Trained, opts: FinetuneConfig, ev: Evaluation, splits_note: str | None = None
) -> dict:
    """The scratch mapper (mapper/), the head (head.safetensors, head.json with its object thresholds), then
    the report (report.json last); returns the report dict."""
    if opts.mode == "scratch":
        trained.mapper.save(run.mapper)
    save_head(run, trained.module.head, head_info(trained, opts, ev))
    report = run_report(trained, opts, ev, run, splits_note)
    write_report(run.root, report)
    return report


def finetune(
    data: Path,
    mapper_run: Path,
    out: Path,
    opts: FinetuneConfig,
    features_dir: Path | None = None,
    fallback: bool = False,
) -> FinetuneResult:
    """Train and evaluate one head; write the run folder ``out``; return it with its report dict.

    ``features_dir``: where cached frozen neural maps live (default ``out/features``; a sweep shares one).
    Inputs are checked before anything is written. A run killed during training resumes from
    ``out/checkpoints/last.ckpt`` (the last validation) when rerun with the same options
    (:class:`finetune.training.FinetuneLifecycle`; ``fallback``: train afresh if that checkpoint is
    unreadable). With DDP, ranks other than 0 return an empty report after training: rank 0 alone tests and
    writes.
    """
    check_options(opts)
    opts, splits_note = settle_splits(Path(data), opts)  # a small dataset's missing val or test split
    if splits_note:  # on stdout, like the run's other notes (FinetuneLifecycle.note): --quiet keeps it
        print(f"note: {splits_note}", flush=True)
    run = FinetuneRun(Path(out))
    lifecycle = FinetuneLifecycle(run, fallback)  # before anything is written: did this run create ``out``?
    features_dir = Path(features_dir) if features_dir is not None else run.features
    plan = plan_training(data, mapper_run, opts)

    seed = init_seed(plan.cfg, opts)
    mapper = load_mapper(plan.cfg, opts.mode, seed)
    mapper.use_frozen_cache(FrozenPrefixCache(opts.frozen_cache))
    init_digest = module_digest(mapper)  # the weights training starts from (and, frozen, must keep)
    views = replace(ViewChoice.of_run(plan.cfg), modalities=tuple(mapper.config.modalities))
    train_set, val_set = datasets(plan, mapper, views, opts, features_dir)
    module = semantic_module(mapper, train_set, opts)
    keep = KeepBest()
    lifecycle.identity = identity(plan, opts, init_digest)
    trainer = fit(lifecycle, module, data_module(plan, train_set, val_set, opts), keep, len(val_set) > 0, opts)
    if trainer.global_rank != 0:  # DDP: the other ranks only train; rank 0 evaluates and writes
        return FinetuneResult(run, {})
    keep.restore(module, trainer)
    trained = Trained(plan, module, mapper, seed, views, keep, int(trainer.global_step))
    cache = features_dir if opts.mode != "scratch" else run.features
    ev = evaluate_head(trained, init_digest, opts, cache, train_set, val_set, run)
    return FinetuneResult(run, write_run(run, trained, opts, ev, splits_note))


def run_tiles(data: Path | DatasetReader, opts: FinetuneConfig) -> dict[str, list[tuple[str, str]]]:
    """The (segment, tile) pairs a run of ``opts`` on the dataset ``data`` (or its reader) trains, validates and
    tests on, by role (train, val, test): the share of the train split it trains on (``opts.train_fraction``,
    seeded by ``opts.seed``), every tile of the others, with the splits a small dataset's missing ones leave
    (:func:`finetune.splits.settle_splits`). For pricing a run before it starts; reads no raster, but needs them
    written (InputError naming the first missing one)."""
    check_options(opts)
    reader = data if isinstance(data, DatasetReader) else DatasetReader(data)
    opts, _ = settle_splits(reader, opts)
    items = {s: labelled_tiles(reader, s) for s in opts.splits}
    _, val, test = opts.splits
    return {"train": select_train_tiles(items, opts)[0], "val": items[val], "test": items[test]}
