"""The contrastive alignment objective: InfoNCE over [GT pose, RANSAC hard negatives], and its metrics.

Per example: map and query BEVs -> similarity maps relu(q . M) scaled by exp(tau) (tau a learnable log
inverse temperature) -> RANSAC poses sampled from the similarity softmax (no gradient) -> scores
E(T) of [GT, samples] -> loss = -log_softmax(E)[0]. Metrics use the best-scoring SAMPLE (the GT is
excluded from the prediction).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from snapseg.geometry import Pose2
from snapseg.model import NeuralMapper

from .config import PretrainConfig
from .data import Example
from .poses import info_nce, sample_poses_ransac, score_poses, similarity_maps

THRESHOLDS = ((1.0, 2.0), (2.0, 5.0), (5.0, 10.0))  # (metres, degrees)


def metric_name(kind: str, t: float, r: float) -> str:
    return f"{kind}_{t:g}m_{r:g}deg"


def pose_metrics(pred: Pose2, samples: Pose2, gt: Pose2) -> dict[str, Tensor]:
    """recall_* (prediction within both thresholds of the GT) and samples_near_* (fraction of the
    sampled poses within them), plus the prediction's errors (m, deg)."""
    dt, dr = pred.error(gt)
    st, sr = samples.error(Pose2(gt.angle.expand(samples.shape), gt.t.expand(*samples.shape, 2)))
    out = {"err_t": dt, "err_r": dr}
    for t, r in THRESHOLDS:
        out[metric_name("recall", t, r)] = ((dt < t) & (dr < r)).float()
        out[metric_name("samples_near", t, r)] = ((st < t) & (sr < r)).float().mean()
    return out


def point_loss(sim: Tensor, q_points: Tensor, q_valid: Tensor, gt: Pose2, tile) -> Tensor:
    """Dense correspondence NLL: mean over valid query cells whose GT location lies inside the map of
    -bilinear(log_softmax over map cells of sim[n], grid(gt p_n)). sim (N, rows, cols) scaled logits."""
    n, rows, cols = sim.shape
    uv = tile.tile_to_grid(gt.to(sim.device).transform(q_points.to(sim.device)))
    inside = (uv[:, 0] >= 0.5) & (uv[:, 0] <= cols - 0.5) & (uv[:, 1] >= 0.5) & (uv[:, 1] <= rows - 0.5)
    keep = q_valid.to(sim.device) & inside
    if not bool(keep.any()):
        return sim.sum() * 0
    logp = torch.log_softmax(sim.reshape(n, -1), dim=1).reshape(n, rows, cols)
    return -score_poses(logp, q_points, keep, gt, tile)


class PoseObjective(nn.Module):
    """Holds the learnable log-temperature; ``forward`` returns (loss, metrics) for one example."""

    def __init__(self, config: PretrainConfig):
        super().__init__()
        self.config = config
        self.log_temperature = nn.Parameter(torch.tensor(float(config.init_log_temperature)))

    def forward(self, mapper: NeuralMapper, ex: Example, train: bool,
                generator: torch.Generator | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        nm = mapper.build_map(ex.tile, ex.views, ex.aerial, train=train)
        qb = mapper.build_query(ex.query, z_offset=ex.z_offset)
        with torch.autocast(qb.matching.device.type, enabled=False):  # similarity and scores in fp32
            return self._align(nm, qb, ex, train, generator)

    def _align(self, nm, qb, ex: Example, train: bool, generator) -> tuple[Tensor, dict[str, Tensor]]:
        cfg = self.config
        sim = similarity_maps(qb.matching, nm.matching, cfg.clip_negative_scores) * self.log_temperature.float().exp()
        gt = ex.tile_T_q.to(sim.device)
        temperature = self.log_temperature.detach().exp()
        if not bool(qb.valid.any()):  # nothing to align: a zero loss that keeps the graph connected
            return sim.sum() * 0, {"temperature": temperature, "valid_query": torch.tensor(0.0)}
        n = cfg.num_poses if train else cfg.val_num_poses
        samples = sample_poses_ransac(sim.detach(), qb.points, qb.valid, ex.tile, n, cfg.retries, generator)
        cands = Pose2(torch.cat([gt.angle[None], samples.angle]), torch.cat([gt.t[None], samples.t]))
        map_valid = nm.valid if cfg.mask_out_of_map else None
        scores = score_poses(sim, qb.points, qb.valid, cands, ex.tile, map_valid=map_valid)
        loss = info_nce(scores)
        point_nll = None
        if cfg.point_loss_weight > 0:
            point_nll = point_loss(sim, qb.points, qb.valid, gt, ex.tile)
            loss = loss + cfg.point_loss_weight * point_nll
        with torch.no_grad():
            best = int(scores[1:].argmax())
            metrics = pose_metrics(samples[best], samples, gt)
            metrics["gt_top1"] = (scores.argmax() == 0).float()
            metrics["temperature"] = temperature
            metrics["valid_query"] = qb.valid.float().mean()
            metrics["valid_map"] = nm.valid.float().mean()
            if point_nll is not None:
                metrics["point_nll"] = point_nll.detach()
        return loss, metrics
