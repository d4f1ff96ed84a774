"""Peak memory and time of exhaustive voting (localize.voting) on one default-size tile, before/after chunking.

Tile: the paper's 64 x 16 m at 0.2 m (80 x 320 cells), Cm = 32 matching channels (the `cpu` and paper
presets), SNAP's 16 m / 72 deg query frustum at 0.2 m (4,652 points, a 202 x 202 template), a synthetic
matching pair (tests/helpers/synthetic_pairs.py). "after" = ``exhaustive_voting`` (templates streamed
``chunk`` rotations at a time); "before" = the former all-at-once algorithm, the reference copy
``voting_all_at_once`` of tests/helpers/voting_reference.py (tested equal to the new one).

Each measurement runs in a fresh child process: peak = the child's VmHWM (peak RSS) after the call, and
"above base" = that minus its RSS just before the call (Python, torch and the inputs). VmHWM rather than
ru_maxrss, which Linux carries over from the forking parent across exec. Time: wall seconds of the call and
its CPU seconds (user + sys, less sensitive to other jobs on a shared machine); before/after children are
interleaved. "before" runs are skipped when their templates alone (all R, their rot90 copies and the
concatenation: 2.25 R x Cm x S^2 float32) are estimated above --max-gb.

    .venv/bin/python bench/bench_voting_memory.py [--rotations 360 1440] [--chunk 8] [--repeats 3]
                                                  [--sweep 1 2 4 8 16 32] [--sweep-rotations 360]
Prints per run: median peak RSS, above base, wall and CPU seconds (of --repeats children), and the ratios
before/after; then the chunk sweep of the new algorithm.
"""

from __future__ import annotations

import argparse
import json
import re
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CM, TEMPLATE = 32, 202  # matching channels, template size of the 16 m / 72 deg query at 0.2 m


def _status_kb(field: str) -> int:
    return int(re.search(rf"{field}:\s*(\d+) kB", Path("/proc/self/status").read_text()).group(1))


def child(algorithm: str, num_rotations: int, chunk: int) -> None:
    """One voting call on the default tile; prints {"peak", "base", "seconds", "cpu"} (bytes, s) as JSON."""
    sys.path[:0] = [str(ROOT), str(ROOT / "tests")]
    import torch

    from helpers.synthetic_pairs import synthetic_pair
    from helpers.voting_reference import voting_all_at_once
    from localize.voting import exhaustive_voting
    from snapseg.geo.geometry import Pose2
    from snapseg.geo.tiles import Tile
    from snapseg.model import query_grid

    tile = Tile(0.0, 0.0, 0.0)  # 64 x 16 m at 0.2 m: 80 x 320
    pair = synthetic_pair(
        tile,
        Pose2.from_xy_angle(3.0, 1.0, 1.3),
        dim=CM,
        noise=1.0,
        query_points=query_grid(16.0, 72.0, 0.2),
        generator=torch.Generator().manual_seed(0),
    )
    vote = exhaustive_voting if algorithm == "after" else voting_all_at_once
    q, m = pair.query, pair.nmap
    cpu = lambda: sum(resource.getrusage(resource.RUSAGE_SELF)[:2])  # noqa: E731  user + sys
    base = _status_kb("VmRSS")
    t0, c0 = time.perf_counter(), cpu()
    with torch.no_grad():
        vote(q.points, q.matching, q.valid, m.matching, m.valid, tile, num_rotations, chunk=chunk)
    seconds, cpu_s = time.perf_counter() - t0, cpu() - c0
    print(json.dumps({"peak": _status_kb("VmHWM") * 1024, "base": base * 1024, "seconds": seconds, "cpu": cpu_s}))


def run_child(algorithm: str, num_rotations: int, chunk: int) -> dict[str, float]:
    """One fresh child: {"peak", "base" (bytes), "seconds", "cpu" (s)}."""
    out = subprocess.run(
        [sys.executable, __file__, "--child", algorithm, str(num_rotations), str(chunk)],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def medians(runs: list[dict[str, float]]) -> dict[str, float]:
    """Medians over children of peak RSS, peak above the pre-call RSS (bytes), wall and CPU seconds."""
    med = lambda f: statistics.median(f(r) for r in runs)  # noqa: E731
    return {
        "peak": med(lambda r: r["peak"]),
        "above": med(lambda r: r["peak"] - r["base"]),
        "seconds": med(lambda r: r["seconds"]),
        "cpu": med(lambda r: r["cpu"]),
    }


def line(label: str, m: dict[str, float]) -> str:
    return (
        f"{label}: peak {m['peak'] / 1e9:6.2f} GB  above base {m['above'] / 1e9:6.2f} GB  "
        f"{m['seconds']:6.1f} s wall  {m['cpu']:6.1f} s CPU"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--child", nargs=3, metavar=("ALGORITHM", "R", "CHUNK"), help=argparse.SUPPRESS)
    p.add_argument("--rotations", type=int, nargs="+", default=[360, 1440])
    p.add_argument("--chunk", type=int, default=8, help="rotations correlated at a time (both algorithms)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--max-gb",
        type=float,
        default=12.0,
        help="skip 'before' runs whose templates alone are estimated above this (GB)",
    )
    p.add_argument("--sweep", type=int, nargs="*", default=[1, 2, 4, 8, 16, 32], help="chunks of the 'after' sweep")
    p.add_argument("--sweep-rotations", type=int, default=360)
    a = p.parse_args()
    if a.child:
        child(a.child[0], int(a.child[1]), int(a.child[2]))
        return

    print(
        f"tile 80 x 320 cells, Cm {CM}, template {TEMPLATE} x {TEMPLATE}, chunk {a.chunk}, "
        f"median of {a.repeats} child processes"
    )
    for r in a.rotations:
        estimate = 2.25 * r * CM * TEMPLATE**2 * 4
        run_before = estimate <= a.max_gb * 1e9
        runs: dict[str, list] = {"after": [], "before": []}
        for _ in range(a.repeats):
            for algorithm in ("after", "before") if run_before else ("after",):
                runs[algorithm].append(run_child(algorithm, r, a.chunk))
        after = medians(runs["after"])
        print(line(f"R {r:5d} after ", after), flush=True)
        if not run_before:
            print(f"R {r:5d} before: skipped, estimated {estimate / 1e9:.1f} GB above base > --max-gb {a.max_gb}")
            continue
        before = medians(runs["before"])
        print(line(f"R {r:5d} before", before))
        print(
            f"R {r:5d} before / after: peak {before['peak'] / after['peak']:.2f}x, above base "
            f"{before['above'] / after['above']:.2f}x, wall {before['seconds'] / after['seconds']:.2f}x, "
            f"CPU {before['cpu'] / after['cpu']:.2f}x",
            flush=True,
        )
    sweep: dict[int, list] = {c: [] for c in a.sweep}
    for _ in range(a.repeats):
        for c in a.sweep:
            sweep[c].append(run_child("after", a.sweep_rotations, c))
    for c, runs_c in sweep.items():
        print(line(f"sweep R {a.sweep_rotations} chunk {c:3d}", medians(runs_c)))


if __name__ == "__main__":
    main()
