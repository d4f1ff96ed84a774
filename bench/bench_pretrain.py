"""Pretraining cost: seconds per training step and peak memory.

  python bench/bench_pretrain.py cpu [--data DIR] [--steps 5]    # cpu preset on the synthetic city
  python bench/bench_pretrain.py cpu --data DIR --variants bit=backbone=bit_resnet,backbone_weights=none \
      lite0=backbone=efficientnet_lite0 ...   # cpu preset with mapper overrides, steps interleaved, ratios
  python bench/bench_pretrain.py paper [--device cuda]           # one forward+backward at paper scale

Paper scale: a 64 x 16 m tile at 0.2 m (80 x 320 cells), 20 map views at 684 x 456, 60 height
planes, BiT R50 ground and aerial encoders, 10k RANSAC poses. Peak memory is the process peak RSS
(resource.getrusage) on CPU, torch.cuda.max_memory_allocated on a GPU. Each mode should run in a
fresh process (the RSS peak is per process).
"""

from __future__ import annotations

import argparse
import math
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pretrain.config import PretrainConfig  # noqa: E402
from pretrain.datamodule import Example, MapDataset, QueryItem  # noqa: E402
from pretrain.module import PretrainModule  # noqa: E402
from snapseg.data.tensors import (  # noqa: E402
    AerialTensor,
    ViewTensors,
    gt_pose,  # noqa: E402
)
from snapseg.geo.cameras import Camera  # noqa: E402
from snapseg.geo.geometry import Pose3, rotation_z  # noqa: E402
from snapseg.geo.tiles import Tile  # noqa: E402


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def step(
    module: PretrainModule, opt, ex: Example, autocast: torch.dtype | None, device: str, verbose: bool = False
) -> float:
    t = time.perf_counter()
    with torch.autocast(device, dtype=autocast, enabled=autocast is not None):
        loss, _ = module.objective(module.mapper, ex, train=True)
    if verbose:
        mem = torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else peak_rss_gb()
        print(f"    forward {time.perf_counter() - t:.2f} s, peak memory so far {mem:.2f} GB", flush=True)
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(module.parameters(), module.config.grad_clip)
    opt.step()
    if device == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - t


def _variant(spec: str) -> tuple[str, dict[str, str]]:
    """ "name=key=value,key=value" -> (name, {key: value}) of MapperConfig overrides (values parsed as YAML)."""
    import yaml

    name, _, rest = spec.partition("=")
    pairs = [kv.split("=", 1) for kv in rest.split(",") if kv]
    return name, {k: yaml.safe_load(v) for k, v in pairs}


def bench_cpu(args) -> None:
    from dataclasses import replace

    data = args.data
    if data is None:
        from snapseg.synth import generate

        data = Path(tempfile.mkdtemp()) / "synth"
        generate(data, preset="tiny", segments=3, seed=0)
    base = PretrainConfig.preset("cpu")
    variants = dict(_variant(v) for v in args.variants) or {"cpu": {}}
    runs = {}
    for name, overrides in variants.items():
        cfg = replace(base, mapper=replace(base.mapper, **overrides))
        module = PretrainModule(cfg)
        runs[name] = (cfg, module, torch.optim.Adam([p for p in module.parameters() if p.requires_grad], lr=cfg.lr))
    ds = MapDataset(data, "train", base, train=True)
    ex0 = ds[0]
    print(
        f"cpu preset: tile {ex0.tile.shape} cells, {len(ex0.views)} map views "
        f"{tuple(ex0.views.images.shape[-2:])}, {len(ex0.queries)} queries, {base.num_poses} poses, "
        f"threads {torch.get_num_threads()}"
    )
    precisions = (("fp32", None),) if args.variants else (("fp32", None), ("bf16 autocast", torch.bfloat16))
    for pname, ac in precisions:
        times: dict[str, list[float]] = {name: [] for name in runs}
        for i in range(args.steps + 1):  # interleaved, so that a load change hits every variant alike
            for name, (_, module, opt) in runs.items():
                t = step(module, opt, ds[i % len(ds)], ac, "cpu")
                if i:
                    times[name].append(t)
        first = statistics.median(next(iter(times.values())))
        for name, ts in times.items():
            med = statistics.median(ts)
            print(
                f"  {name} {pname}: {med:.3f} s/step (median of {args.steps}), {med / first:.2f}x the first, "
                f"peak RSS so far {peak_rss_gb():.2f} GB"
            )


def paper_example(device: str) -> Example:
    g = torch.Generator().manual_seed(0)
    tile = Tile(0.0, 0.0, 0.3, 64.0, 16.0, 0.2)
    w, h, n = 684, 456, 20
    cam = Camera.create("pinhole", w, h, 400.0, 400.0, w / 2, h / 2)
    poses = []
    for i in range(n):
        x = -30 + 60 * i / (n - 1)
        yaw = torch.tensor(0.3 + math.pi / 2 + (0.5 if i % 2 else -0.5))
        R = rotation_z(yaw) @ torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # camera z along heading
        c = torch.tensor(tile.tile_to_world(torch.tensor([x, -9.0], dtype=torch.float64)).tolist() + [1.8])
        poses.append(Pose3(R, c))
    views = ViewTensors(
        torch.rand(n, 3, h, w, generator=g),
        Camera.stack([cam] * n),
        Pose3(torch.stack([p.R for p in poses]), torch.stack([p.t for p in poses])),
        torch.zeros(n),
    )
    query = ViewTensors(
        torch.rand(1, 3, h, w, generator=g),
        Camera.stack([cam]),
        Pose3(poses[9].R[None], poses[9].t[None] + torch.tensor([0.5, 0.3, 0.0])),
        torch.zeros(1),
    )
    aerial = AerialTensor(torch.rand(3, 400, 400, generator=g), (-40.0, 40.0), 0.2)
    return Example("paper", tile, views, aerial, [QueryItem("q", query, gt_pose(tile, query))])


def bench_paper(args) -> None:
    device = args.device
    cfg = PretrainConfig.preset("paper")
    module = PretrainModule(cfg).to(device)
    opt = torch.optim.Adam(module.parameters(), lr=cfg.lr)
    ex = paper_example(device)
    ac = torch.bfloat16 if device == "cuda" else None
    print(
        f"paper scale on {device} ({torch.cuda.get_device_name() if device == 'cuda' else 'cpu'}): "
        f"R50, 20 views 684x456, 80x320 cells x 60 planes, {cfg.num_poses} poses, autocast {ac}"
    )
    times = []
    for i in range(args.steps):
        if device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        times.append(step(module, opt, ex, ac, device, verbose=True))
        mem = torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else peak_rss_gb()
        print(f"  step {i}: {times[-1]:.2f} s, peak memory {mem:.2f} GB", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=["cpu", "paper"])
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--variants", nargs="*", default=[], help="cpu mode: NAME=key=value,... mapper overrides to compare")
    args = p.parse_args()
    if args.steps is None:
        args.steps = 5 if args.mode == "cpu" else 1
    (bench_cpu if args.mode == "cpu" else bench_paper)(args)


if __name__ == "__main__":
    main()
