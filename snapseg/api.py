"""The Python API: every stage as one call that takes its settings object and returns a result object.

    from snapseg import api

    data = api.synth("city", preset="tiny", segments=4)                  # DatasetFolder
    api.rasterize(data)                                                  # RasterizeResult
    run = api.pretrain(data, "run", api.PretrainConfig.preset("tiny"))   # PretrainResult
    loc = api.localize(data, run, "loc", api.LocalizeConfig(max_queries=4))
    ft = api.finetune(data, run, "ft", api.FinetuneConfig(max_steps=20))
    api.report(ft)

The settings classes are the stages' own (``PretrainConfig``, ``LocalizeConfig``, ``FinetuneConfig``,
``RasterConfig``), reachable here; the CLI subcommands are thin layers over the same functions, and
``snapseg <stage> --print-config`` prints a settings object the way :func:`load_settings` reads it back.
Stage packages are imported only when a call needs them. docs/api.md walks through it.
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from snapseg.data.outputs import DatasetFolder, FinetuneRun, LocalizeRun, PretrainRun

_SETTINGS = {
    "PretrainConfig": "pretrain.config",
    "LocalizeConfig": "localize.run",
    "FinetuneConfig": "finetune.options",
    "RasterConfig": "rasterize.core",
    "MapperConfig": "snapseg.model",
    "LayoutConfig": "snapseg.importers.layout",
    "ExportConfig": "snapseg.importers.export",
}

__all__ = [
    "synth",
    "load_dataset",
    "export",
    "rasterize",
    "pretrain",
    "localize",
    "finetune",
    "report",
    "load_settings",
    "DatasetFolder",
    "PretrainRun",
    "LocalizeRun",
    "FinetuneRun",
    *_SETTINGS,
]


def __getattr__(name: str) -> Any:
    if name in _SETTINGS:
        return getattr(importlib.import_module(_SETTINGS[name]), name)
    raise AttributeError(name)


def _root(x: Any) -> Path:
    """A folder given as a path or as a result / contract object with a ``root`` (a Path's own ``root`` is its
    anchor, "/": not that)."""
    return Path(x) if isinstance(x, (str, os.PathLike)) else Path(x.root)


def load_settings(cls: type, path: str | Path, key: str | None = None) -> Any:
    """A settings object from a YAML/JSON file (e.g. a run's pretrain.json), checked like ``--config``."""
    from snapseg.infra.settings import from_dict, load_file

    d = load_file(Path(path))
    return from_dict(cls, d[key] if key and key in d else d, path)


def synth(
    out: str | Path,
    preset: str = "tiny",
    segments: int | None = None,
    seed: int = 0,
    workers: int = 1,
    progress: bool = False,
) -> DatasetFolder:
    """Generate (or complete) the synthetic city in ``out``."""
    from snapseg.synth import generate

    return DatasetFolder(Path(generate(out, preset, segments, seed, workers, progress=progress)))


def load_dataset(data: str | Path | DatasetFolder):
    """A validating :class:`snapseg.data.dataset.DatasetReader` of the folder."""
    return DatasetFolder(_root(data)).load()


def export(data: str | Path | DatasetFolder, out: str | Path, config: Any = None, overwrite: bool = False) -> dict:
    """Write the dataset as a COLMAP model with images, LAS/LAZ and a GeoTIFF in ``out`` (``snapseg export``;
    ``config``: an :class:`ExportConfig`, e.g. with the CRS and origin of a dataset without one); returns
    the export.json written."""
    from snapseg.importers.export import ExportConfig, export_dataset

    return export_dataset(_root(data), Path(out), config or ExportConfig(), overwrite=overwrite)


@dataclass
class RasterizeResult:
    data: DatasetFolder
    written: list[Path] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)  # already done (a rerun resumes)
    warnings: list[str] = field(default_factory=list)


def rasterize(
    data: str | Path | DatasetFolder,
    params: Any = None,
    kind: str = "auto",
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = False,
) -> RasterizeResult:
    """Ground-truth rasters of every tile of the dataset (``params``: a ``RasterConfig``)."""
    from rasterize.core import RasterConfig
    from rasterize.dataset_mode import rasterize_dataset

    s = rasterize_dataset(_root(data), kind, workers, params or RasterConfig(), overwrite, progress)
    return RasterizeResult(DatasetFolder(_root(data)), s.written, s.skipped, s.warnings)


@dataclass
class PretrainResult:
    run: PretrainRun
    steps: int
    metrics: dict[str, float]  # the trainer's last logged values (val/loss, val/loss_chance, ...)

    @property
    def root(self) -> Path:
        return self.run.root


def pretrain(
    data: str | Path | DatasetFolder,
    out: str | Path,
    config: Any,
    devices: int = 1,
    accelerator: str = "auto",
    strategy: str = "auto",
    max_minutes: float | None = None,
    progress: bool = False,
) -> PretrainResult:
    """Contrastive pretraining (``config``: a ``PretrainConfig``); an existing run folder is resumed."""
    from pretrain.train import train

    trainer = train(
        _root(data),
        Path(out),
        config,
        devices=devices,
        strategy=strategy,
        accelerator=accelerator,
        progress=progress,
        max_minutes=max_minutes,
    ).trainer
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if getattr(v, "numel", lambda: 1)() == 1}
    return PretrainResult(PretrainRun(Path(out)), int(trainer.global_step), metrics)


def localize(
    data: str | Path | DatasetFolder,
    mapper: str | Path | PretrainResult | PretrainRun,
    out: str | Path,
    options: Any = None,
    progress: bool = False,
):
    """Localization of the split's queries (``options``: a ``LocalizeConfig``, default its cpu preset); returns a LocalizeResult
    (``run``: the LocalizeRun it wrote, ``summaries``: recall and AUC per solver/modality and controls,
    ``records``: one per query)."""
    from localize.run import LocalizeConfig
    from localize.run import localize as run_localize

    return run_localize(
        _root(data), _root(mapper), Path(out), options or LocalizeConfig.preset("cpu"), progress=progress
    )


@dataclass
class FinetuneResult:
    run: FinetuneRun
    report: dict[str, Any]  # report.json: per-class recall / precision / IoU, means, run information

    @property
    def root(self) -> Path:
        return self.run.root


def finetune(
    data: str | Path | DatasetFolder,
    mapper: str | Path | PretrainResult | PretrainRun,
    out: str | Path,
    options: Any = None,
) -> FinetuneResult:
    """The semantic head on frozen neural maps (``options``: a ``FinetuneConfig``, default its cpu preset; ``mode`` "random" is the
    random-init control, "scratch" the end-to-end baseline); an existing run folder is resumed."""
    from finetune.options import FinetuneConfig
    from finetune.pipeline import finetune as run_finetune

    opts = options or FinetuneConfig.preset("cpu", progress=False)
    result = run_finetune(_root(data), _root(mapper), Path(out), opts)
    return FinetuneResult(result.run, result.report)


def report(
    run: str | Path | FinetuneResult | FinetuneRun,
    baselines: list[Any] = (),
    tiles: int = 3,
    tsne_per_class: int = 150,
    seed: int = 0,
) -> dict[str, Any]:
    """Rebuild a fine-tuning run's report.md, report.json and figures from its saved outputs, beside the
    ``baselines`` (other runs, e.g. the random-init control and the scratch baseline)."""
    from finetune.report import rebuild

    return rebuild(_root(run), [_root(b) for b in baselines], tiles, tsne_per_class, seed)
