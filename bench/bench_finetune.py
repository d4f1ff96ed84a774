"""Semantic fine-tuning costs on paper-sized tiles (80 x 320 cells): head training step, prediction,
metric accumulation (confusion counts and exact average precision, one tile and a 16-tile split),
threshold calibration, and the two-thread vs one-thread ratio of the training step.

    python bench/bench_finetune.py [--channels 48] [--hidden 64] [--batch 4] [--repeats 5]

Inputs are random neural maps (48 channels = the `cpu` mapper preset) with random labels; timings are the
median of ``--repeats`` runs of 10 steps each. Prints seconds and ratios.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch


def median_time(fn, repeats: int, inner: int) -> float:
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        out.append((time.perf_counter() - t) / inner)
    return statistics.median(out)


def main() -> None:
    from finetune.head import ClassWeights, HeadConfig, SemanticHead, semantic_losses
    from finetune.metrics import SemanticMetrics
    from finetune.prediction import predict_tile
    from finetune.thresholds import ObjectThresholds

    ap = argparse.ArgumentParser()
    ap.add_argument("--channels", type=int, default=48)
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    R, W = 80, 320
    torch.manual_seed(0)
    head = SemanticHead(HeadConfig(a.channels, a.hidden))
    opt = torch.optim.Adam(head.parameters(), 1e-3)
    f = torch.randn(a.batch, a.channels, R, W)
    v = torch.ones(a.batch, R, W, dtype=torch.bool)
    s = torch.randint(0, 5, (a.batch, R, W))
    o = (torch.rand(a.batch, 5, R, W) > 0.95).float()
    w = ClassWeights.uniform()

    def step():
        opt.zero_grad()
        loss = semantic_losses(*head(f, v), s, o, v, w)["total"]
        loss.backward()
        opt.step()

    results = {}
    for threads in (torch.get_num_threads(), 1):
        torch.set_num_threads(threads)
        results[threads] = median_time(step, a.repeats, 10)
        print(
            f"train step, batch {a.batch}, C={a.channels}, hidden={a.hidden}, {threads} thread(s): "
            f"{results[threads]:.3f} s ({a.batch / results[threads]:.1f} tiles/s)"
        )
    if len(results) == 2:
        hi, lo = results
        print(f"ratio {hi} threads / 1 thread: {results[hi] / results[lo]:.2f}")
    torch.set_num_threads(max(results))
    feats = f[0].numpy().astype(np.float16)
    valid = v[0].numpy()
    t_pred = median_time(lambda: predict_tile(head, feats, valid), a.repeats, 10)
    print(f"predict one tile: {t_pred * 1e3:.1f} ms")
    surf, surf_probs, obj_probs = predict_tile(head, feats, valid)
    gt_o = o[0].permute(1, 2, 0).numpy() > 0.5
    gt_s = s[0].numpy().astype(np.uint8)

    def score(tiles: int) -> None:
        m = SemanticMetrics()
        for _ in range(tiles):
            m.update(surf, surf_probs, gt_s, valid, obj_probs, gt_o, valid)
        m.compute()

    t_m = median_time(lambda: score(1), a.repeats, 10)
    print(f"metrics, one tile (25,600 cells, counts + exact AP, update + compute): {t_m * 1e3:.1f} ms")
    t_split = median_time(lambda: score(16), a.repeats, 1)
    print(f"metrics, a 16-tile split (409,600 cells): {t_split:.2f} s")
    scores = torch.from_numpy(np.concatenate([obj_probs[valid]] * 16))
    labels = torch.from_numpy(np.concatenate([gt_o[valid]] * 16))
    t_cal = median_time(lambda: ObjectThresholds.fit(scores, labels), a.repeats, 1)
    print(f"threshold calibration, 16 tiles x 5 object classes: {t_cal:.2f} s")
    print(f"5k steps (default --max-steps) projected: {5000 * min(results.values()) / 60:.1f} min")


if __name__ == "__main__":
    main()
