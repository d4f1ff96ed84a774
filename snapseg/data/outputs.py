"""Output contracts of the stages: what each writes, how to tell it is complete, and how to load it.

The stages write these folders (docs/format.md, pretrain.md, localize.md, finetune.md); the demo, the
report and the Python API (:mod:`snapseg.api`) read them through these classes instead of spelling paths.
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
        from .dataset import DatasetReader

        return DatasetReader(self.root)


@dataclass(frozen=True)
class PretrainRun:
    """``snapseg pretrain``: pretrain.json (settings), mapper.* (best validated), last/mapper.* (final, written
    when training ends: the completeness mark), logs/version_<N>/metrics.csv, checkpoints/."""

    root: Path

    @property
    def settings(self) -> Path:
        return self.root / "pretrain.json"

    @property
    def mapper(self) -> Path:
        return self.root / "mapper.json"

    @property
    def last_mapper(self) -> Path:
        return self.root / "last" / "mapper.json"

    @property
    def complete(self) -> bool:
        return self.last_mapper.is_file()

    def metrics(self) -> list[dict[str, str]]:
        """Rows of every attempt's metrics.csv, attempt after attempt."""
        logs = sorted(
            (self.root / "logs").glob("version_*/metrics.csv"), key=lambda p: int(p.parent.name.split("_")[1])
        )
        rows: list[dict[str, str]] = []
        for path in logs:
            with path.open(newline="") as f:
                rows += list(csv.DictReader(f))
        return rows


@dataclass(frozen=True)
class LocalizeRun:
    """``snapseg localize``: summary.json, errors.csv, localize.yaml, per-variant folders, figures/
    (the folder is swapped in whole: it exists only complete)."""

    root: Path

    @property
    def summary_file(self) -> Path:
        return self.root / "summary.json"

    @property
    def complete(self) -> bool:
        return self.summary_file.is_file()

    def summary(self) -> dict[str, Any]:
        return read_json(self.summary_file)


@dataclass(frozen=True)
class FinetuneRun:
    """``snapseg finetune``: report.json is written last; head.*, predictions/, features/, checkpoints/."""

    root: Path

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
