"""Ablations of the ground-level encoder (the paper's appendix table), trained for the same CPU budget each.

  python bench/bench_ablations.py --data CITY --out OUT [--steps 100 | --minutes 2] [--variants snap ...]
                                  [--max-queries 32] [--val-every 50] [--seed 0]

Every variant of snapseg.model.config.ABLATIONS (SNAP itself, (a) fixed-height plane 2.5 m below the
camera, (b) no monocular occupancy, (c) no multi-view variance (nor occupancy), (d) ray MLP, and mean
instead of max vertical pooling) trains the `cpu` preset with ground-level inputs only (as the paper's
ablation: StreetView-only) through the code of `snapseg pretrain` (pretrain.train.train: the preset's
schedule, validation every --val-every steps, export of the best-validated mapper) for the same budget:
--steps N identical optimizer steps (the paper's protocol; the schedule ends at N), or --minutes M of wall time
each (`--max-minutes M`; on a machine shared with other jobs this measures the load as much as the variant).
The process CPU seconds of each training are recorded either way. Then it localizes an evenly spread subset of the
test split's queries with `snapseg localize` (localize.run.localize: RANSAC 5k + coarse-to-fine
refinement, streetview maps). The SNAP row also runs the frozen random-init control; the chance row is the
expected recall of poses drawn uniformly on the tile. Printed: a markdown table of steps, CPU s/step (the
training's process CPU seconds over its steps: start-up and validations included), best val
loss and the val point rank there (0.5 = chance), recall at (1 m, 2 deg), (2.5 m, 5 deg), (5 m, 10 deg) and AUC at (2.5 m, 5 deg), (5 m, 10 deg); OUT
keeps each run folder, its localize/ folder and results.jsonl (one JSON line per row).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pretrain.config import PretrainConfig  # noqa: E402
from snapseg.model.config import ABLATIONS  # noqa: E402

LABELS = {
    "snap": "SNAP (streetview only)",
    "fixed_plane": "(a) fixed-height plane 2.5 m",
    "no_occupancy": "(b) no monocular occupancy",
    "no_variance": "(c) no variance, no occupancy",
    "ray_mlp": "(d) ray MLP",
    "mean_pooling": "mean vertical pooling",
}
RECALLS = ("1m_2deg", "2.5m_5deg", "5m_10deg")
AUCS = ("2.5m_5deg", "5m_10deg")


def config_of(name: str, val_every: int, seed: int, preset: str = "cpu", steps: int | None = None) -> PretrainConfig:
    cfg = PretrainConfig.preset(preset, val_every_steps=val_every, seed=seed)
    if steps is not None:
        cfg = replace(cfg, max_steps=steps)
    return replace(cfg, mapper=replace(cfg.mapper, modalities=["streetview"], **ABLATIONS[name]))


def best_val_loss(run: Path) -> tuple[float, int, float]:
    """(lowest val/loss, its step, val/point_rank there) over the run's validations (nan, -1, nan without any)."""
    best = (math.nan, -1, math.nan)
    for f in sorted(run.glob("logs/version_*/metrics.csv")):
        for row in csv.DictReader(f.open()):
            v = row.get("val/loss", "")
            if v and (math.isnan(best[0]) or float(v) < best[0]):
                best = (float(v), int(row["step"]), float(row.get("val/point_rank") or "nan"))
    return best


