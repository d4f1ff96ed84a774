"""Throughput and size on disk of the synthetic city's `default` preset.

    .venv/bin/python bench/bench_synth.py [--preset default] [--segments 8] [--repeat 3] [--workers 2] [--full]

Each run generates ``--segments`` segments into a fresh temporary folder; the median over ``--repeat``
runs gives segments per minute and MB per segment. ``--full`` also generates the whole preset once.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from snapseg.synth import generate, get_preset


def _size_mb(root: Path) -> float:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 1e6


def _run(preset: str, segments: int, workers: int, seed: int) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        out = generate(Path(tmp) / "ds", preset=preset, segments=segments, seed=seed, workers=workers)
        return time.perf_counter() - t, _size_mb(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--segments", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--full", action="store_true", help="also generate the whole preset once")
    args = ap.parse_args()
    cpu = (
        subprocess.run("lscpu | grep 'Model name'", shell=True, capture_output=True, text=True)
        .stdout.split(":")[-1]
        .strip()
    )
    print(f"nproc {os.cpu_count()}, CPU {cpu}, preset {args.preset}, workers {args.workers}")
    spec = get_preset(args.preset)
    for workers in sorted({1, args.workers}):
        runs = [_run(args.preset, args.segments, workers, seed) for seed in range(args.repeat)]
        secs = statistics.median(r[0] for r in runs)
        mb = statistics.median(r[1] for r in runs) / args.segments
        print(
            f"workers {workers}: {args.segments} segments in {secs:.1f} s (median of {args.repeat}) -> "
            f"{60 * args.segments / secs:.1f} segments/min, {mb:.2f} MB/segment; whole preset "
            f"({spec.segments} segments) ~ {spec.segments * secs / args.segments / 60:.1f} min, "
            f"~{spec.segments * mb:.0f} MB"
        )
    if args.full:
        secs, mb = _run(args.preset, spec.segments, args.workers, 0)
        print(
            f"full preset, workers {args.workers}: {spec.segments} segments in {secs:.1f} s "
            f"({60 * spec.segments / secs:.1f} segments/min), {mb:.0f} MB on disk"
        )


if __name__ == "__main__":
    main()
