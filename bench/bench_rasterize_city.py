"""City-scale rasterization: `snapseg rasterize INPUT... --tiles` on a LAZ collection against bare LAZ decoding.

    python bench/bench_rasterize_city.py [--points 50000000] [--small 10000000] [--tiles 1000] [--repeat 3]
                                         [--work DIR] [--tree ROOT]

Generates (once, cached under --work) a LAZ collection per size: a 2 x 2 km city with a street grid rotated
by 0.3 rad, 16 files as 4 x 4 spatial blocks (points in random order inside a file: every chunk touches
every tile of its block), ASPRS classes (11 road on the streets, 6 building blocks, 5 trees, 2 ground), and
--tiles 64 x 16 m tiles along the streets (one tile list for both sizes). Measures, each in its own
subprocess, in --repeat rounds of all runs (medians reported; ratios taken within a round, so that a shared
machine's load hits both sides alike): wall and CPU time (user + sys of the run and all its workers), peak
RSS of the largest process (getrusage(RUSAGE_CHILDREN)), and the peak of the whole tree sampled every
0.2 s, as summed RSS (shared pages counted once per process) and as summed PSS (shared pages split between
the processes: what the tree really holds). Runs:
  - bare decode: laspy + lazrs chunked reads of x, y, z, classification of every file, one process, with
    laspy's default (parallel, rayon) lazrs backend and with the single-threaded one, decompressing every
    LAZ layer; and the parallel one decompressing only the layers the CLI decodes (x/y, z, classification);
  - the CLI end to end with --workers 1 and 2 (ratio to the parallel bare decode's points/s);
  - at --small: --scheduler local (dask LocalCluster, 2 workers) against --workers 2 (same outputs,
    overhead), and 5 tiles checked cell for cell against bin_points on all points.
Outputs are compared by one hash over every NPZ's arrays and index.geojson. The load average before each
run is recorded: the machine may be shared. --tree runs another checkout's CLI (e.g. an older commit,
for before/after numbers on the same machine and data).
Targets (issue 15): end to end >= 0.7x bare decode; peak RSS <= 1.5 GB at 50M and flat from 10M to 50M.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SIDE, BLOCKS, STREET_EVERY, ROT = 2000.0, 4, 250.0, 0.3
X0, Y0 = 150_000.0, 450_000.0  # somewhere in EPSG:28992 (Amersfoort / RD New)


def _rot(xy: np.ndarray) -> np.ndarray:
    c, s = math.cos(ROT), math.sin(ROT)
    return np.column_stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]])


def street_lines() -> list[np.ndarray]:
    """Street centrelines (world xy (2, 2) each): a grid every STREET_EVERY m, rotated about the centre."""
    h = SIDE / 2
    lines = []
    for a in np.arange(-h + STREET_EVERY / 2, h, STREET_EVERY):
        for seg in (np.array([[-h, a], [h, a]]), np.array([[a, -h], [a, h]])):
            lines.append(_rot(seg * 0.8) + [X0 + h, Y0 + h])  # inside the city, away from its edge
    return lines


def write_tiles(path: Path, n: int) -> None:
    from rasterize.stream.tiles_along import tiles_along_lines
    from rasterize.stream.tiles_list import write_tiles_csv

    lines = street_lines()
    total = sum(float(np.hypot(*(ln[1] - ln[0]))) for ln in lines)
    geo = path.with_suffix(".geojson")
    geo.write_text(
        json.dumps(
            {
                "type": "FeatureCollection",
                "features": [
                    {
                        "type": "Feature",
                        "properties": {},
                        "geometry": {"type": "LineString", "coordinates": ln.tolist()},
                    }
                    for ln in lines
                ],
            }
        )
    )
    tiles = tiles_along_lines(geo, total / n * 0.999)[:n]
    write_tiles_csv(path, tiles)


def _points(rng: np.random.Generator, n: int, bx: int, by: int) -> tuple[np.ndarray, np.ndarray]:
    """n labelled points of block (bx, by): half near streets (road), the rest ground / building / tree."""
    size = SIDE / BLOCKS
    lo = np.array([X0 + bx * size, Y0 + by * size])
    xy = lo + rng.uniform(0, size, (n, 2))
    # street frame coordinates (unrotated city frame centred on the city)
    c, s = math.cos(ROT), math.sin(ROT)
    d = xy - [X0 + SIDE / 2, Y0 + SIDE / 2]
    u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    pick = rng.random(n) < 0.5  # half the points are pulled onto the nearest street (within 8 m)
    along_u = rng.random(n) < 0.5
    snap = lambda w: (
        np.round((w - STREET_EVERY / 2) / STREET_EVERY) * STREET_EVERY
        + STREET_EVERY / 2  # noqa: E731
        + rng.uniform(-8, 8, n)
    )
    v = np.where(pick & along_u, snap(v), v)
    u = np.where(pick & ~along_u, snap(u), u)
    xy = np.column_stack([c * u - s * v, s * u + c * v]) + [X0 + SIDE / 2, Y0 + SIDE / 2]
    xy = np.clip(xy, lo, lo + size - 1e-3)
    cls = np.where(pick, 11, rng.choice(np.array([2, 6, 6, 5, 5, 1], np.uint8), n)).astype(np.uint8)
    z = np.where(cls == 6, rng.uniform(3, 20, n), np.where(cls == 5, rng.uniform(1, 12, n), rng.normal(0, 0.05, n)))
    return np.column_stack([xy, z]), cls


def make_collection(folder: Path, n: int) -> list[Path]:
    """16 LAZ files (4 x 4 blocks) of n points together, written in 1M-point batches."""
    import laspy
    import pyproj

    done = folder / "done.json"
    files = [folder / f"block_{bx}_{by}.laz" for by in range(BLOCKS) for bx in range(BLOCKS)]
    if done.exists() and json.loads(done.read_text()).get("points") == n:
        return files
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    per = n // len(files)
    for f in files:
        bx, by = map(int, f.stem.split("_")[1:])
        h = laspy.LasHeader(point_format=6, version="1.4")
        h.scales, h.offsets = [0.001] * 3, [X0, Y0, 0.0]
        h.add_crs(pyproj.CRS("EPSG:28992"))
        with laspy.open(f, mode="w", header=h) as w:
            left = per + (n - per * len(files) if f == files[-1] else 0)
            while left:
                m = min(left, 1_000_000)
                xyz, cls = _points(rng, m, bx, by)
                rec = laspy.ScaleAwarePointRecord.zeros(m, header=h)
                rec.x, rec.y, rec.z, rec.classification = xyz[:, 0], xyz[:, 1], xyz[:, 2], cls
                w.write_points(rec)
                left -= m
    done.write_text(json.dumps({"points": n}))
    return files


# --- measurements in subprocesses ----------------------------------------------------------------------
BARE = r"""
import sys, time, laspy, numpy as np
backend = {"parallel": laspy.LazBackend.LazrsParallel, "single": laspy.LazBackend.Lazrs}[sys.argv[1]]
sel = laspy.DecompressionSelection
layers = {"all": sel.all(), "xyzc": sel.XY_RETURNS_CHANNEL | sel.Z | sel.CLASSIFICATION}[sys.argv[2]]
t = time.perf_counter(); n = 0
for path in sys.argv[3:]:
    with laspy.open(path, laz_backend=backend, decompression_selection=layers) as f:
        for p in f.chunk_iterator(1_000_000):
            x, y, z, c = np.asarray(p.x), np.asarray(p.y), np.asarray(p.z), np.asarray(p.classification)
            n += len(x)
