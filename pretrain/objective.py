"""The contrastive alignment objective: InfoNCE over [GT pose, RANSAC hard negatives], and its metrics.

Per map: the neural map is built once; per query of that map: query BEV -> similarity maps q . M
(ReLU-clipped as the paper, or plain), scaled by exp(tau) (tau a learnable log inverse temperature) ->
RANSAC poses sampled from the similarity softmax (no gradient) -> scores E(T) of [GT, samples] ->
loss = -log_softmax(E)[0] (+ the optional dense point loss). The map's loss is the mean over its
queries. Metrics use the best-scoring SAMPLE (the GT is excluded from the prediction).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from snapseg.geo.geometry import Pose2
from snapseg.geo.tiles import Tile
from snapseg.model import NeuralMap, NeuralMapper, QueryBEV
from snapseg.model.pose_search import footprint_valid, info_nce, sample_poses_ransac, score_poses, similarity_maps

from .config import PretrainConfig
from .datamodule import Example

THRESHOLDS = ((1.0, 2.0), (2.0, 5.0), (5.0, 10.0))  # (metres, degrees)
MASKED_LOGIT = -1e4  # added to the logits of unobserved cells: exp() underflows to exactly 0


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


def point_loss(
    sim: Tensor, q_points: Tensor, q_valid: Tensor, gt: Pose2, tile: Tile, map_valid: Tensor | None = None
) -> Tensor:
    """Dense correspondence NLL: mean over valid query cells whose GT location lies inside the map of
    -bilinear(log_softmax over map cells of sim[n], grid(gt p_n)). sim (N, rows, cols) scaled logits.
    With ``map_valid`` (rows, cols), the softmax runs over the valid cells only and query cells whose GT
    bilinear footprint touches an invalid cell are left out."""
    n, rows, cols = sim.shape
    uv = tile.tile_to_grid(gt.to(sim.device).transform(q_points.to(sim.device)))
    inside = (uv[:, 0] >= 0.5) & (uv[:, 0] <= cols - 0.5) & (uv[:, 1] >= 0.5) & (uv[:, 1] <= rows - 0.5)
    keep = q_valid.to(sim.device) & inside
    if map_valid is not None:
        map_valid = map_valid.to(sim.device)
        keep &= footprint_valid(map_valid, uv)
        sim = sim + (~map_valid) * MASKED_LOGIT  # out of the softmax, yet finite for the bilinear reads
    if not bool(keep.any()):
        return sim.sum() * 0
    logp = torch.log_softmax(sim.reshape(n, -1), dim=1).reshape(n, rows, cols)
    return -score_poses(logp, q_points, keep, gt, tile)


def point_rank(
    sim: Tensor, q_points: Tensor, q_valid: Tensor, gt: Pose2, tile: Tile, map_valid: Tensor | None = None
) -> Tensor:
    """Mean over valid query points whose GT location lies on an observed map cell of the share of observed
    cells whose similarity beats that point's similarity at its GT cell (0 = perfect, 0.5 = chance).
    A smooth read-out of how far the matching features are from localizing."""
    n, rows, cols = sim.shape
    with torch.no_grad():
        uv = tile.tile_to_grid(gt.to(sim.device).transform(q_points.to(sim.device)))
        col, row = uv[:, 0].floor().long(), uv[:, 1].floor().long()
        ok = q_valid.to(sim.device) & (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
        valid = torch.ones(rows, cols, dtype=torch.bool, device=sim.device) if map_valid is None else map_valid
        ok[ok.clone()] &= valid[row[ok], col[ok]]
        if not bool(ok.any()):
            return sim.new_tensor(float("nan"))
        idx = torch.nonzero(ok, as_tuple=True)[0]
        at_gt = sim[idx, row[idx], col[idx]]
        better = ((sim[idx] > at_gt[:, None, None]) & valid[None]).sum((1, 2)).float()
        return (better / valid.sum()).mean()


def far_from_gt(q_points: Tensor, gt: Pose2, tile: Tile, radius: float) -> Tensor:
    """(N, rows, cols) bool: map cells farther than ``radius`` metres from query point n's GT location."""
    rows, cols = tile.shape
    g = gt.transform(q_points.to(gt.t.device, torch.float32))  # (N, 2) tile frame
    centers = torch.as_tensor(tile.cell_centers("tile", dtype="float32"), device=g.device)  # (rows, cols, 2)
    return (centers[None] - g[:, None, None]).square().sum(-1) > radius * radius


