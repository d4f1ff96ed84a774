"""The label-efficiency sweep: :func:`finetune.pipeline.finetune` for every mode at several train fractions
(:class:`snapseg.data.outputs.FinetuneSweep`), tabulated against labelled tiles."""

from __future__ import annotations

from dataclasses import asdict, replace
from pathlib import Path

from snapseg.data.outputs import FinetuneSweep
from snapseg.infra.atomic import write_json
from snapseg.model import NeuralMapper

from .config import MODES, FinetuneConfig
from .pipeline import finetune
from .report import write_sweep_report
from .scoring import SweepRow, sweep_row
from .training import check_mapper_run

SWEEP_FORMAT = "snapseg.finetune.sweep"
SWEEP_VERSION = 1


def sweep_modes(mapper_run: Path) -> tuple[str, ...]:
    """Every mode, less imagenet for a mapper whose backbones started from no weights."""
    weights = NeuralMapper.read_config(check_mapper_run(mapper_run)).has_backbone_weights
    return tuple(m for m in MODES if weights or m != "imagenet")


def sweep(
    data: Path,
    mapper_run: Path,
    out: Path,
    fractions: list[float],
    opts: FinetuneConfig,
    modes: tuple[str, ...] | None = None,
) -> list[SweepRow]:
    """Run :func:`finetune` for every (mode, fraction) into ``out/<mode>_f<fraction>/`` (frozen features
    shared in ``out/features``, ``out/features-<mode>`` for the frozen controls; ``modes`` default:
    :func:`sweep_modes`), then write ``out/sweep.json``. Returns the rows: one per run, then a trivial row per
    fraction (of the fraction's first run: the trivial row depends on the train tiles only through their
    majority surface)."""
    folder = FinetuneSweep(Path(out))
    modes = sweep_modes(mapper_run) if modes is None else modes
    rows, trivial = [], {}
    for mode in modes:
        for f in sorted(fractions):
            name = f"{mode}_f{f:g}"
            result = finetune(
                data,
                mapper_run,
                folder.run(name).root,
                replace(opts, mode=mode, train_fraction=f),
                features_dir=folder.features(mode),
            )
            rows.append(sweep_row(result.report, name))
            trivial.setdefault(f, sweep_row(result.report, name, trivial=True))
    rows += [trivial[f] for f in sorted(trivial)]
    dicts = [asdict(r) for r in rows]
    write_sweep_report(folder.root, dicts)
    write_json(folder.sweep_file, {"format": SWEEP_FORMAT, "version": SWEEP_VERSION, "rows": dicts})
    return rows
