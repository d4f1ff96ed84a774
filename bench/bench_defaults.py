"""Each stage's default command on the synthetic city: wall time and headline result (issue 25, item 4).

    python bench/bench_defaults.py [--preset tiny|default] [--keep DIR] [--workers 2]

Builds the city (``snapseg synth --preset P``) in a temporary folder (or ``--keep DIR``), then runs, with no
other flags than the paths:

    snapseg rasterize --data city
    snapseg pretrain --data city --out run                  # --preset cpu: 5 minutes, at most 2000 steps
    snapseg localize --data city --mapper run --out loc     # --preset cpu: 5k poses, coarse-to-fine
    snapseg finetune --data city --mapper run --out ft      # --preset cpu: 3 minutes, at most 1000 steps

Each command runs as ``python -m snapseg.app.cli`` from this checkout. Prints a table: stage, wall seconds and
its result (pretraining: last validation loss vs its chance level; localization: R@2.5m/5deg per variant
with the chance row; fine-tuning: mean AP / calibrated mean F1 / mean recall with the trivial row).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def snapseg(*argv: str) -> float:
    """Run ``snapseg ARGV`` from this checkout; its wall seconds (a failure stops the benchmark)."""
    print("$ snapseg " + " ".join(argv), flush=True)
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "snapseg.app.cli", *argv], cwd=ROOT, check=True)
    return time.perf_counter() - t


def pretrain_result(run: Path) -> str:
    from snapseg.data.outputs import PretrainRun

    rows = [r for r in PretrainRun(run).metrics() if r.get("val/loss")]
    if not rows:
        return "no validation"
    last = rows[-1]
    loss, chance = float(last["val/loss"]), float(last["val/loss_chance"])
    return f"val loss {loss:.2f} at step {last['step']} (chance {chance:.2f})"


def localize_result(out: Path) -> str:
    from snapseg.data.outputs import LocalizeRun

    s = LocalizeRun(out).summary()
    parts = [f"{k} {v['recall']['2.5m_5deg']:.2f}%" for k, v in sorted(s.items())]
    first = next(v for k, v in s.items() if k != "chance")
    return f"R@2.5m/5deg, {first['queries']} queries, {first['seconds_per_query']:.2f} s/query: " + ", ".join(parts)


def finetune_result(out: Path) -> str:
    from snapseg.data.outputs import FinetuneRun

    rep = FinetuneRun(out).report()
    h, t = rep["headline"], rep["trivial"]["headline"]
    row = lambda d: f"{d['mean_ap']:.3f} / {d['calibrated_mean_f1']:.3f} / {d['mean_recall']:.3f}"  # noqa: E731
    return f"{rep['steps']} steps; AP / F1 / recall {row(h)} (trivial {row(t)})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny", choices=["tiny", "default"], help="synthetic city preset")
    ap.add_argument("--keep", type=Path, default=None, help="work folder to keep (default: a temporary one)")
    ap.add_argument("--workers", type=int, default=2, help="synth workers")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        city, run, loc, ft = (str(work / n) for n in ("city", "run", "loc", "ft"))
        rows = [("synth", snapseg("synth", "--out", city, "--preset", args.preset, "--workers", str(args.workers)), "")]
        rows.append(("rasterize", snapseg("rasterize", "--data", city), ""))
        rows.append(("pretrain", snapseg("pretrain", "--data", city, "--out", run), pretrain_result(Path(run))))
        t = snapseg("localize", "--data", city, "--mapper", run, "--out", loc)
        rows.append(("localize", t, localize_result(Path(loc))))
        t = snapseg("finetune", "--data", city, "--mapper", run, "--out", ft)
        rows.append(("finetune", t, finetune_result(Path(ft))))
    print(f"\ncity preset {args.preset}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}")
    print("| stage | wall time | result |\n|---|---|---|")
    for name, sec, res in rows:
        print(f"| {name} | {sec / 60:.1f} min ({sec:.0f} s) | {res} |")


if __name__ == "__main__":
    main()
