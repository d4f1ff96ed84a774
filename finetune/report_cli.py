"""`snapseg report`: rebuild a fine-tuning run's metrics, tables and figures from its saved outputs.

The metrics are recomputed from predictions/*.npz alone; report.json keeps its run information and gets
the recomputed numbers. A sweep folder (sweep.json) gets its table and label-efficiency figure rebuilt
from the sub-runs' report.json files.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from snapseg.infra import settings as settings_io
from snapseg.infra.settings import add_settings_arguments


@dataclass
class ReportOptions:
    tiles: int = 4  # tiles shown in the raster and neural-map figures
    tsne_per_class: int = 150  # cells per class sampled for the t-SNE
    seed: int = 0  # seed of the PCA/t-SNE sampling


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, type=Path, help="run folder of `snapseg finetune` (or a --sweep folder)")
    p.add_argument(
        "--baseline",
        nargs="+",
        default=[],
        metavar="RUN",
        help="other run folders to compare against, space- or comma-separated (e.g. the random-init and scratch runs)",
    )
    add_settings_arguments(p, ReportOptions, ReportOptions())


def settings(args: argparse.Namespace) -> ReportOptions:
    return settings_io.resolve(ReportOptions, args, ReportOptions())


def run(args: argparse.Namespace) -> int:
    from .report import headline_text, rebuild  # the report (torch, matplotlib) only when it runs

    o = settings(args)
    run_dir: Path = args.run
    baselines = [Path(b) for item in args.baseline for b in item.split(",") if b]
    report = rebuild(run_dir, baselines, tiles=o.tiles, tsne_per_class=o.tsne_per_class, seed=o.seed)
    if "sweep" in report:
        print(f"rebuilt {run_dir}/sweep.md and figures/label_efficiency.png ({len(report['sweep'])} runs)")
        return 0
    print(f"rebuilt {run_dir}/report.md, report.json and figures/ ({headline_text(report)})")
    return 0
