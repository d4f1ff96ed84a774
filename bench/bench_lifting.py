"""Lifting cost: the bilinear feature lookup of the ground-level encoder, and whole neural maps.

  python bench/bench_lifting.py [--data CITY] [--repeats 5]

1. ``snapseg.model.streetview.bilinear_gather`` (the four bilinear taps as one weighted ``embedding_bag``)
   against four separate gathers summed (the implementation it replaced, kept here as the baseline), at a
   chunk of the `cpu` preset: 8192 columns x 12 planes, the 2 closest of 10 views, 48 features + 16 depth
   scores per tap, on feature maps of 32 x 48. Forward alone (frozen maps) and forward + backward
   (pretraining). Median seconds of ``--repeats``, and the ratios.
2. With ``--data``: seconds of one neural map (a fresh `cpu`-preset mapper, no gradients) of the first tile
   of a train, a val and a test segment, as `snapseg demo` prices its fixed work (median of ``--repeats``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pretrain.config import PretrainConfig  # noqa: E402
from snapseg.app.demo_plan import time_maps  # noqa: E402
from snapseg.model.streetview import bilinear_gather  # noqa: E402


def four_gathers(table: torch.Tensor, hw: tuple[int, int], view: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """The baseline: each bilinear tap gathered into its own (..., F) tensor, weighted and summed."""
    h, w = hw
    x, y = uv[..., 0] - 0.5, uv[..., 1] - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    ax, ay = (x - x0)[..., None], (y - y0)[..., None]
    x0, y0 = x0.long(), y0.long()
    out = 0
    for dy, wy in ((0, 1 - ay), (1, ay)):
        yi = (y0 + dy).clamp(0, h - 1)
        for dx, wx in ((0, 1 - ax), (1, ax)):
            xi = (x0 + dx).clamp(0, w - 1)
            out = out + (wy * wx) * table[view * (h * w) + yi * w + xi]
    return out


def median_s(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_gather(repeats: int) -> None:
    g = torch.Generator().manual_seed(0)
    views, h, w, feats, points, kept = 10, 32, 48, 48 + 16, 8192 * 12, 2
    table = torch.randn(views * h * w, feats, generator=g, requires_grad=True)
    view = torch.randint(0, views, (points, kept), generator=g)
    uv = torch.rand(points, kept, 2, generator=g) * torch.tensor([w, h])
    err = (bilinear_gather(table, (h, w), view, uv) - four_gathers(table, (h, w), view, uv)).abs().max()
    print(f"max |embedding_bag - four gathers| = {float(err):.2e}")
    rows = {}
    for name, fn in (("embedding_bag", bilinear_gather), ("four gathers", four_gathers)):
        with torch.no_grad():
            fwd = median_s(lambda f=fn: f(table, (h, w), view, uv), repeats)
        both = median_s(lambda f=fn: f(table, (h, w), view, uv).sum().backward(), repeats)
        rows[name] = (fwd, both)
        print(f"{name:>14}: forward {fwd * 1e3:7.1f} ms   forward+backward {both * 1e3:7.1f} ms")
    (f0, b0), (f1, b1) = rows["four gathers"], rows["embedding_bag"]
    print(f"speed-up: forward {f0 / f1:.1f}x, forward+backward {b0 / b1:.1f}x")


def bench_maps(data: Path, repeats: int) -> None:
    times = [time_maps(data, PretrainConfig.preset("cpu")) for _ in range(repeats)]
    for kind in ("cold", "warm"):
        seconds = [getattr(t, kind) for t in times]
        print(
            f"neural map (cpu preset, mean of a train, val and test tile; {kind} frozen-prefix cache): median "
            f"{statistics.median(seconds):.2f} s, range {min(seconds):.2f}-{max(seconds):.2f} s over {repeats} runs"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None, help="a dataset (e.g. the demo city) to time whole maps on")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    bench_gather(a.repeats)
    if a.data is not None:
        bench_maps(a.data, a.repeats)


if __name__ == "__main__":
    main()
