"""RANSAC + grid refinement vs exhaustive FFT voting at the same pose resolution, on the same maps.

Maps: synthetic matching maps of a random smooth texture (tests/helpers/synthetic_pairs.py) on the paper's
64 x 16 m tile at 0.2 m, a query frustum of SNAP's shape, a known pose per trial, query feature noise.
Resolution: voting uses 0.2 m (the map cell) x 360/R deg with R = 1440 (0.25 deg, the refinement's step)
by default; RANSAC uses N hypotheses + the paper's +-4 m / +-5 deg refinement at 0.2 m / 0.25 deg.

    .venv/bin/python bench/bench_localize.py [--trials 5] [--num-poses 20000] [--rotations 1440]
Prints per-solver median seconds per query, recall at (1 m, 2 deg) and (2.5 m, 5 deg), and the ratio.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from helpers.synthetic_pairs import synthetic_pair  # noqa: E402  (tests/ holds the synthetic matching pairs)
from localize.metrics import recall  # noqa: E402
from localize.solvers import SolverConfig, estimate_pose  # noqa: E402
from snapseg.geo.geometry import Pose2  # noqa: E402
from snapseg.geo.tiles import Tile  # noqa: E402
from snapseg.model import query_grid  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--num-poses", type=int, default=20_000)
    p.add_argument("--rotations", type=int, default=1440)
    p.add_argument("--depth", type=float, default=16.0, help="query frustum depth (m)")
    p.add_argument("--noise", type=float, default=1.0, help="query feature noise (std, features ~ unit)")
    p.add_argument("--dim", type=int, default=32)
    p.add_argument("--log-temperature", type=float, default=3.0)
    a = p.parse_args()

    tile = Tile(0.0, 0.0, 0.0)  # 64 x 16 m at 0.2 m: 80 x 320
    pts = query_grid(a.depth, 72.0, 0.2)
    rng = np.random.default_rng(0)
    solvers = {
        f"ransac {a.num_poses} + refine": SolverConfig(
            "ransac", num_poses=a.num_poses, log_temperature=a.log_temperature
        ),
        f"ransac {a.num_poses // 4} + c2f refine": SolverConfig(
            "ransac", num_poses=a.num_poses // 4, log_temperature=a.log_temperature, coarse_to_fine=True
        ),
        f"voting {a.rotations} rot": SolverConfig("voting", num_rotations=a.rotations, refine=False),
    }
    times = {k: [] for k in solvers}
    errs = {k: ([], []) for k in solvers}
    for trial in range(a.trials):
        # camera on the tile, looking along +-x (most of the frustum over the map), random offsets
        x, y = rng.uniform(-24, 24), rng.uniform(-6, 6)
        yaw = (math.pi / 2 if rng.random() < 0.5 else -math.pi / 2) + rng.uniform(-0.5, 0.5)
        T = Pose2.from_xy_angle(x, y, yaw)
        pair = synthetic_pair(
            tile, T, dim=a.dim, noise=a.noise, query_points=pts, generator=torch.Generator().manual_seed(trial)
        )
        for name, cfg in solvers.items():
            t0 = time.perf_counter()
            res = estimate_pose(pair.query, pair.nmap, cfg, torch.Generator().manual_seed(trial))
            times[name].append(time.perf_counter() - t0)
            dt, dr = res.pose.error(T)
            errs[name][0].append(float(dt))
            errs[name][1].append(float(dr))
            print(
                f"trial {trial} {name}: {times[name][-1]:.2f} s, error {float(dt):.2f} m {float(dr):.2f} deg",
                flush=True,
            )
    print(f"\n{a.trials} queries, {len(pts)} query points, map {tile.shape}, torch threads {torch.get_num_threads()}")
    med = {}
    for name in solvers:
        med[name] = statistics.median(times[name])
        dt, dr = np.array(errs[name][0]), np.array(errs[name][1])
        print(
            f"{name:28s} median {med[name]:7.2f} s/query  recall 1m/2deg {recall(dt, dr, 1, 2):5.1f}%  "
            f"2.5m/5deg {recall(dt, dr, 2.5, 5):5.1f}%  median error {np.median(dt):.2f} m {np.median(dr):.2f} deg"
        )
    names = list(med)
    for name in names[:-1]:
        print(f"voting / {name}: {med[names[-1]] / med[name]:.1f}x")


if __name__ == "__main__":
    main()