class PoseObjective(nn.Module):
    """Holds the learnable log-temperature; ``forward`` returns (loss, metrics) for one map and its queries."""

    def __init__(self, config: PretrainConfig):
        super().__init__()
        self.config = config
        self.log_temperature = nn.Parameter(torch.tensor(float(config.init_log_temperature)))

    def curriculum_radius(self, step: int, tile: Tile) -> float | None:
        """Correspondence radius (m) at ``step``: grows linearly from config.curriculum_radius to the
        tile's diagonal over config.curriculum_steps; None (no restriction) after that or when off."""
        cfg = self.config
        if cfg.curriculum_radius is None or step >= cfg.curriculum_steps:
            return None
        full = math.hypot(tile.length, tile.width)
        return cfg.curriculum_radius + (full - cfg.curriculum_radius) * step / max(1, cfg.curriculum_steps)

    def forward(
        self, mapper: NeuralMapper, ex: Example, train: bool, generator: torch.Generator | None = None, step: int = 0
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Loss = mean over the example's queries; metrics averaged over its "query" queries, with
        ``view_loss`` / ``view_recall_*`` for held-out map views, and the counts of both (``queries``,
        ``view_queries``) that weigh them when examples are averaged."""
        cross = self.config.cross_modal_weight > 0
        nm = mapper.build_map(ex.tile, ex.views, ex.aerial, train=train, encode_dropped=cross)
        losses, per_source = [], {}
        for q in ex.queries:
            qb = mapper.build_query(q.view, z_offset=q.z_offset)
            with torch.autocast(qb.matching.device.type, enabled=False):  # similarity and scores in fp32
                loss, m = self.query_loss(nm, qb, q.tile_T_q, train, generator, step)
            losses.append(loss)
            m["loss"] = loss.detach()
            per_source.setdefault(q.source, []).append(m)
        metrics = _mean_metrics(per_source.get("query", []))
        for k, v in _mean_metrics(per_source.get("map_view", [])).items():
            if k == "loss" or k.startswith("recall"):
                metrics[f"view_{k}"] = v
        metrics["queries"] = torch.tensor(float(len(per_source.get("query", []))))
        metrics["view_queries"] = torch.tensor(float(len(per_source.get("map_view", []))))
        metrics["temperature"] = self.log_temperature.detach().exp()
        total = torch.stack(losses).mean()
        if cross and {"streetview", "aerial"} <= set(nm.planes):
            cross = self.cross_modal(mapper, nm, generator)
            metrics["cross_modal_nll"] = cross.detach()
            total = total + self.config.cross_modal_weight * cross
        return total, metrics

    def cross_modal(self, mapper: NeuralMapper, nm: NeuralMap, generator: torch.Generator | None = None) -> Tensor:
        """Map-to-map alignment of a tile's own ground-level and aerial planes (the pose is the identity):
        for ``cross_modal_cells`` random cells observed by both, -log softmax over the other plane's observed
        cells of the matching similarity (scaled by the temperature), at the same cell; both directions."""
        (fs, vs), (fa, va) = nm.planes["streetview"], nm.planes["aerial"]
        ms = mapper.match(fs.permute(1, 2, 0), vs).reshape(-1, mapper.config.matching_dim).float()
        ma = mapper.match(fa.permute(1, 2, 0), va).reshape(-1, mapper.config.matching_dim).float()
        vs, va = vs.reshape(-1), va.reshape(-1)
        both = torch.nonzero(vs & va, as_tuple=True)[0]
        if both.numel() == 0:
            return ms.sum() * 0
        pick = both[
            torch.randperm(both.numel(), generator=generator, device=both.device)[: self.config.cross_modal_cells]
        ]
        scale = self.log_temperature.float().exp()

        def nll(src: Tensor, dst: Tensor, dst_valid: Tensor) -> Tensor:
            logits = scale * src[pick] @ dst.T + (~dst_valid) * MASKED_LOGIT
            return torch.nn.functional.cross_entropy(logits, pick)

        return (nll(ms, ma, va) + nll(ma, ms, vs)) / 2

    def sampling_logits(
        self, sim: Tensor, nm: NeuralMap, qb: QueryBEV, gt: Pose2, map_valid: Tensor | None, train: bool, step: int
    ) -> Tensor:
        """The detached similarity the RANSAC poses are drawn from: unobserved map cells (``map_valid``) masked
        and, while training under the curriculum, cells beyond its radius of the GT position (kept only if some
        valid query point still has a candidate)."""
        logits = sim.detach()
        if map_valid is not None:
            logits = logits.masked_fill(~map_valid[None], -math.inf)
        radius = self.curriculum_radius(step, nm.tile) if train else None
        if radius is not None:
            local = logits.masked_fill(far_from_gt(qb.points, gt, nm.tile, radius), -math.inf)
            if bool((local.reshape(len(local), -1).amax(1) > -math.inf)[qb.valid].any()):
                logits = local
        return logits

    def query_loss(
        self,
        nm: NeuralMap,
        qb: QueryBEV,
        gt: Pose2,
        train: bool,
        generator: torch.Generator | None = None,
        step: int = 0,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """(loss, metrics) of one query BEV against one neural map with GT tile_T_q ``gt``: InfoNCE of the GT
        pose against RANSAC-sampled poses (plus the point loss when weighted), the pose metrics of the best."""
        cfg = self.config
        map_valid = nm.valid if cfg.mask_invalid_cells else None
        sim = similarity_maps(qb.matching, nm.matching, cfg.clip_negative_scores, map_valid)
        sim = sim * self.log_temperature.float().exp()
        gt = gt.to(sim.device)
        if not bool(qb.valid.any()):  # nothing to align: a zero loss that keeps the graph connected
            return sim.sum() * 0, {"valid_query": torch.tensor(0.0)}
        if map_valid is not None and not bool(map_valid.any()):  # a map with no observed cell (no view sees it)
            return sim.sum() * 0, {"valid_query": qb.valid.float().mean(), "valid_map": torch.tensor(0.0)}
        logits = self.sampling_logits(sim, nm, qb, gt, map_valid, train, step)
        n = cfg.num_poses if train else cfg.val_num_poses
        samples = sample_poses_ransac(logits, qb.points, qb.valid, nm.tile, n, cfg.retries, generator)
        cands = Pose2(torch.cat([gt.angle[None], samples.angle]), torch.cat([gt.t[None], samples.t]))
        off_map = sim.detach().mean((1, 2)) if cfg.off_map == "neutral" else None
        scores = score_poses(
            sim,
            qb.points,
            qb.valid,
            cands,
            nm.tile,
            map_valid=nm.valid if cfg.mask_out_of_map else None,
            off_map=off_map,
        )
        contrast = scores
        if cfg.exclude_near_gt is not None:
            dt, dr = samples.error(Pose2(gt.angle.expand(samples.shape), gt.t.expand(*samples.shape, 2)))
            near = (dt < cfg.exclude_near_gt[0]) & (dr < cfg.exclude_near_gt[1])
            contrast = torch.cat([scores[:1], scores[1:].masked_fill(near, -math.inf)])
        loss = info_nce(contrast)
        chance = math.log(int(torch.isfinite(contrast).sum()))  # InfoNCE of uniform scores
        point_nll = None
        if cfg.point_loss_weight > 0:
            point_nll = point_loss(sim, qb.points, qb.valid, gt, nm.tile, map_valid)
            loss = loss + cfg.point_loss_weight * point_nll
            cells = nm.valid.numel() if map_valid is None else int(map_valid.sum())
            chance += cfg.point_loss_weight * math.log(max(1, cells))
        with torch.no_grad():
            best = int(scores[1:].argmax())
            metrics = pose_metrics(samples[best], samples, gt)
            metrics["gt_top1"] = (scores.argmax() == 0).float()
            metrics["loss_chance"] = torch.tensor(chance)
            metrics["point_rank"] = point_rank(sim, qb.points, qb.valid, gt, nm.tile, map_valid)
            metrics["valid_query"] = qb.valid.float().mean()
            metrics["valid_map"] = nm.valid.float().mean()
            if point_nll is not None:
                metrics["point_nll"] = point_nll.detach()
        return loss, metrics


def _mean_metrics(items: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    keys = sorted({k for m in items for k in m})
    return {k: torch.stack([m[k].float() for m in items if k in m]).mean() for k in keys}
