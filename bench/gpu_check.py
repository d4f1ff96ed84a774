"""GPU check: the paper-scale cost of a neural map, a localization query and a pretraining step, in <= 5 minutes.

    .venv/bin/python bench/gpu_check.py                   # paper scale on the GPU (tiny on the CPU without one)
    .venv/bin/python bench/gpu_check.py --tiny            # tiny scale on any device (seconds; what the test runs)
    .venv/bin/python bench/gpu_check.py --json OUT.json   # also write the figures to a JSON file

Figures, each printed with the device name and the paper's number (SNAP, reference/snap-paper.tex: A100 GPU):
- map_ms: ms per neural map, ``NeuralMapper.build_map`` of the streetview views and the aerial tile (eval mode,
  no gradients, fp32 as `snapseg localize` builds them). Paper: 223 ms per segment + 6 ms per aerial tile.
  Also map_streetview_ms (views only; paper 223 ms) and map_aerial_ms (aerial only; paper 6 ms).
- query_ms: ms per localization query = query_bev_ms (``localize.evaluate.query_bev``, i.e. ``build_query``;
  paper 14 ms) + pose_search_ms (``localize.evaluate.solve``, i.e. ``estimate_pose`` with the solver
  settings of `snapseg localize --preset paper`: 20k RANSAC hypotheses, 8 retries, the 41^3 grid
  refinement; paper 86 ms). Paper: 14 + 86 = 100 ms.
- train_peak_memory_gb: peak GPU memory (torch.cuda.max_memory_allocated) of one pretraining step (bf16 autocast
  forward of ``PoseObjective`` with ``PretrainConfig.preset("paper")``, backward, gradient clipping, Adam), one
  map of 20 views + its aerial tile and one query, modality dropout as the preset (so steps differ a little: the
  peak is the max over the timed steps). Paper: "within 20 GB of GPU memory per example". On the CPU: the
  process's peak RSS instead.
- train_steps_per_s: the same step, timed. Paper: no figure; 400k iterations of 2 examples per A100 (16 GPUs,
  batch 32) in 3-4 days imply about 2.6 examples/s per A100 (2.3-3.1), i.e. ~2.6 steps/s at batch 1 here.

Paper scale: a 64 x 16 m tile at 0.2 m (80 x 320 cells), the mapper and pretraining ``paper`` presets (BiT R50
ground and aerial encoders, 128/32 dims, 60 height planes, 32 depth bins, 4 views per point), 684 x 456 images
(the paper's resize), 36 map views for the timed map (the paper's evaluation maps each segment from all 36 of
its views; `snapseg localize` uses the run's map_views, 20) and 20 for the training step (the paper's N = 20),
a 400 x 400 orthophoto at 0.2 m. Tiny scale (``--tiny``, chosen on the CPU): a 16 x 8 m tile at 0.5 m
(16 x 32 cells), the ``tiny`` presets, 64 x 48 images; the query uses the localize ``paper`` solver (there is
no tiny localize preset) with fewer hypotheses.

Inputs are synthetic (random images, cameras along the tile's side looking across it, a query beside it): the
code paths and tensor shapes are those of a real map build, query and training step; the values are not. All
weights are fresh (backbone_weights=none): the paper preset's BiT weights come from a user's .npz file, and
timings and memory do not depend on weight values. Map inputs are on the device before the timer starts; the
query view and the training example are handed over on the CPU, as localization and the pretraining data
module do. Each figure is the median of --repeats timed runs after --warmup untimed ones, with CUDA
synchronised around each run.
"""

from __future__ import annotations

import argparse
import itertools
import math
import resource
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from localize.config import LocalizeConfig
from localize.evaluate import query_bev, solve
from localize.run import RunSettings, solver_configs
from localize.solvers import SolverConfig
from pretrain.config import PretrainConfig
from pretrain.datamodule import Example, QueryItem
from pretrain.module import PretrainModule
from snapseg.data.tensors import AerialTensor, ViewTensors, gt_pose
from snapseg.geo.cameras import Camera
from snapseg.geo.geometry import Pose3
from snapseg.geo.tiles import Tile
from snapseg.infra.atomic import write_json
from snapseg.model import NeuralMap, NeuralMapper

