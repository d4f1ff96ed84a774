"""The Python API: every stage as one call that takes its settings object and returns a result object.

    from snapseg.app import api

    data = api.synth("city", preset="tiny", segments=4)                  # DatasetFolder
    api.rasterize(data)                                                  # RasterizeResult
    run = api.pretrain(data, "run", api.PretrainConfig.preset("tiny"))   # PretrainResult
    loc = api.localize(data, run, "loc", api.LocalizeConfig(max_queries=4))  # LocalizeResult
    ft = api.finetune(data, run, "ft", api.FinetuneConfig(max_steps=20))      # FinetuneResult
    api.report(ft)

A thin layer: each function forwards to its stage's one typed entry point (``synthesize``,
``rasterize_dataset``, ``train``, ``localize``, ``finetune``), the same the CLI subcommands and the demo call,
and returns that stage's own result type, which holds the output contract it wrote (``run`` or ``data``) and a
few values (steps and metrics, summaries, the report, the rasters written). The settings and result classes are
the stages' own (``PretrainConfig``, ``PretrainResult``, ...), reachable here; ``snapseg <stage>
--print-config`` prints a settings object the way :func:`load_settings` reads it back. Stage packages are
imported only when a call needs them. docs/api.md walks through it.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from snapseg.data.outputs import DatasetFolder, FinetuneRun, LocalizeRun, PretrainRun
from snapseg.infra.settings import from_dict, load_file

if TYPE_CHECKING:
    from finetune.pipeline import FinetuneResult
    from localize.run import LocalizeResult
    from pretrain.train import PretrainResult
    from rasterize.dataset_mode import RasterizeResult

_SETTINGS = {
    "PretrainConfig": "pretrain.config",
    "LocalizeConfig": "localize.config",
    "FinetuneConfig": "finetune.config",
    "RasterConfig": "rasterize.config",
    "MapperConfig": "snapseg.model",
    "LayoutConfig": "snapseg.importers.layout",
    "ExportConfig": "snapseg.exporters.config",
    "SynthConfig": "snapseg.synth",
}
# each stage's result type: the output contract it wrote and what a caller reads of it
_RESULTS = {
    "RasterizeResult": "rasterize.dataset_mode",
    "PretrainResult": "pretrain.train",
    "LocalizeResult": "localize.run",
    "FinetuneResult": "finetune.pipeline",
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
    *_RESULTS,
]


def __getattr__(name: str) -> Any:
    """The stages' settings and result classes, imported when first asked for (the stages import torch)."""
    if name in _SETTINGS or name in _RESULTS:
        return getattr(importlib.import_module({**_SETTINGS, **_RESULTS}[name]), name)
    raise AttributeError(name)


def _root(x: Any) -> Path:
    """A folder given as a path or as a result / contract object with a ``root`` (a Path's own ``root`` is its
    anchor, "/": not that)."""
    return Path(x) if isinstance(x, (str, os.PathLike)) else Path(x.root)


def load_settings(cls: type, path: str | Path, key: str | None = None) -> Any:
    """A settings object from a YAML/JSON file (e.g. a run's pretrain.json), checked like ``--config``."""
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
    """Generate (or complete) the synthetic city in ``out`` (:func:`snapseg.synth.synthesize`)."""
    from snapseg.synth import SynthConfig, synthesize  # lazy: the city generator imports torch (the dataset format)

    return synthesize(out, SynthConfig(preset, segments, seed, workers), progress=progress)


def load_dataset(data: str | Path | DatasetFolder):
    """A validating :class:`snapseg.data.dataset.DatasetReader` of the folder."""
    return DatasetFolder(_root(data)).load()


def export(data: str | Path | DatasetFolder, out: str | Path, config: Any = None, overwrite: bool = False) -> dict:
    """Write the dataset as a COLMAP model with images, LAS/LAZ and a GeoTIFF in ``out`` (``snapseg export``;
    ``config``: an :class:`ExportConfig`, e.g. with the CRS and origin of a dataset without one); returns
    the export.json written."""
    from snapseg.exporters.export import ExportConfig, export_dataset  # lazy: the dataset reader imports torch

    return export_dataset(_root(data), Path(out), config or ExportConfig(), overwrite=overwrite)


def rasterize(
    data: str | Path | DatasetFolder,
    params: Any = None,
    kind: str = "auto",
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = False,
) -> RasterizeResult:
    """Ground-truth rasters of every tile of the dataset (``params``: a ``RasterConfig``); a RasterizeResult
    (``data``, ``written``, ``skipped``: already done, a rerun resumes; ``warnings``)."""
    # lazy, as every stage below: `import snapseg.app.api` stays light, the stage loads on its first call
    from rasterize.config import RasterConfig
    from rasterize.dataset_mode import rasterize_dataset

    return rasterize_dataset(_root(data), kind, workers, params or RasterConfig(), overwrite, progress)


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
    """Contrastive pretraining (``config``: a ``PretrainConfig``); an existing run folder is resumed. A
    PretrainResult: ``run`` (the PretrainRun), ``steps``, ``metrics`` (the last logged val/loss, ...)."""
    from pretrain.train import train  # lazy: Lightning

    return train(
        _root(data),
        Path(out),
        config,
        devices=devices,
        strategy=strategy,
        accelerator=accelerator,
        progress=progress,
        max_minutes=max_minutes,
    )


def localize(
    data: str | Path | DatasetFolder,
    mapper: str | Path | PretrainResult | PretrainRun,
    out: str | Path,
    options: Any = None,
    progress: bool = False,
) -> LocalizeResult:
    """Localization of the split's queries (``options``: a ``LocalizeConfig``, default its cpu preset); a
    LocalizeResult (``run``: the LocalizeRun it wrote, ``summaries``: recall and AUC per solver/modality and
    controls, ``records``: one per query)."""
    from localize.config import LocalizeConfig  # lazy: torch
    from localize.run import localize as run_localize

    return run_localize(
        _root(data), _root(mapper), Path(out), options or LocalizeConfig.preset("cpu"), progress=progress
    )


def finetune(
    data: str | Path | DatasetFolder,
    mapper: str | Path | PretrainResult | PretrainRun,
    out: str | Path,
    options: Any = None,
) -> FinetuneResult:
    """The semantic head on frozen neural maps (``options``: a ``FinetuneConfig``, default its cpu preset; ``mode``
    "random" is the random-init control, "scratch" the end-to-end baseline); an existing run folder is resumed. A
    FinetuneResult: ``run`` (the FinetuneRun), ``report`` (its report.json)."""
    from finetune.config import FinetuneConfig  # lazy: Lightning
    from finetune.pipeline import finetune as run_finetune

    return run_finetune(_root(data), _root(mapper), Path(out), options or FinetuneConfig.preset("cpu", progress=False))


def report(
    run: str | Path | FinetuneResult | FinetuneRun,
    baselines: list[Any] = (),
    tiles: int = 3,
    tsne_per_class: int = 150,
    seed: int = 0,
) -> dict[str, Any]:
    """Rebuild a fine-tuning run's report.md, report.json and figures from its saved outputs, beside the
    ``baselines`` (other runs, e.g. the random-init control and the scratch baseline)."""
    from finetune.report import rebuild  # lazy: matplotlib, torch

    return rebuild(_root(run), [_root(b) for b in baselines], tiles, tsne_per_class, seed)
