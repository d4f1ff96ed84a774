"""CLI start-up time: `snapseg --help` and `snapseg <command> --help`, in fresh processes.

    python bench/bench_cli_startup.py                                   # this checkout
    python bench/bench_cli_startup.py --tree /path/to/old/checkout      # also another source tree, as a ratio

Each command runs ``--repeats`` times per tree, interleaved across trees so that machine load hits them alike;
the figure is the median wall time. The ratio column is each tree's median over the first tree's.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ([], ["localize"], ["rasterize"], ["finetune"], ["pretrain"])


def once(tree: Path, command: list[str]) -> float:
    code = "import sys; from snapseg.app.cli import main; sys.exit(main())"
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", code, *command, "--help"], cwd=tree, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tree", type=Path, action="append", default=[], help="another source tree to time")
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args()
    trees = [ROOT, *args.tree]
    print(f"{'command':<28}" + "".join(f"{t.name[:18]:>20}" for t in trees) + "   ratio")
    for command in COMMANDS:
        times: dict[Path, list[float]] = {t: [] for t in trees}
        for _ in range(args.repeats):
            for t in trees:
                times[t].append(once(t, command))
        med = [statistics.median(times[t]) for t in trees]
        label = "snapseg " + " ".join([*command, "--help"])
        ratios = " ".join(f"{m / med[0]:.2f}" for m in med[1:])
        print(f"{label:<28}" + "".join(f"{m:>19.2f}s" for m in med) + f"   {ratios}")


if __name__ == "__main__":
    main()