FIGURES = (
    "map_ms",
    "map_streetview_ms",
    "map_aerial_ms",
    "query_bev_ms",
    "pose_search_ms",
    "query_ms",
    "train_peak_memory_gb",
    "train_steps_per_s",
)


@dataclass(frozen=True)
class Scale:
    """The sizes of one run: presets, tile, images, views and the localize overrides."""

    name: str  # "paper" or "tiny"
    tile: Tile  # the map grid
    image_size: tuple[int, int]  # (width, height) of every view and the query
    map_views: int  # views of the timed map
    aerial_gsd: float  # metres per orthophoto pixel
    aerial_extent: float  # metres of the square orthophoto around the tile centre
    num_poses: int | None  # RANSAC hypotheses of the query (None: the localize paper preset's)


def scale_of(name: str, map_views: int | None = None) -> Scale:
    """The ``paper`` or ``tiny`` sizes (module docstring); ``map_views`` overrides the timed map's views."""
    if name == "paper":
        return Scale("paper", Tile(0.0, 0.0, 0.3, 64.0, 16.0, 0.2), (684, 456), map_views or 36, 0.2, 80.0, None)
    if name == "tiny":
        return Scale("tiny", Tile(0.0, 0.0, 0.3, 16.0, 8.0, 0.5), (64, 48), map_views or 4, 0.5, 32.0, 2000)
    raise ValueError(f"unknown scale {name!r}: paper or tiny")


@dataclass(frozen=True)
class Figure:
    """One measured figure with what it is and the paper's number beside it."""

    name: str
    value: float
    unit: str
    detail: str
    paper: str

    def line(self, device_name: str) -> str:
        return f"{self.name}: {number(self.value)} {self.unit} on {device_name} ({self.detail}) | paper: {self.paper}"


# --- synthetic inputs -------------------------------------------------------------------------------
def camera_pose(position: tuple[float, float, float], yaw: float, pitch: float = 0.0) -> Pose3:
    """world_T_cam of an OpenCV camera (x right, y down, z forward) at ``position`` looking along heading ``yaw``
    (radians from world +x), tilted down by ``pitch``."""
    fwd = torch.tensor([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), -math.sin(pitch)])
    right = torch.linalg.cross(torch.tensor([0.0, 0.0, -1.0]), fwd)
    right = right / right.norm()
    down = torch.linalg.cross(fwd, right)
    return Pose3(torch.stack([right, down, fwd], 1), torch.tensor(position, dtype=torch.float32))


def views_along(scale: Scale, n: int, generator: torch.Generator) -> ViewTensors:
    """``n`` random images from cameras 2 m outside the tile's -y side, spread along its length, looking across
    it (headings alternating +-0.5 rad about the tile's +y, 10 deg down), 1.8 m up."""
    tile, (w, h) = scale.tile, scale.image_size
    poses = []
    for i in range(n):
        x = (i / max(1, n - 1) - 0.5) * 0.9 * tile.length
        xy = tile.tile_to_world(torch.tensor([x, -tile.width / 2 - 2.0], dtype=torch.float64))
        yaw = tile.yaw + math.pi / 2 + (0.5 if i % 2 else -0.5)
        poses.append(camera_pose((float(xy[0]), float(xy[1]), 1.8), yaw, math.radians(10)))
    cam = Camera.create("pinhole", w, h, 0.6 * w, 0.6 * w, w / 2, h / 2)
    return ViewTensors(
        torch.rand(n, 3, h, w, generator=generator),
        Camera.stack([cam] * n),
        Pose3(torch.stack([p.R for p in poses]), torch.stack([p.t for p in poses])),
        torch.zeros(n, dtype=torch.float64),
    )


