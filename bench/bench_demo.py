"""What `make demo` gives on this machine: wall time, pretraining, localization and fine-tuning beside every
control, in one table that the README and docs quote (bench/results/demo.json).

  python bench/bench_demo.py --out DIR [--seed 0] [--results]     run `snapseg demo --out DIR --seed S`, timed
  python bench/bench_demo.py --demo DIR [--results]               read a finished demo folder

The wall time is the whole command as a user runs it (synthesis included), measured here; a folder read with
--demo gives the sum of its stage times instead, or --wall-s when that run was timed. With --results the row replaces the one of the same city seed
in bench/results/demo.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_frozen_cache import cpu_name  # noqa: E402  (bench/ is the script's folder)

RESULTS = Path(__file__).resolve().parent / "results" / "demo.json"
LOCALIZATION = (
    ("ransac-multi", "multi-modal"),
    ("ransac-streetview", "street view"),
    ("ransac-aerial", "aerial"),
    ("imagenet-ransac-multi", "ImageNet-init control, multi"),
    ("random-ransac-multi", "random-init control, multi"),
    ("chance", "chance"),
)
HEADS = (
    ("pretrained", "pretrained (frozen)"),
    ("imagenet", "ImageNet-init control (frozen)"),
    ("random", "random-init control (frozen)"),
    ("scratch", "scratch baseline (trained end to end)"),
    ("trivial", "trivial constant"),
)


def demo_row(demo: Path, seed: int, wall_s: float | None) -> dict:
    """The demo's headline numbers from DIR/summary.json and its stage reports."""
    s = json.loads((demo / "summary.json").read_text())
    last = s["pretrain"]["validation"][-1]
    best = min(s["pretrain"]["validation"], key=lambda v: v["loss"])
    ft = s["finetune"]  # every head's report, and the trivial constant's
    trained = [m for m in ft if m != "trivial"]
    return {
        "seed": seed,
        "cpu": cpu_name(),
        "minutes": round((wall_s if wall_s is not None else sum(s["stage_seconds"].values())) / 60, 1),
        "stage_seconds": s["stage_seconds"],
        "pretrain": {
            "steps": last["step"],
            "minutes": s["budget"]["stage_training_minutes"]["pretrain"],
            "val_loss": best["loss"],
            "val_loss_chance": best["loss_chance"],
        },
        "localization": {
            k: s["localization"][k]["recall"]["2.5m_5deg"] for k, _ in LOCALIZATION if k in s["localization"]
        },
        "queries": s["localization"]["ransac-multi"]["queries"],
        "finetune": {m: r["headline"] for m, r in ft.items()},
        "head_steps": {m: json.loads((demo / f"finetune-{m}" / "report.json").read_text())["steps"] for m in trained},
    }


def table(row: dict) -> str:
    """One demo row as the README quotes it."""
    p, loc, ft = row["pretrain"], row["localization"], row["finetune"]
    lines = [
        f"`make demo`, city seed {row['seed']}, 2-core {row['cpu']}: {row['minutes']:g} min in all "
        f"(pretraining {p['minutes']:g} min, {p['steps']} steps; each head {row['head_steps']['pretrained']} steps).",
        "",
        f"Pretraining: best val loss {p['val_loss']:.2f} against chance {p['val_loss_chance']:.2f} "
        f"({p['val_loss_chance'] - p['val_loss']:.2f} nats below).",
        "",
        f"| localization at 2.5 m / 5° ({row['queries']} test queries) | recall |",
        "|---|---:|",
        *(
            f"| {label} | {loc[k]:.{1 if loc[k] >= 1 or not loc[k] else 2}f}% |"
            for k, label in LOCALIZATION
            if k in loc
        ),
        "",
        "| semantic head (test tiles) | mean AP | calibrated mean F1 | object F1 within 1 m |",
        "|---|---:|---:|---:|",
        *(
            f"| {label} | {ft[m]['mean_ap']:.3f} | {ft[m]['calibrated_mean_f1']:.3f} | {ft[m]['object_f1_1m']:.3f} |"
            for m, label in HEADS
            if m in ft
        ),
    ]
    return "\n".join(lines) + "\n"


def results_table(results: dict) -> str:
    """The README's current-results table: the default city's row (seed 0) of bench/results/demo.json."""
    return table(results["runs"]["0"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--out", type=Path, help="run `snapseg demo` into this folder")
    g.add_argument("--demo", type=Path, help="a finished demo folder")
    p.add_argument("--seed", type=int, default=0, help="city seed (with --out; a --demo folder's is read)")
    p.add_argument("--wall-s", type=float, default=None, help="with --demo: the measured wall time of that run")
    p.add_argument("--results", action="store_true", help="also write the row into bench/results/demo.json")
    a = p.parse_args()
    wall = a.wall_s
    if a.out is not None:
        t = time.perf_counter()
        cmd = [sys.executable, "-m", "snapseg", "demo", "--out", str(a.out), "--seed", str(a.seed)]
        subprocess.run(cmd, check=True)
        wall = time.perf_counter() - t
    folder = a.out or a.demo
    seed = a.seed if a.out else json.loads((folder / "data" / "dataset.json").read_text()).get("seed", 0)
    row = demo_row(folder, int(seed), wall)
    if a.results:
        old = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {"runs": {}}
        old["runs"][str(row["seed"])] = row
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.with_suffix(".tmp").write_text(json.dumps(old, indent=2, sort_keys=True) + "\n")
        RESULTS.with_suffix(".tmp").replace(RESULTS)
    print(table(row))


if __name__ == "__main__":
    main()
