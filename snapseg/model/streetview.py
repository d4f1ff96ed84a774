"""Ground-level encoder: lift image features into BEV columns of K height planes.

For every 3D point of a column: project into the views (feature-map cameras), keep the closest
``views_per_point`` views that see it, read C features (bilinear) and D depth-bin scores (bilinear
in the image, linear in log-depth: trilinear), pool across views with softmax(score) weights into
[mean (C), variance (C), max score (1)], apply an MLP, then take the max over the valid points of
the column. Columns are processed in chunks, under gradient checkpointing unless
``checkpoint_lifting`` is off, so no tensor of size columns x K x C exists beyond one chunk.

Ablations (MapperConfig, defaults = the above): ``monocular_prior`` "none" (uniform view weights, no score
channel) or "ray_mlp" (each observation's feature plus an MLP of [feature, log10 depth, unit camera ray],
uniform weights, no score channel); ``fusion_variance`` off; ``column_pooling`` "mean" or "depth"; the
fixed-height plane (one plane per column) is chosen by the caller's heights ``z``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F
from torch.utils.checkpoint import checkpoint

from snapseg.geo.cameras import Camera
from snapseg.geo.geometry import Pose3

from .config import MapperConfig


def bilinear_gather(table: Tensor, hw: tuple[int, int], view: Tensor, uv: Tensor) -> Tensor:
    """Bilinear lookup with border clamp (grid_sample align_corners=False convention).

    table (V*h*w, F) flattened feature maps; view (...) view indices; uv (..., 2) pixel coordinates
    (corner convention) in the feature maps -> (..., F). The four taps are one weighted ``embedding_bag``
    sum, which never materialises the taps (bench/bench_lifting.py: 9x faster than four gathers on CPU, 3.5x
    with the backward).
    """
    h, w = hw
    x, y = uv[..., 0] - 0.5, uv[..., 1] - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    ax, ay = x - x0, y - y0
    x0, y0 = x0.long(), y0.long()
    x1, y1 = (x0 + 1).clamp(0, w - 1), (y0 + 1).clamp(0, h - 1)
    x0, y0 = x0.clamp(0, w - 1), y0.clamp(0, h - 1)
    base = view * (h * w)
    rows = torch.stack([base + y0 * w + x0, base + y0 * w + x1, base + y1 * w + x0, base + y1 * w + x1], -1)
    wts = torch.stack([(1 - ay) * (1 - ax), (1 - ay) * ax, ay * (1 - ax), ay * ax], -1).to(table.dtype)
    out = F.embedding_bag(rows.reshape(-1, 4), table, per_sample_weights=wts.reshape(-1, 4), mode="sum")
    return out.reshape(*view.shape, table.shape[1])


def depth_score(scores: Tensor, depth: Tensor, dmin: float, dmax: float) -> Tensor:
    """Read D log-spaced bin scores (..., D) at metric depths (...): linear in log-depth, clamped."""
    d = scores.shape[-1]
    t = torch.log(depth.clamp(dmin, dmax) / dmin) / math.log(dmax / dmin)
    u = t * (d - 1)
    i0 = torch.floor(u).long().clamp(0, d - 2)
    a = u - i0
    s0 = scores.gather(-1, i0[..., None])[..., 0]
    s1 = scores.gather(-1, (i0 + 1)[..., None])[..., 0]
    return (1 - a) * s0 + a * s1


class ColumnLifter(nn.Module):
    """Image features of V posed views -> BEV columns (M, C) + validity (M,)."""

    def __init__(self, config: MapperConfig):
        super().__init__()
        c = config.feature_dim
        self.config = config
        n_in = (2 if config.fusion_variance else 1) * c + (config.monocular_prior == "occupancy")
        self.mlp = nn.Sequential(nn.Linear(n_in, config.fusion_hidden), nn.ReLU(), nn.Linear(config.fusion_hidden, c))
        layers = [self.mlp[0], self.mlp[2]]
        if config.monocular_prior == "ray_mlp":  # ablation (d): conditions each observation on its ray
            self.ray_mlp = nn.Sequential(
                nn.Linear(c + 4, config.fusion_hidden), nn.ReLU(), nn.Linear(config.fusion_hidden, c)
            )
            layers += [self.ray_mlp[0], self.ray_mlp[2]]
        for layer in layers:
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(
        self, xy: Tensor, z: Tensor, feats: Tensor, scores: Tensor, cameras: Camera, F_T_cam: Pose3
    ) -> tuple[Tensor, Tensor]:
        """xy (M, 2) column positions and z (K,) plane heights in frame F; feats (V, C, h, w) and
        scores (V, D, h, w) per view; cameras (V,) of the feature maps; F_T_cam (V,) view poses.
        Returns features (M, C) (0 where invalid) and validity (M,)."""
        v, _, h, w = feats.shape
        table = torch.cat([feats, scores.to(feats.dtype)], 1).permute(0, 2, 3, 1).reshape(v * h * w, -1)
        cam_T_F = F_T_cam.inverse()
        n = self.config.chunk_cells
        outs, valids = [], []
        for s in range(0, xy.shape[0], n):
            args = (xy[s : s + n], z, table, (h, w), cameras, cam_T_F, F_T_cam.t)
            if self.config.checkpoint_lifting and torch.is_grad_enabled() and table.requires_grad:
                f, m = checkpoint(self._chunk, *args, use_reentrant=False)
            else:
                f, m = self._chunk(*args)
            outs.append(f)
            valids.append(m)
        return torch.cat(outs), torch.cat(valids)

    def _chunk(
        self,
        xy: Tensor,
        z: Tensor,
        table: Tensor,
        hw: tuple[int, int],
        cameras: Camera,
        cam_T_F: Pose3,
        centers: Tensor,
    ) -> tuple[Tensor, Tensor]:
        cfg = self.config
        m, k, c = xy.shape[0], z.shape[0], cfg.feature_dim
        p = torch.cat([xy[:, None, :].expand(m, k, 2), z[None, :, None].expand(m, k, 1)], -1).reshape(-1, 3)
        v = centers.shape[0]
        p_cam = cam_T_F.transform(p[None].expand(v, -1, -1))  # (V, P, 3)
        uv, vis = cameras.project(p_cam)
        uv, vis, depth = uv.transpose(0, 1), vis.transpose(0, 1), p_cam[..., 2].transpose(0, 1)  # (P, V, ...)
        ray = p_cam.transpose(0, 1) if cfg.monocular_prior == "ray_mlp" else None  # (P, V, 3) camera frame
        uv, vis, depth, ray, idx, ok = self._closest_views(p, centers, uv, vis, depth, ray)
        valid = vis.any(1) & ok
        sel = torch.nonzero(valid, as_tuple=True)[0]  # only points seen by a kept view are sampled
        uv, idx, vis, depth = uv[sel], idx[sel], vis[sel], depth[sel]
        uv = uv.masked_fill(~vis[..., None], 0.0)  # no stray coordinates from unseen views
        sampled = bilinear_gather(table, hw, idx, uv)  # (S, Kv, C + D)
        f = sampled[..., :c]
        if cfg.monocular_prior == "occupancy":
            s = depth_score(sampled[..., c:].float(), depth.float(), cfg.depth_min, cfg.depth_max)
            wts = torch.softmax(s.masked_fill(~vis, -math.inf), 1)
        else:  # ablations (b)-(d): every visible view counts the same
            if ray is not None:  # (d): f + MLP([f, log10 depth, unit ray])
                r = ray[sel]
                r = r / r.norm(dim=-1, keepdim=True).clamp_min(1e-5)
                logd = torch.log10(depth.clamp(0.1, 100.0))[..., None]
                f = f + self.ray_mlp(torch.cat([f, logd.to(f.dtype), r.to(f.dtype)], -1))
            wts = vis.to(f.dtype) / vis.sum(1, keepdim=True).clamp_min(1).to(f.dtype)
        mean = (wts[..., None] * f).sum(1)
        parts = [mean]
        if cfg.fusion_variance:
            parts.append((wts[..., None] * (f - mean[:, None]) ** 2).sum(1))
        if cfg.monocular_prior == "occupancy":
            smax = s.masked_fill(~vis, -math.inf).amax(1)
            parts.append(smax[:, None].to(mean.dtype))
        x = torch.cat(parts, -1)
        y = self.mlp(x).float()
        return self._pool_columns(y, valid, sel, m, k, smax if cfg.monocular_prior == "occupancy" else None)

    def _closest_views(
        self, p: Tensor, centers: Tensor, uv: Tensor, vis: Tensor, depth: Tensor, ray: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None, Tensor, Tensor]:
        """Keep each point's ``views_per_point`` closest seeing views: (uv, vis, depth, ray, view index, ok),
        per point (P, Kv, ...); ``ok`` (P,) drops points farther than ``max_view_distance`` from every view."""
        cfg = self.config
        v = centers.shape[0]
        ok = torch.ones_like(vis[:, 0])  # optional distance filter
        if v > cfg.views_per_point:
            dist = torch.cdist(p, centers).masked_fill(~vis, math.inf)  # (P, V)
            dist, idx = dist.topk(cfg.views_per_point, dim=1, largest=False)
            uv = uv.gather(1, idx[..., None].expand(-1, -1, 2))
            depth = depth.gather(1, idx)
            if ray is not None:
                ray = ray.gather(1, idx[..., None].expand(-1, -1, 3))
            vis = torch.isfinite(dist)
            if cfg.max_view_distance is not None:
                ok = dist[:, 0] <= cfg.max_view_distance
        else:
            idx = torch.arange(v, device=p.device).expand(p.shape[0], v)
        return uv, vis, depth, ray, idx, ok

    def _pool_columns(
        self, y: Tensor, valid: Tensor, sel: Tensor, m: int, k: int, smax: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """Features (S, C) of the sampled points ``sel`` of M columns of K points -> (M, C) column features and
        (M,) validity, by the configured column pooling (max; mean; or depth-score softmax, from ``smax``)."""
        cfg = self.config
        c = cfg.feature_dim
        any_valid = valid.reshape(m, k).any(1)
        if cfg.column_pooling == "mean":  # the vertical-pooling ablation: mean over the column's valid points
            y = torch.zeros(valid.shape[0], c, dtype=y.dtype, device=y.device).index_copy(0, sel, y)
            n = valid.reshape(m, k).sum(1, keepdim=True).clamp_min(1).to(y.dtype)
            return y.reshape(m, k, c).sum(1) / n, any_valid
        if cfg.column_pooling == "depth":  # weights: softmax over the column's points of their best depth score
            w = torch.full((valid.shape[0],), -math.inf, dtype=y.dtype, device=y.device).index_copy(
                0, sel, smax.float()
            )
            w = torch.softmax(w.reshape(m, k), 1).nan_to_num(0.0).reshape(-1)[sel]
            y = torch.zeros(valid.shape[0], c, dtype=y.dtype, device=y.device).index_copy(0, sel, y * w[:, None])
            return y.reshape(m, k, c).sum(1), any_valid
        y = torch.full((valid.shape[0], c), -math.inf, dtype=y.dtype, device=y.device).index_copy(0, sel, y)
        y = y.reshape(m, k, c).amax(1)
        return y.masked_fill(~any_valid[:, None], 0), any_valid
