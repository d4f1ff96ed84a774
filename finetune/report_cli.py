"""`snapseg report`: rebuild a fine-tuning run's metrics, tables and figures from its saved outputs.

The metrics are recomputed from predictions/*.npz alone; report.json keeps its run information and gets
the recomputed numbers. A sweep folder (sweep.json) gets its table and label-efficiency figure rebuilt
from the sub-runs' report.json files.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, type=Path, help="run folder of `snapseg finetune` (or a --sweep folder)")
    p.add_argument("--baseline", type=Path, nargs="+", default=[],
                   help="other run folders to compare against (e.g. the --random-init and --from-scratch runs)")
    p.add_argument("--tiles", type=int, default=3, help="tiles shown in the raster and neural-map figures")
    p.add_argument("--tsne-per-class", type=int, default=150, help="cells per class sampled for the t-SNE")
    p.add_argument("--seed", type=int, default=0, help="seed of the PCA/t-SNE sampling")


def run(args: argparse.Namespace) -> int:
    from .report import rebuild

    run_dir: Path = args.run
    report = rebuild(run_dir, args.baseline, tiles=args.tiles, tsne_per_class=args.tsne_per_class, seed=args.seed)
    if "sweep" in report:
        print(f"rebuilt {run_dir}/sweep.md and figures/label_efficiency.png ({len(report['sweep'])} runs)")
        return 0
    mr = "n/a" if report["mean_recall"] is None else f"{report['mean_recall']:.3f}"
    print(f"rebuilt {run_dir}/report.md, report.json and figures/ (mean recall {mr})")
    return 0