print(n, time.perf_counter() - t)
"""

RUNNER = r"""
import json, os, resource, subprocess, sys, time
cmd, cwd = json.loads(sys.argv[1]), sys.argv[2]
t = time.perf_counter()
proc = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
wall = time.perf_counter() - t
ru = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"rc": proc.returncode, "wall": wall, "cpu": ru.ru_utime + ru.ru_stime,
                  "maxrss_mb": ru.ru_maxrss / 1024, "out": proc.stdout[-2000:], "err": proc.stderr[-2000:]}))
"""


def _tree_mb(root: int) -> tuple[float, float]:
    """(summed RSS, summed PSS) in MB of process ``root`` and all its descendants (from /proc)."""
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d))
    rss = pss = 0
    todo = [root]
    while todo:
        pid = todo.pop()
        todo += kids.get(pid, [])
        try:
            for line in open(f"/proc/{pid}/smaps_rollup"):
                if line.startswith("Rss:"):
                    rss += int(line.split()[1])
                elif line.startswith("Pss:"):
                    pss += int(line.split()[1])
        except OSError:
            pass
    return rss / 1024, pss / 1024


def _load() -> float:
    return float(open("/proc/loadavg").read().split()[0])


def measure(cmd: list[str], cwd: Path = ROOT) -> dict:
    """Run ``cmd`` (in ``cwd``) as the child of a fresh runner process: wall and CPU time, peak RSS of its
    largest process (RUSAGE_CHILDREN of the runner) and the peak summed RSS / PSS of the whole tree."""
    load = _load()
    proc = subprocess.Popen(
        [sys.executable, "-c", RUNNER, json.dumps(cmd), str(cwd)],
        stdout=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(cwd), OMP_NUM_THREADS="1"),
    )
    peak = [0.0, 0.0]

    def sample():
        while proc.poll() is None:
            rss, pss = _tree_mb(proc.pid)
            peak[0], peak[1] = max(peak[0], rss), max(peak[1], pss)
            time.sleep(0.2)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    out, _ = proc.communicate()
    th.join()
    res = json.loads(out)
    res["tree_rss_mb"], res["tree_pss_mb"], res["load"] = peak[0], peak[1], load
    if res["rc"] != 0:
        raise SystemExit(f"{cmd} failed ({res['rc']}):\n{res['err']}")
    return res


def cli(files: list[Path], tiles: Path, out: Path, *extra: str) -> list[str]:
    shutil.rmtree(out, ignore_errors=True)
    return [
        sys.executable,
        "-m",
        "snapseg",
        "rasterize",
        *map(str, files),
        "--classes",
        "asprs",
        "--tiles",
        str(tiles),
        "--out",
        str(out),
        *extra,
    ]


def outputs_hash(out: Path) -> str:
    """sha256 over every NPZ's arrays (sorted by file and array name: name, dtype, shape, bytes) and the
    bytes of index.geojson: equal hashes = the same rasters and index, whatever the zip container."""
    import hashlib

    h = hashlib.sha256()
    for path in sorted(out.glob("*.npz")):
        h.update(path.name.encode())
        with np.load(path) as z:
            for name in sorted(z.files):
                a = z[name]
                h.update(f"{name}{a.dtype.str}{a.shape}".encode())
                h.update(np.ascontiguousarray(a).tobytes())
    h.update((out / "index.geojson").read_bytes())
    return h.hexdigest()[:16]


def exact_sample(files: list[Path], tiles_csv: Path, out: Path, k: int = 5) -> bool:
    """k tiles (the most populated) cell-exact against bin_points on all points of all files."""
    from rasterize import RasterResult, bin_points
    from rasterize.sources import PointSource, load_sources
    from rasterize.stream.tiles_list import read_tiles
    from snapseg.data.classes import get_class_map

    tiles, _ = read_tiles(tiles_csv)
    index = json.loads((out / "index.geojson").read_text())["features"]
    top = {f["properties"]["id"] for f in sorted(index, key=lambda f: -f["properties"]["points"])[:k]}
    pts = load_sources([PointSource(p, get_class_map("asprs")) for p in files])
    for t in tiles:
        if t.id in top:
            e, g = bin_points(pts.xyz, pts.ids, t.tile), RasterResult.load(out / f"{t.id}.npz")
            if not all(
                np.array_equal(getattr(e, n), getattr(g, n)) for n in ("surface", "objects", "counts", "observed")
            ):
                return False
    return True


def run_size(work: Path, n: int, tiles: Path, dask: bool, repeat: int, tree: Path) -> dict:
    """``repeat`` rounds of: bare decode (parallel, single-threaded), the CLI with 1 and 2 workers (and dask).
    Ratios are taken within a round (the machine may be shared: a round's runs see about the same load) and
    their median reported; walls and CPU times are medians over the rounds, RSS the maximum."""
    files = make_collection(work / f"laz_{n}", n)
    size_mb = sum(f.stat().st_size for f in files) / 2**20
    runs = {  # in this order: each CLI run next to the reference of its ratio, so both see about the same load
        "bare_parallel": ("bare", "parallel", "all"),
        "w2": ("cli", "--workers", "2"),
        "bare_parallel_layers": ("bare", "parallel", "xyzc"),  # only the layers the CLI decodes
        "w1": ("cli", "--workers", "1"),
        "bare_single": ("bare", "single", "all"),
    }
    if dask:
        runs["dask"] = ("cli", "--workers", "2", "--scheduler", "local")
    got: dict[str, list[dict]] = {k: [] for k in runs}
    for _ in range(repeat):
        for name, (kind, *extra) in runs.items():
            if kind == "bare":
                r = measure([sys.executable, "-c", BARE, *extra, *map(str, files)])
                r["wall"] = float(r["out"].split()[1])  # the decode loop alone, without interpreter start-up
            else:
                r = measure(cli(files, tiles, work / f"out_{n}_{name}", *extra), tree)
            got[name].append(r)
    med = lambda v: float(np.median(v))  # noqa: E731
    row = {"points": n, "laz_mb": size_mb}
    for name, rs in got.items():
        row[name] = {
            "wall": med([r["wall"] for r in rs]),
            "walls": [round(r["wall"], 2) for r in rs],
            "cpu": med([r["cpu"] for r in rs]),
            "pts_s": n / med([r["wall"] for r in rs]),
            "maxrss_mb": max(r["maxrss_mb"] for r in rs),
            "tree_rss_mb": max(r["tree_rss_mb"] for r in rs),
            "tree_pss_mb": max(r["tree_pss_mb"] for r in rs),
            "loads": [r["load"] for r in rs],
        }
        if not name.startswith("bare"):
            row[name]["ratio"] = med([b["wall"] / r["wall"] for b, r in zip(got["bare_parallel"], rs)])
            row[name]["ratio_layers"] = med([b["wall"] / r["wall"] for b, r in zip(got["bare_parallel_layers"], rs)])
            row[name]["ratio_single"] = med([b["wall"] / r["wall"] for b, r in zip(got["bare_single"], rs)])
    hashes = {name: outputs_hash(work / f"out_{n}_{name}") for name in runs if not name.startswith("bare")}
    row["hashes"] = hashes
    row["all_same"] = len(set(hashes.values())) == 1
    if dask:
        row["dask"]["overhead_s"] = med([d["wall"] - w["wall"] for d, w in zip(got["dask"], got["w2"])])
        row["exact_vs_bin_points"] = exact_sample(files, tiles, work / f"out_{n}_w1")
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=50_000_000)
    ap.add_argument("--small", type=int, default=10_000_000, help="second size (RSS flatness, dask, exactness)")
    ap.add_argument("--tiles", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each measurement; the median is reported")
    ap.add_argument("--work", type=Path, default=Path("/tmp/snapseg-bench-city"))
    ap.add_argument("--tree", type=Path, default=ROOT, help="checkout whose CLI runs (default: this one)")
    args = ap.parse_args()
    need = (args.points + args.small) * 12  # ~8 bytes per LAZ point, with margin
    free = shutil.disk_usage(args.work.parent if not args.work.exists() else args.work).free
    if free < need:
        raise SystemExit(f"{args.work}: needs ~{need / 2**30:.1f} GiB free, has {free / 2**30:.1f} GiB")
    args.work.mkdir(parents=True, exist_ok=True)
    tiles = args.work / "tiles.csv"
    write_tiles(tiles, args.tiles)
    rows = {}
    for n in sorted({args.small, args.points}):
        t = time.perf_counter()
        rows[n] = run_size(args.work, n, tiles, n == args.small, args.repeat, args.tree.resolve())
        rows[n]["bench_s"] = time.perf_counter() - t
        print(json.dumps({str(n): rows[n]}, indent=1), flush=True)
    print(
        f"\ntree: {args.tree.resolve()}; medians of {args.repeat} rounds (ratios to the bare parallel decode, "
        f"taken within a round)"
    )
    print(
        f"{'points':>11} {'bare par':>8} {'bare 1t':>8} {'w1 Mpt/s':>9} {'ratio':>6} {'w2 Mpt/s':>9} {'ratio':>6} "
        f"{'w1 cpu s':>8} {'w2 cpu s':>8} {'w1 RSS':>7} {'w2 RSS':>7} {'w2 tree RSS/PSS':>16}"
    )
    for r in rows.values():
        print(
            f"{r['points']:>11} {r['bare_parallel']['pts_s'] / 1e6:>8.2f} {r['bare_single']['pts_s'] / 1e6:>8.2f} "
            f"{r['w1']['pts_s'] / 1e6:>9.2f} {r['w1']['ratio']:>6.2f} {r['w2']['pts_s'] / 1e6:>9.2f} "
            f"{r['w2']['ratio']:>6.2f} {r['w1']['cpu']:>8.1f} {r['w2']['cpu']:>8.1f} {r['w1']['maxrss_mb']:>7.0f} "
            f"{r['w2']['maxrss_mb']:>7.0f} {r['w2']['tree_rss_mb']:>8.0f}/{r['w2']['tree_pss_mb']:<7.0f}"
        )
        print(
            f"{'':>11} loads {r['w2']['loads']}, bare decode CPU {r['bare_single']['cpu']:.1f} s (1 thread) / "
            f"{r['bare_parallel']['cpu']:.1f} s (parallel); bare parallel of the CLI's layers only "
            f"{r['bare_parallel_layers']['pts_s'] / 1e6:.2f} Mpt/s: w1 {r['w1']['ratio_layers']:.2f}x, "
            f"w2 {r['w2']['ratio_layers']:.2f}x of it; w2 walls {r['w2']['walls']}"
        )
    small = rows[args.small]
    if "dask" in small:
        d = small["dask"]
        print(
            f"dask LocalCluster (2 workers) at {args.small}: {d['wall']:.1f} s vs pool {small['w2']['wall']:.1f} s "
            f"(overhead {d['overhead_s']:+.1f} s), tree RSS/PSS {d['tree_rss_mb']:.0f}/{d['tree_pss_mb']:.0f} MB; "
            f"5 tiles exact vs bin_points: {small['exact_vs_bin_points']}"
        )
    for n, r in rows.items():
        print(f"{n}: output hashes {r['hashes']} -> identical: {r['all_same']}")


if __name__ == "__main__":
    main()
