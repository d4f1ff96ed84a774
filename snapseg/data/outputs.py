"""Output contracts of the stages: what each writes, how to tell it is complete, and how to load it.

The stages write these folders (docs/format.md, pretrain.md, localize.md, finetune.md); the demo, the
report and the Python API (:mod:`snapseg.app.api`) read them through these classes instead of spelling paths.
A folder is **complete** when the file its stage writes last exists (every file is written atomically).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from snapseg.infra.atomic import read_json


@dataclass(frozen=True)
class DatasetFolder:
    """``snapseg synth`` / ``snapseg import``: complete once dataset.json exists (written last)."""

    root: Path

    @property
    def index(self) -> Path:
        return self.root / "dataset.json"

    @property
    def complete(self) -> bool:
        return self.index.is_file()

    def rasters(self) -> list[Path]:
        """The raster files ``snapseg rasterize --data`` wrote (rasters/<segment>/<tile>.npz)."""
        return sorted((self.root / "rasters").glob("*/*.npz"))

    def load(self):

        from .dataset import DatasetReader  # lazy: it imports torch (cameras), and the CLI reads contracts

        return DatasetReader(self.root)


@dataclass(frozen=True)
class TrainingRun:
    """What every training stage's run folder holds (:class:`snapseg.infra.run_lifecycle.RunLifecycle` runs
    it): checkpoints/ (last.ckpt and the stage's others, written atomically), logs/version_<N>/metrics.csv (one
    per attempt: a resume starts version N+1) and tensorboard/."""

    root: Path

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def last_checkpoint(self) -> Path:
        return self.checkpoints / "last.ckpt"

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tensorboard"

    def metrics(self) -> list[dict[str, str]]:
        """Rows of every attempt's metrics.csv, attempt after attempt."""
        logs = sorted(self.logs.glob("version_*/metrics.csv"), key=lambda p: int(p.parent.name.split("_")[1]))
        rows: list[dict[str, str]] = []
        for path in logs:
            with path.open(newline="") as f:
                rows += list(csv.DictReader(f))
        return rows


@dataclass(frozen=True)
class PretrainRun(TrainingRun):
    """``snapseg pretrain``: pretrain.json (settings), mapper.* (best validated) + objective.json, last/ (the
    same, final, written when training ends: the completeness mark), logs/version_<N>/metrics.csv,
    tensorboard/, checkpoints/ (best-<step>.ckpt, last.ckpt), frozen-cache/ (the default folder of the
    frozen backbone units' outputs, :mod:`snapseg.model.frozen_cache`)."""

    @property
    def settings(self) -> Path:
        return self.root / "pretrain.json"

    @property
    def resume_identity(self) -> Path:
        """The settings a resume must match (:class:`snapseg.infra.run_lifecycle.RunLifecycle`)."""
        return self.settings

    @property
    def mapper_weights(self) -> Path:
        return self.root / "mapper.safetensors"

    @property
    def last(self) -> Path:
        """The folder of the final mapper (mapper.*, objective.json)."""
        return self.root / "last"

    @property
    def by_products(self) -> tuple[Path, ...]:
        """What an attempt writes: removed when the folder turns out not started (docs/pretrain.md)."""
        return (
            self.settings,
            self.logs,
            self.tensorboard,
            self.checkpoints,
            self.last,
            self.mapper,
            self.mapper_weights,
            self.objective,
            self.frozen_cache,
        )

    @property
    def frozen_cache(self) -> Path:
        return self.root / "frozen-cache"

    @property
    def mapper(self) -> Path:
        return self.root / "mapper.json"

    @property
    def last_mapper(self) -> Path:
        return self.last / "mapper.json"

    @property
    def objective(self) -> Path:
        """objective.json: the trained objective's scalars (``log_temperature``), read by localization."""
        return self.root / "objective.json"

    @property
    def complete(self) -> bool:
        return self.last_mapper.is_file()


@dataclass(frozen=True)
class LocalizeRun:
    """``snapseg localize``: summary.json, errors.csv, localize.yaml, per-variant folders, figures/
    (the folder is swapped in whole: it exists only complete)."""

    root: Path

    @property
    def summary_file(self) -> Path:
        return self.root / "summary.json"

    @property
    def errors_file(self) -> Path:
        return self.root / "errors.csv"

    @property
    def settings_file(self) -> Path:
        return self.root / "localize.yaml"

    @property
    def poses_crs_file(self) -> Path:
        return self.root / "poses_crs.csv"

    @property
    def figures(self) -> Path:
        return self.root / "figures"

    def variant(self, name: str) -> LocalizeRun:
        """The folder of one summary key ("<solver>-<modality>"): its summary.json and errors.csv."""
        return LocalizeRun(self.root / name)

    @property
    def complete(self) -> bool:
        return self.summary_file.is_file()

    def summary(self) -> dict[str, Any]:
        return read_json(self.summary_file)


@dataclass(frozen=True)
class FinetuneRun(TrainingRun):
    """``snapseg finetune``: report.json is written last; head.*, mapper/ (scratch mode), predictions/,
    features/, figures/, report.md, checkpoints/ (last.ckpt, run.json), logs/, tensorboard/."""

    @property
    def resume_identity(self) -> Path:
        """What last.ckpt must match to be resumed: the options but the runtime ones, the mapper's and the
        train/val rasters' digests (:class:`snapseg.infra.run_lifecycle.RunLifecycle`)."""
        return self.checkpoints / "run.json"

    @property
    def by_products(self) -> tuple[Path, ...]:
        """What training writes: removed when the folder turns out not started."""
        return (self.checkpoints, self.logs, self.tensorboard)

    @property
    def head_file(self) -> Path:
        return self.root / "head.json"

    @property
    def head_weights(self) -> Path:
        return self.root / "head.safetensors"

    @property
    def mapper(self) -> Path:
        """The trained mapper's folder (scratch mode)."""
        return self.root / "mapper"

    @property
    def predictions(self) -> Path:
        return self.root / "predictions"

    @property
    def features(self) -> Path:
        """The default cache of neural maps (features/<split>/<tile>.npz)."""
        return self.root / "features"

    @property
    def figures(self) -> Path:
        return self.root / "figures"

    @property
    def report_markdown(self) -> Path:
        return self.root / "report.md"

    @property
    def report_file(self) -> Path:
        return self.root / "report.json"

    @property
    def complete(self) -> bool:
        return self.report_file.is_file()

    def report(self) -> dict[str, Any]:
        return read_json(self.report_file)

    @property
    def steps(self) -> int:
        """Optimizer steps the finished run trained for."""
        return int(self.report()["steps"])


@dataclass(frozen=True)
class FinetuneSweep:
    """``snapseg finetune --sweep``: one :class:`FinetuneRun` per (mode, fraction) in <mode>_f<fraction>/,
    the shared frozen-map caches features/ (pretrained) and features-<mode>/, sweep.md, figures/ and sweep.json
    (written last)."""

    root: Path

    def run(self, name: str) -> FinetuneRun:
        return FinetuneRun(self.root / name)

    def features(self, mode: str) -> Path:
        return self.root / ("features" if mode == "pretrained" else f"features-{mode}")

    @property
    def figures(self) -> Path:
        return self.root / "figures"

    @property
    def sweep_markdown(self) -> Path:
        return self.root / "sweep.md"

    @property
    def sweep_file(self) -> Path:
        return self.root / "sweep.json"

    @property
    def complete(self) -> bool:
        return self.sweep_file.is_file()