def run_variant(name: str, args) -> list[dict]:
    from localize.config import LocalizeConfig
    from localize.run import localize
    from pretrain.train import train

    run = args.out / name
    cfg = config_of(name, args.val_every, args.seed, args.preset, None if args.minutes else args.steps)
    t0, c0 = time.perf_counter(), time.process_time()
    trainer = train(args.data, run, cfg, max_minutes=args.minutes, progress=False).trainer
    train_s, train_cpu = time.perf_counter() - t0, time.process_time() - c0
    steps = int(trainer.global_step)
    loss, loss_step, rank = best_val_loss(run)
    opts = LocalizeConfig(
        solvers=["ransac"],
        modalities=["streetview"],
        num_poses=args.num_poses,
        coarse_to_fine=True,
        split=args.split,
        max_queries=args.max_queries,
        random_control=name == "snap",
        chance_draws=1000 if name == "snap" else 0,
        figures=0,
        seed=args.seed,
    )
    t0 = time.perf_counter()
    res = localize(args.data, run, run / "localize", opts, progress=False)
    loc_s = time.perf_counter() - t0
    rows = []
    for key, s in res.summaries.items():
        label = {
            "ransac-streetview": LABELS[name],
            "random-ransac-streetview": "frozen random-init mapper",
            "chance": "chance (uniform poses on the tile)",
        }[key]
        trained = key == "ransac-streetview"
        rows.append(
            {
                "variant": name if trained else key,
                "label": label,
                "minutes": args.minutes,
                "steps": steps if trained else None,
                "s_per_step": round(train_s / max(steps, 1), 3) if trained else None,
                "cpu_s_per_step": round(train_cpu / max(steps, 1), 3) if trained else None,
                "train_wall_s": round(train_s, 1) if trained else None,
                "best_val_loss": round(loss, 3) if trained else None,
                "best_val_step": loss_step if trained else None,
                "val_point_rank": round(rank, 3) if trained else None,
                "queries": s["queries"],
                "recall": {k: s["recall"][k] for k in RECALLS},
                "auc": {k: s["auc"][k] for k in AUCS},
                "localize_seconds": round(loc_s, 1),
            }
        )
    return rows


def table(rows: list[dict]) -> str:
    fmt = lambda v, d=1: "" if v is None else f"{v:.{d}f}"  # noqa: E731
    out = [
        "| variant | steps | CPU s/step | best val loss | val point rank | R@1m/2° | R@2.5m/5° | R@5m/10° | AUC 2.5m/5° | AUC 5m/10° |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        out.append(
            f"| {r['label']} | {r['steps'] if r['steps'] is not None else ''} | {fmt(r['cpu_s_per_step'], 2)} | "
            f"{fmt(r['best_val_loss'], 2)} | {fmt(r['val_point_rank'], 3)} | "
            + " | ".join(fmt(r["recall"][k], 1 if r["variant"] != "chance" else 2) for k in RECALLS)
            + " | "
            + " | ".join(fmt(r["auc"][k], 1 if r["variant"] != "chance" else 2) for k in AUCS)
            + " |"
        )
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="dataset folder (e.g. the demo city)")
    p.add_argument("--out", type=Path, required=True, help="folder for the runs (one sub-folder per variant)")
    p.add_argument("--steps", type=int, default=100, help="optimizer steps per variant (the schedule's length)")
    p.add_argument("--minutes", type=float, default=None, help="a wall-time budget per variant instead of --steps")
    p.add_argument("--variants", nargs="*", default=list(ABLATIONS), choices=list(ABLATIONS))
    p.add_argument("--max-queries", type=int, default=32, help="evenly spread test queries localized per variant")
    p.add_argument("--val-every", type=int, default=50, help="validation interval in steps (the best is exported)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default="cpu", help="pretraining preset (tiny: a smoke test)")
    p.add_argument("--split", default="test", help="split whose queries are localized")
    p.add_argument("--num-poses", type=int, default=5000, help="RANSAC hypotheses per query")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    for name in args.variants:
        if (args.out / name).exists():
            sys.exit(f"{args.out / name} exists: use a fresh --out")
        new = run_variant(name, args)
        rows.extend(new)
        with open(args.out / "results.jsonl", "a") as f:
            for r in new:
                f.write(json.dumps(r) + "\n")
        print("\n".join(table(new).splitlines()[2:]), flush=True)
    order = [r for r in rows if r["variant"] in ABLATIONS] + [r for r in rows if r["variant"] not in ABLATIONS]
    budget = f"{args.minutes:g} min" if args.minutes else f"{args.steps} steps"
    print(f"\n{budget} per variant, {order[0]['queries'] if order else 0} test queries\n")
    print(table(order))


if __name__ == "__main__":
    main()