def query_view(scale: Scale, generator: torch.Generator) -> ViewTensors:
    """One random query image from a camera 1 m outside the tile's -y side, looking across it."""
    tile, (w, h) = scale.tile, scale.image_size
    xy = tile.tile_to_world(torch.tensor([0.1 * tile.length, -tile.width / 2 - 1.0], dtype=torch.float64))
    pose = camera_pose((float(xy[0]), float(xy[1]), 1.6), tile.yaw + math.pi / 2 + 0.2, math.radians(5))
    cam = Camera.create("pinhole", w, h, 0.6 * w, 0.6 * w, w / 2, h / 2)
    return ViewTensors(
        torch.rand(1, 3, h, w, generator=generator),
        Camera.stack([cam]),
        Pose3(pose.R[None], pose.t[None]),
        torch.zeros(1, dtype=torch.float64),
    )


def aerial_around(scale: Scale, generator: torch.Generator) -> AerialTensor:
    """A random north-up orthophoto of ``scale.aerial_extent`` metres square centred on the tile."""
    n = round(scale.aerial_extent / scale.aerial_gsd)
    half = scale.aerial_extent / 2
    origin = (scale.tile.cx - half, scale.tile.cy + half)
    return AerialTensor(torch.rand(3, n, n, generator=generator), origin, scale.aerial_gsd)


def on_device(views: ViewTensors, device: torch.device) -> ViewTensors:
    return ViewTensors(views.images.to(device), views.cameras.to(device), views.world_T_cam.to(device), views.times)


# --- timing -----------------------------------------------------------------------------------------
def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], object], device: torch.device, warmup: int, repeats: int) -> list[float]:
    """Seconds of ``repeats`` runs of ``fn`` after ``warmup`` untimed ones, the device synchronised around each."""
    for _ in range(warmup):
        fn()
    seconds = []
    for _ in range(repeats):
        synchronize(device)
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        seconds.append(time.perf_counter() - t0)
    return seconds


def number(v: float) -> str:
    """One decimal from 100 up, else 4 significant digits (never 0 for a positive value)."""
    return f"{v:.1f}" if abs(v) >= 100 else f"{v:.4g}"


def spread(seconds: list[float]) -> str:
    """'median of N, min-max' in milliseconds."""
    return f"median of {len(seconds)}, {number(min(seconds) * 1000)}-{number(max(seconds) * 1000)} ms"


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({torch.get_num_threads()} torch threads)"


# --- the figures ------------------------------------------------------------------------------------
def fresh_config(name: str) -> PretrainConfig:
    """The pretraining preset ``name`` with fresh backbones (no weights file)."""
    cfg = PretrainConfig.preset(name)
    return replace(cfg, mapper=replace(cfg.mapper, backbone_weights="none", aerial_weights="none"))


def map_figures(
    mapper: NeuralMapper, scale: Scale, views: ViewTensors, aerial: AerialTensor, args: argparse.Namespace
) -> tuple[list[Figure], NeuralMap]:
    """map_ms (views + aerial), map_streetview_ms and map_aerial_ms, and the full map for the query."""
    device = mapper.device
    views, aerial = on_device(views, device), replace(aerial, image=aerial.image.to(device))
    rows, cols = scale.tile.shape
    w, h = scale.image_size
    sizes = f"{rows}x{cols} cells, {len(views)} views {w}x{h}"
    parts = {
        "map_ms": (
            views,
            aerial,
            f"streetview + aerial, {sizes}",
            "229 ms (223 ms per segment + 6 ms per aerial tile)",
        ),
        "map_streetview_ms": (views, None, f"streetview only, {sizes}", "223 ms per segment (36 views)"),
        "map_aerial_ms": (None, aerial, f"aerial only, {rows}x{cols} cells", "6 ms per aerial tile"),
    }
    figures = []
    with torch.no_grad():
        for name, (v, a, detail, paper) in parts.items():
            s = timed(lambda v=v, a=a: mapper.build_map(scale.tile, v, a), device, args.warmup, args.repeats)
            figures.append(Figure(name, 1000 * statistics.median(s), "ms per map", f"{detail}; {spread(s)}", paper))
        nm = mapper.build_map(scale.tile, views, aerial)
    return figures, nm


