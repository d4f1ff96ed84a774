"""Pretraining step time of the `cpu` preset with both encoders frozen whole (the preset of 124c407): today's code
against the code before the frozen-prefix cache.

  python bench/bench_frozen_cache.py --data CITY --old-tree DIR [--steps 24] [--rounds 3] [--threads 1]

``DIR`` is a checkout of the code before the cache (e.g. ``git worktree add DIR 124c407``). Each round runs,
interleaved and each in a fresh process, the same seeded sequence of ``--steps`` training steps (the real
objective, backward, gradient clipping and Adam on train-split maps of CITY, drawn by `MapDataset(train=True)`)
twice over, with:

- ``before``: the old tree (frozen BatchNorm statistics drift, the aerial encoder runs when dropout drops it);
- ``uncached``: this tree with no cache (the BatchNorm fix and the dropped aerial plane skipped);
- ``cached``: this tree with an in-memory cache: its first pass computes and stores each frozen prefix
  (``cold``), the second reads them all (``warm``: the steady state of a run once every image was seen).

It prints seconds per step (median over rounds) and the ratios of steps per minute against ``before`` for each
pass, names the CPU, and writes them to bench/results/frozen_cache.json, from which docs/benchmarks.md quotes
its table (tests/test_results_quoted.py checks they agree).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "frozen_cache.json"
MODES = ("before", "uncached", "cached")
FROZEN = 6  # frozen units of both Lite0 encoders: all of them


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown CPU"


def worker(data: Path, steps: int, cached: bool, threads: int) -> dict:
    """Two passes over the same ``steps`` seeded training steps -> seconds per step of each pass."""
    import torch

    from pretrain.config import PretrainConfig
    from pretrain.datamodule import MapDataset
    from pretrain.module import PretrainModule

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = PretrainConfig.preset("cpu")
    # the same settings in both trees: the cpu preset of 124c407, both encoders frozen whole
    cfg.mapper = replace(cfg.mapper, backbone_frozen_stages=FROZEN, aerial_frozen_stages=FROZEN)
    module = PretrainModule(cfg)
    if cached:
        from snapseg.model.frozen_cache import FrozenPrefixCache

        module.mapper.use_frozen_cache(FrozenPrefixCache())
    module.train()
    ds = MapDataset(data, "train", cfg, train=True)
    opt = torch.optim.Adam(module.parameters(), lr=cfg.lr)
    passes = []
    for _ in range(2):
        torch.manual_seed(1)  # the same maps, views, dropout and samples in both passes and every mode
        order = torch.randperm(len(ds))[:steps].tolist()
        t0 = time.perf_counter()
        for i in order:
            loss, _ = module.objective(module.mapper, ds[i], train=True)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(module.parameters(), cfg.grad_clip)
            opt.step()
        passes.append((time.perf_counter() - t0) / steps)
    return {"first_s": passes[0], "second_s": passes[1]}


def run_worker(tree: Path, mode: str, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", mode, "--data", str(args.data)]
    cmd += ["--steps", str(args.steps), "--threads", str(args.threads)]
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(args.threads)}
    out = subprocess.run(cmd, cwd=tree, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def summarize(rounds: list[dict[str, dict]], meta: dict) -> dict:
    """Median seconds per step of each mode and pass, and steps-per-minute ratios against ``before``."""
    med = {m: {p: statistics.median(r[m][p] for r in rounds) for p in ("first_s", "second_s")} for m in MODES}
    base = statistics.median([(r["before"]["first_s"] + r["before"]["second_s"]) / 2 for r in rounds])
    rows = {
        "before": base,
        "uncached": statistics.median([(r["uncached"]["first_s"] + r["uncached"]["second_s"]) / 2 for r in rounds]),
        "cached, cold (first pass)": med["cached"]["first_s"],
        "cached, warm (second pass)": med["cached"]["second_s"],
    }
    return {
        **meta,
        "seconds_per_step": {k: round(v, 3) for k, v in rows.items()},
        "speedup": {k: round(base / v, 2) for k, v in rows.items()},
        "rounds": rounds,
    }


def table(results: dict) -> str:
    """The markdown table docs/benchmarks.md quotes."""
    lines = [
        f"`cpu` preset with both Lite0 encoders frozen whole, {results['steps']} steps x 2 passes, "
        f"{results['threads']} torch thread(s), "
        f"{results['cpu']}, median of {len(results['rounds'])} interleaved rounds:",
        "",
        "| code | s per step | steps per minute vs before |",
        "|---|---:|---:|",
    ]
    for k, v in results["seconds_per_step"].items():
        lines.append(f"| {k} | {v:.3f} | {results['speedup'][k]:.2f}x |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="a dataset folder (the default synthetic city)")
    p.add_argument("--old-tree", type=Path, help="checkout of the code before the cache")
    p.add_argument("--steps", type=int, default=24, help="training steps per pass")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds (median reported)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per worker")
    p.add_argument("--worker", choices=MODES, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.data, args.steps, args.worker == "cached", args.threads)))
        return 0
    if args.old_tree is None:
        p.error("--old-tree is required")
    rounds = []
    for r in range(args.rounds):
        got = {}
        for mode in MODES:
            got[mode] = run_worker(args.old_tree if mode == "before" else ROOT, mode, args)
            print(f"round {r + 1} {mode}: {got[mode]}", flush=True)
        rounds.append(got)
    meta = {"cpu": cpu_name(), "steps": args.steps, "threads": args.threads, "data": args.data.name}
    results = summarize(rounds, meta)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    tmp = RESULTS.with_suffix(".tmp")
    tmp.write_text(json.dumps(results, indent=2) + "\n")
    tmp.replace(RESULTS)
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
