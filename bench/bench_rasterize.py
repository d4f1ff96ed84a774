"""Rasterizer throughput: the CLI end to end and the binning alone, each beside a bare numpy reference.

    python bench/bench_rasterize.py [--points 10000000] [--repeats 3]

The labelled PLY is generated once and cached under /tmp. The bare reference is what any script would
do: open3d read + the tile's cell formula + one np.bincount (no class map, no checks, no output file).
Goal (issue 4): CLI <= 1.5x the bare end-to-end time, binning >= 20M points/s on one core.
"""

from __future__ import annotations

import argparse
import math
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

TILE = dict(cx=12.0, cy=-3.0, yaw=0.35, length=64.0, width=16.0, cell=0.2)


def make_ply(path: Path, n: int) -> Path:
    from snapseg.data.pointio import write_labelled_ply

    if path.exists():
        return path
    rng = np.random.default_rng(0)
    # a 72 x 22 m box around the tile centre: most points inside the 64 x 16 m tile, some outside
    xyz = np.column_stack(
        [rng.uniform(-36, 36, n) + TILE["cx"], rng.uniform(-11, 11, n) + TILE["cy"], rng.uniform(-2, 8, n)]
    )
    write_labelled_ply(path, xyz, rng.integers(0, 15, n))
    return path


def bare_bin(xyz: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """The reference binning: cell formula + one bincount, nothing else."""
    c, s = math.cos(TILE["yaw"]), math.sin(TILE["yaw"])
    rows, cols = round(TILE["width"] / TILE["cell"]), round(TILE["length"] / TILE["cell"])
    dx, dy = xyz[:, 0] - TILE["cx"], xyz[:, 1] - TILE["cy"]
    u = (c * dx + s * dy + TILE["length"] / 2) / TILE["cell"]
    v = (-s * dx + c * dy + TILE["width"] / 2) / TILE["cell"]
    inside = (u >= 0) & (u < cols) & (v >= 0) & (v < rows)
    key = np.where(inside, np.floor(v) * cols + np.floor(u), rows * cols).astype(np.intp) * 16 + labels
    return np.bincount(key, minlength=(rows * cols + 1) * 16)


def bare_end_to_end(path: Path) -> np.ndarray:
    import open3d as o3d

    pcd = o3d.t.io.read_point_cloud(str(path))
    return bare_bin(pcd.point.positions.numpy(), pcd.point["labels"].numpy().reshape(-1))


def median_times(fns, repeats: int) -> list[float]:
    """Median wall time of each function; repeats interleave them so machine load hits both alike."""
    times = [[] for _ in fns]
    for _ in range(repeats):
        for fn, ts in zip(fns, times):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
    return [statistics.median(ts) for ts in times]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=10_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "snapseg_bench")
    a = ap.parse_args()

    from rasterize import bin_points
    from rasterize.cli import run
    from snapseg.app.cli import build_parser
    from snapseg.data.classes import get_class_map
    from snapseg.data.pointio import read_points
    from snapseg.geo.tiles import Tile

    a.cache.mkdir(parents=True, exist_ok=True)
    ply = make_ply(a.cache / f"rasterize_{a.points}.ply", a.points)
    out = a.cache / "bench_raster.npz"
    tile_arg = f"{TILE['cx']},{TILE['cy']},{TILE['yaw']}"
    args = build_parser("rasterize").parse_args(
        ["rasterize", str(ply), "--classes", "snapseg", "--tile", tile_arg, "--out", str(out)]
    )
    n = a.points
    import contextlib
    import io

    def cli():
        with contextlib.redirect_stdout(io.StringIO()):
            assert run(args) == 0

    t_cli, t_bare = median_times([cli, lambda: bare_end_to_end(ply)], a.repeats)

    xyz, labels = read_points(ply)
    ids = get_class_map("snapseg").apply(labels)
    tile = Tile(**TILE)
    labels32 = labels.astype(np.intp)
    t_bin, t_bare_bin = median_times([lambda: bin_points(xyz, ids, tile), lambda: bare_bin(xyz, labels32)], a.repeats)
    # sanity: both binnings count the same in-tile points per cell
    ref = bare_bin(xyz, labels32).reshape(-1, 16)[:-1, :10].reshape(80, 320, 10)
    assert np.array_equal(bin_points(xyz, ids, tile).counts, ref)

    print(f"points: {n:,}  repeats: {a.repeats} (median)")
    print(f"end to end  CLI (read + bin + write): {t_cli:6.3f} s  {n / t_cli / 1e6:6.1f} M points/s")
    print(f"end to end  bare (open3d + bincount): {t_bare:6.3f} s  {n / t_bare / 1e6:6.1f} M points/s")
    print(f"            ratio CLI / bare: {t_cli / t_bare:.2f} (goal <= 1.5)")
    print(f"binning     bin_points:               {t_bin:6.3f} s  {n / t_bin / 1e6:6.1f} M points/s (goal >= 20)")
    print(f"binning     bare (formula + bincount): {t_bare_bin:5.3f} s  {n / t_bare_bin / 1e6:6.1f} M points/s")
    print(f"            ratio bin_points / bare: {t_bin / t_bare_bin:.2f}")


if __name__ == "__main__":
    main()
