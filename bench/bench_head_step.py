"""What one fine-tuning head step costs on cached neural maps, by part, and what batching and threads change.

  python bench/bench_head_step.py [--features RUN/features/train] [--steps 6] [--rounds 3] [--results]

The step is the work of `snapseg finetune`'s training step on frozen maps: the batch drawn from the cached
tiles and collated (:class:`finetune.datamodule.CachedTileDataset`, float16 on disk, float32 per item), then
:meth:`finetune.module.SemanticModule.step` (random flips, the paper's two-layer head, the weighted losses),
backward and Adam. ``--features`` is a fine-tuning run's ``features/train`` folder; without it the tiles are
random ones of the `cpu` preset's shape (48 channels, 80 x 320 cells: 16 x 64 m at 0.2 m). For each setting
(torch threads x tiles per batch), interleaved over ``--rounds`` rounds, it times ``--steps`` steps after one
warm-up step and prints the median ms per step and per tile, steps per second, and at the default (2 threads,
4 tiles) the share of each part. Names the CPU. ``--results`` writes bench/results/head_step.json, whose table
docs/benchmarks.md quotes (tests/test_results_quoted.py).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench_frozen_cache import cpu_name  # noqa: E402  (bench/ is the script's folder)

from finetune.datamodule import CachedTileDataset, collate  # noqa: E402
from finetune.features import CachedTile  # noqa: E402
from finetune.head import ClassWeights, HeadConfig, SemanticHead  # noqa: E402
from finetune.module import SemanticModule  # noqa: E402
from snapseg.geo.tiles import Tile  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "head_step.json"
PARTS = ("data", "forward", "backward", "adam")
SETTINGS = ((2, 4), (1, 4), (2, 1), (2, 2), (2, 8))  # (threads, tiles per batch); the default first
SHAPE = (48, 80, 320)  # the cpu preset's neural map of one tile: channels, rows, cols


def random_tiles(n: int, shape: tuple[int, int, int] = SHAPE, seed: int = 0) -> CachedTileDataset:
    """``n`` tiles of random features and labels (half the cells observed, objects at 2 %)."""
    rng = np.random.default_rng(seed)
    c, r, w = shape
    tiles = []
    for i in range(n):
        tiles.append(
            CachedTile(
                key=f"s{i:04d}__left",
                segment=f"s{i:04d}",
                tile_id="left",
                tile=Tile(0.0, 0.0, 0.0, w * 0.2, r * 0.2, 0.2),
                features=rng.standard_normal((c, r, w)).astype(np.float16),
                valid=np.ones((r, w), bool),
                surface=rng.integers(0, 5, (r, w)).astype(np.uint8),
                objects=rng.random((r, w, 5)) < 0.02,
                observed=rng.random((r, w)) < 0.5,
            )
        )
    return CachedTileDataset(tiles)


def time_steps(tiles: CachedTileDataset, threads: int, batch: int, steps: int, seed: int = 0) -> dict[str, float]:
    """Median seconds of each part over ``steps`` head steps (after one warm-up step) at ``threads``, ``batch``."""
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    module = SemanticModule(SemanticHead(HeadConfig(in_dim=tiles.tiles[0].features.shape[0])), ClassWeights.uniform())
    opt = torch.optim.Adam(module.parameters(), lr=1e-3)
    order = torch.randint(len(tiles), (steps + 1, batch), generator=torch.Generator().manual_seed(seed))
    times: dict[str, list[float]] = {k: [] for k in PARTS}
    for i, idx in enumerate(order.tolist()):
        t0 = time.perf_counter()
        b = collate([tiles[j] for j in idx])
        t1 = time.perf_counter()
        loss = module.step(b, flip=True)["total"]
        t2 = time.perf_counter()
        opt.zero_grad()
        loss.backward()
        t3 = time.perf_counter()
        opt.step()
        t4 = time.perf_counter()
        if i:
            for k, a, z in zip(PARTS, (t0, t1, t2, t3), (t1, t2, t3, t4)):
                times[k].append(z - a)
    return {k: statistics.median(v) for k, v in times.items()}


def measure(tiles: CachedTileDataset, steps: int, rounds: int) -> list[dict]:
    """Every setting in each round (interleaved) -> one row per setting, medians over the rounds."""
    runs: dict[tuple[int, int], list[dict[str, float]]] = {s: [] for s in SETTINGS}
    for _ in range(rounds):
        for threads, batch in SETTINGS:
            runs[(threads, batch)].append(time_steps(tiles, threads, batch, steps))
    rows = []
    for (threads, batch), parts in runs.items():
        med = {k: statistics.median(p[k] for p in parts) for k in PARTS}
        step_s = sum(med.values())
        rows.append({"threads": threads, "batch": batch, "step_s": step_s, "tile_s": step_s / batch, "parts_s": med})
    return rows


def table(results: dict) -> str:
    """The results file ({"cpu", "shape", "steps", "rounds", "rows"}) as docs quote it."""
    rows = results["rows"]
    default = rows[0]
    c, r, w = results["shape"]
    lines = [
        f"Head step on cached maps ({c} channels, {r} x {w} cells a tile), {results['cpu']}, median of "
        f"{results['rounds']} interleaved rounds of {results['steps']} steps:",
        "",
        "| torch threads | tiles per step | ms per step | ms per tile | steps per s | tiles per s vs default |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        lines.append(
            f"| {row['threads']} | {row['batch']} | {row['step_s'] * 1000:.0f} | {row['tile_s'] * 1000:.0f} | "
            f"{1 / row['step_s']:.2f} | {default['tile_s'] / row['tile_s']:.2f}x |"
        )
    parts = ", ".join(f"{k} {v / default['step_s']:.0%}" for k, v in default["parts_s"].items())
    lines += ["", f"Parts of the default step ({default['threads']} threads, {default['batch']} tiles): {parts}."]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--features", type=Path, default=None, help="a fine-tuning run's features/train folder")
    p.add_argument("--steps", type=int, default=6, help="timed steps per setting and round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--results", action="store_true", help="write bench/results/head_step.json (docs quote it)")
    args = p.parse_args()
    if args.features is not None:
        paths = sorted(args.features.glob("*.npz"))
        if not paths:
            sys.exit(f"error: {args.features}: no cached tiles (*.npz)")
        tiles = CachedTileDataset.from_files(paths[:16])
    else:
        tiles = random_tiles(16)
    results = {
        "cpu": cpu_name(),
        "shape": list(tiles.tiles[0].features.shape),
        "features": str(args.features) if args.features else "random",
        "steps": args.steps,
        "rounds": args.rounds,
        "rows": measure(tiles, args.steps, args.rounds),
    }
    print(table(results))
    if args.results:
        RESULTS.with_suffix(".tmp").write_text(json.dumps(results, indent=2) + "\n")
        RESULTS.with_suffix(".tmp").replace(RESULTS)
        print(f"written to {RESULTS}")


if __name__ == "__main__":
    main()
