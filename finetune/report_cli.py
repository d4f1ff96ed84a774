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
    from snapseg.errors import InputError

    from .metrics import AGGREGATION
    from .pipeline import metrics_from_predictions, read_json
    from .report import write_report, write_sweep_report

    run_dir: Path = args.run
    if (run_dir / "sweep.json").is_file() and not (run_dir / "report.json").is_file():
        sweep = read_json(run_dir / "sweep.json")
        rows = []
        for r in sweep.get("rows", []):
            rep = read_json(run_dir / r["run"] / "report.json")
            rows.append({**r, "mean_recall": rep["mean_recall"], "mean_iou": rep["mean_iou"],
                         "recall": {k: v["recall"] for k, v in rep["classes"].items()}})
        write_sweep_report(run_dir, rows)
        print(f"rebuilt {run_dir}/sweep.md and figures/label_efficiency.png ({len(rows)} runs)")
        return 0
    old = read_json(run_dir / "report.json")
    if old.get("format") != "snapseg.finetune.report":
        raise InputError(run_dir / "report.json", "not a snapseg fine-tuning report")
    metrics, n = metrics_from_predictions(run_dir / "predictions")
    fresh = metrics.compute()
    report = {**old, "aggregation": AGGREGATION, "num_test_tiles": n, **fresh}
    if any(old.get(k) != report[k] for k in ("classes", "mean_recall", "mean_iou", "num_test_tiles")):
        print("note: report.json differed from its predictions; rewritten from predictions/")
    baselines = [read_json(b / "report.json") for b in args.baseline]
    write_report(run_dir, report, baselines, tiles=args.tiles, tsne_per_class=args.tsne_per_class, seed=args.seed)
    mr = "n/a" if report["mean_recall"] is None else f"{report['mean_recall']:.3f}"
    print(f"rebuilt {run_dir}/report.md, report.json and figures/ (mean recall {mr})")
    return 0