def localize_solver(cfg: PretrainConfig, scale: Scale) -> SolverConfig:
    """The first solver `snapseg localize --preset paper` runs for a run of ``cfg`` (its initial temperature)."""
    opts = LocalizeConfig.preset("paper", solvers=["ransac"])
    if scale.num_poses is not None:
        opts = replace(opts, num_poses=scale.num_poses)
    return solver_configs(opts, RunSettings(cfg, cfg.init_log_temperature, "gpu_check"))[0]


def query_figures(
    mapper: NeuralMapper, nm: NeuralMap, scale: Scale, cfg: PretrainConfig, qv: ViewTensors, args: argparse.Namespace
) -> list[Figure]:
    """query_bev_ms, pose_search_ms and their sum query_ms, through localization's own functions."""
    device = mapper.device
    solver = localize_solver(cfg, scale)
    gt = gt_pose(scale.tile, qv)
    with torch.no_grad():
        qb, _ = query_bev(mapper, qv, device)
        s_bev = timed(lambda: query_bev(mapper, qv, device), device, args.warmup, args.repeats)
        s_pose = timed(lambda: solve(qb, nm, solver, 0, gt), device, args.warmup, args.repeats)
    bev, pose = 1000 * statistics.median(s_bev), 1000 * statistics.median(s_pose)
    grid = 2 * round(solver.xy_range / solver.xy_step) + 1, 2 * round(solver.deg_range / solver.deg_step) + 1
    search = (
        f"{solver.solver} {solver.num_poses} hypotheses x {solver.retries} retries, refinement "
        f"{grid[0]}x{grid[0]}x{grid[1]} poses, {int(qb.valid.sum())}/{len(qb.valid)} valid query points"
    )
    return [
        Figure("query_bev_ms", bev, "ms per query", f"build_query; {spread(s_bev)}", "14 ms"),
        Figure("pose_search_ms", pose, "ms per query", f"{search}; {spread(s_pose)}", "86 ms"),
        Figure(
            "query_ms", bev + pose, "ms per query", "query BEV + pose search (sum of the medians)", "100 ms (14 + 86)"
        ),
    ]


