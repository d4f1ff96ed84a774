"""What each pretraining option does to a short learning curve: the same steps, the same data, one change.

  python bench/bench_pretrain_options.py --data CITY [--steps 250] [--variants NAME ...] [--seed 0]

Every variant trains the `cpu` preset with its overrides for --steps steps (a plain Adam loop with the
preset's schedule, no Lightning, no validation during training) on the same shuffled train maps, then
scores the val split's maps (at most 8, evenly spread) with each map variant: `multi`, `streetview`
(no aerial) and `aerial` (no views). Printed per variant and map variant: the validation loss, its chance
level, point_rank (0.5 = chance, 0 = every query cell's GT location is its best match) and the recall of
the best RANSAC sample at (2 m, 5 deg); plus s/step. Noise: with 8 val maps (~44 queries) point_rank moves
by about +-0.02 between seeds, recall by a few queries.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pretrain.config import PretrainConfig  # noqa: E402
from pretrain.datamodule import MapDataset, evenly  # noqa: E402
from pretrain.module import PretrainModule  # noqa: E402

# name -> (PretrainConfig overrides, MapperConfig overrides); "cpu" is the preset as it is
VARIANTS: dict[str, tuple[dict, dict]] = {
    "cpu": ({}, {}),
    "train_cell_0.4": ({"train_cell": 0.4, "map_views": 8}, {}),
    "one_query_per_map": ({"queries_per_map": 1, "view_queries": 0}, {}),
    "all_views": ({"min_view_overlap": 0.0}, {}),
    "no_invalid_masking": ({"mask_invalid_cells": False}, {}),
    "off_map_neutral": ({"off_map": "neutral"}, {}),
    "image_scale_1": ({}, {"image_scale": 1.0}),
    "shared_temperature_lr": ({"temperature_lr": None}, {}),
    "curriculum_4m": ({"curriculum_radius": 4.0, "curriculum_steps": 250}, {}),
    "keep_near_gt_negatives": ({"exclude_near_gt": None}, {}),
    "paper_schedule": ({"lr_schedule": "half-cosine", "warmup_steps": 0}, {}),
    "no_point_loss": ({"point_loss_weight": 0.0}, {}),
    "relu_scores": ({"clip_negative_scores": True}, {}),
    "lr_3e-3": ({"lr": 3e-3}, {}),
    "photometric_jitter_0.3": ({"photometric_jitter": 0.3}, {}),
    "cross_modal": ({"cross_modal_weight": 1.0}, {}),
    "depth_pooling": ({}, {"column_pooling": "depth"}),
    "no_variance": ({}, {"fusion_variance": False}),
}
MAP_VARIANTS = ("multi", "streetview", "aerial")


def config_of(name: str, steps: int) -> PretrainConfig:
    over, mover = VARIANTS[name]
    cfg = PretrainConfig.preset("cpu", max_steps=steps, **over)
    return replace(cfg, mapper=replace(cfg.mapper, **mover))


def train(cfg: PretrainConfig, data: Path, steps: int, seed: int) -> tuple[PretrainModule, float]:
    torch.manual_seed(seed)
    ds = MapDataset(data, "train", cfg, train=True)
    module = PretrainModule(cfg)
    opt = module.configure_optimizers()
    optimizer, schedule = opt["optimizer"], opt["lr_scheduler"]["scheduler"]
    order = torch.randperm(len(ds), generator=torch.Generator().manual_seed(seed)).tolist()
    t0 = time.perf_counter()
    for step in range(steps):
        loss, _ = module.objective(module.mapper, ds[order[step % len(order)]], train=True, step=step)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), cfg.grad_clip)
        optimizer.step()
        schedule.step()
    return module, (time.perf_counter() - t0) / max(1, steps)


@torch.no_grad()
def score(module: PretrainModule, cfg: PretrainConfig, data: Path) -> dict[str, dict[str, float]]:
    val = evenly(MapDataset(data, "val", cfg, train=False), 8)
    module.eval()
    out = {}
    for variant in MAP_VARIANTS:
        rows = []
        for i in range(len(val)):
            ex = val[i]
            if variant == "streetview":
                ex.aerial = None
            elif variant == "aerial":
                ex.views = None
            if variant in ("multi", "aerial") and ex.aerial is None or variant == "streetview" and ex.views is None:
                continue
            _, m = module.objective(module.mapper, ex, train=False, generator=torch.Generator().manual_seed(i))
            rows.append({k: float(v) for k, v in m.items()})
        mean = lambda k, rows=rows: statistics.mean(r[k] for r in rows if k in r and r[k] == r[k])  # noqa: E731
        out[variant] = {k: round(mean(k), 4) for k in ("loss", "loss_chance", "point_rank", "recall_2m_5deg")}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="dataset folder (e.g. the demo city)")
    p.add_argument("--steps", type=int, default=250)
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="append one JSON line per variant here")
    args = p.parse_args()
    print(f"{'variant':<24} s/step  " + "  ".join(f"{v:>10} loss/chance rank  R@2m5" for v in MAP_VARIANTS))
    for name in args.variants:
        cfg = config_of(name, args.steps)
        module, sec = train(cfg, args.data, args.steps, args.seed)
        res = score(module, cfg, args.data)
        cells = "  ".join(
            f"{r['loss']:7.2f}/{r['loss_chance']:5.2f} {r['point_rank']:.3f} {100 * r['recall_2m_5deg']:5.1f}%"
            for r in res.values()
        )
        print(f"{name:<24} {sec:6.2f}  {cells}", flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(
                    json.dumps({"variant": name, "steps": args.steps, "seconds_per_step": round(sec, 3), **res}) + "\n"
                )


if __name__ == "__main__":
    main()