def peak_memory_gb(device: torch.device) -> float:
    """Peak GPU memory allocated since the last reset, or the process's peak RSS on the CPU (GiB)."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**30
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def train_figures(cfg: PretrainConfig, scale: Scale, device: torch.device, args: argparse.Namespace) -> list[Figure]:
    """train_peak_memory_gb and train_steps_per_s of the bf16-autocast pretraining step."""
    g = torch.Generator().manual_seed(1)
    views, aerial, qv = views_along(scale, cfg.map_views, g), aerial_around(scale, g), query_view(scale, g)
    example = Example("gpu-check", scale.tile, views, aerial, [QueryItem("q", qv, gt_pose(scale.tile, qv))])
    torch.manual_seed(cfg.seed)
    module = PretrainModule(cfg).to(device).train()
    opt = module.configure_optimizers()["optimizer"]
    params = [p for group in opt.param_groups for p in group["params"]]
    steps = itertools.count()  # the objective's step (its curriculum; off in the presets)

    def step() -> None:
        with torch.autocast(device.type, dtype=torch.bfloat16):
            loss, _ = module.objective(module.mapper, example, train=True, step=next(steps))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()

    for _ in range(max(1, args.warmup)):  # the first step also allocates Adam's state
        step()
    synchronize(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    s = timed(step, device, 0, args.train_steps)
    peak = peak_memory_gb(device)
    w, h = scale.image_size
    what = (
        f"{cfg.map_views} views {w}x{h} + aerial, {cfg.num_poses} poses, {scale.tile.shape[0]}x{scale.tile.shape[1]} "
        f"cells x {cfg.mapper.height_planes} planes, bf16 autocast, Adam"
    )
    memory = "torch.cuda.max_memory_allocated" if device.type == "cuda" else "process peak RSS"
    return [
        Figure("train_peak_memory_gb", peak, "GiB", f"{memory}, {what}", "within 20 GB per example"),
        Figure(
            "train_steps_per_s",
            1 / statistics.median(s),
            "steps/s",
            f"batch 1, {what}; {spread(s)}",
            "~2.6 examples/s per A100 implied (400k steps x 2 per GPU in 3-4 days)",
        ),
    ]


# --- main -------------------------------------------------------------------------------------------
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tiny", action="store_true", help="tiny sizes (the default without a GPU)")
    p.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    p.add_argument("--warmup", type=int, default=2, help="untimed runs before each timed figure")
    p.add_argument("--repeats", type=int, default=5, help="timed runs of each map and query figure")
    p.add_argument("--train-steps", type=int, default=5, help="timed training steps")
    p.add_argument("--map-views", type=int, default=None, help="views of the timed map (paper 36, tiny 4)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.train_steps < 1 or args.warmup < 0:
        p.error("need --repeats >= 1, --train-steps >= 1 and --warmup >= 0")
    return args


def header(scale: Scale, cfg: PretrainConfig, device: torch.device) -> str:
    m, t = cfg.mapper, scale.tile
    return (
        f"gpu_check: {scale.name} scale on {device_name(device)} [{device}], torch {torch.__version__}; tile "
        f"{t.length:g} x {t.width:g} m at {t.cell:g} m = {t.shape[0]}x{t.shape[1]} cells; mapper preset "
        f"{scale.name}: {m.backbone} {m.backbone_blocks} ground / {m.aerial_backbone} {m.aerial_blocks} aerial, "
        f"C={m.feature_dim}, {m.height_planes} planes, {m.depth_bins} depth bins, {m.views_per_point} views/point\n"
        "weights: fresh (backbone_weights=none, aerial_weights=none): no BiT .npz is loaded; inputs synthetic"
    )


def main(argv: list[str] | None = None) -> dict[str, float]:
    """Measure and print every figure (FIGURES); returns {name: value}."""
    t0 = time.perf_counter()
    args = parse_args(argv)
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    tiny = args.tiny or device.type == "cpu"
    scale = scale_of("tiny" if tiny else "paper", args.map_views)
    cfg = fresh_config(scale.name)
    name = device_name(device)
    if device.type == "cpu" and not args.tiny:
        print("on the CPU: tiny sizes (as --tiny); the paper-scale figures need a CUDA device")
    print(header(scale, cfg, device), flush=True)
    g = torch.Generator().manual_seed(0)
    views, aerial, qv = views_along(scale, scale.map_views, g), aerial_around(scale, g), query_view(scale, g)
    mapper = NeuralMapper.fresh(cfg.mapper, cfg.seed).to(device).eval()
    figures, nm = map_figures(mapper, scale, views, aerial, args)
    figures += query_figures(mapper, nm, scale, cfg, qv, args)
    for f in figures:
        print(f.line(name), flush=True)
    del mapper, nm  # out of the training step's peak memory
    if device.type == "cuda":
        torch.cuda.empty_cache()
    for f in train_figures(cfg, scale, device, args):
        print(f.line(name), flush=True)
        figures.append(f)
    seconds = time.perf_counter() - t0
    print(f"total {seconds:.1f} s wall time (the check's budget: 5 minutes on one GPU)")
    if args.json is not None:
        write_figures(args.json, figures, name, scale, seconds)
        print(f"figures written to {args.json}")
    return {f.name: f.value for f in figures}


def write_figures(path: Path, figures: list[Figure], device: str, scale: Scale, seconds: float) -> None:
    """The figures as JSON (atomically): device, scale, torch version, wall time and {name: figure}."""
    write_json(
        path,
        {
            "device": device,
            "scale": scale.name,
            "torch": torch.__version__,
            "seconds": seconds,
            "figures": {
                f.name: {"value": f.value, "unit": f.unit, "detail": f.detail, "paper": f.paper} for f in figures
            },
        },
    )


if __name__ == "__main__":
    main()
