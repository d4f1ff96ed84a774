"""Figures of `snapseg localize`: recall curves and neural maps with their queries (matplotlib Figures;
the caller saves them)."""

from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure

from snapseg.model.map_colors import pca_rgb

from .metrics import recall_curve
from .records import QueryRecord


def recall_figure(errors: dict[str, tuple[np.ndarray, np.ndarray]], max_m: float, max_deg: float):
    """Joint recall (%) vs the (scaled) thresholds, one curve per solver/modality name."""
    fig = Figure(figsize=(5.5, 4), layout="constrained")
    ax = fig.add_subplot()
    for name, (dt, dr) in errors.items():
        s, r = recall_curve(dt, dr, max_m, max_deg, steps=201)
        ax.plot(s * max_m, r, label=name)
    ax.set_xlabel(f"position threshold (m); rotation threshold = {max_deg / max_m:g} deg per m")
    ax.set_ylabel("recall (%)")
    ax.set_xlim(0, max_m)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def map_figure(nmap, records: list[QueryRecord], title: str = ""):
    """A neural map (PCA-to-RGB, tile frame) with each query's GT (green) and predicted (red) camera
    position and heading (the optical axis, +y of the query gravity frame)."""
    tile = nmap.tile
    rgb = pca_rgb([(nmap.features.detach().cpu().numpy(), nmap.valid.cpu().numpy())], (2, 98))[0]
    aspect = tile.width / tile.length
    fig = Figure(figsize=(10, max(2.5, 10 * aspect + 0.8)), layout="constrained")
    ax = fig.add_subplot()
    ax.imshow(rgb, origin="lower", extent=(-tile.length / 2, tile.length / 2, -tile.width / 2, tile.width / 2))
    arrow = 0.08 * tile.length
    for r in records:
        for x, y, yaw, color in ((r.gt_x, r.gt_y, r.gt_yaw_deg, "lime"), (r.pred_x, r.pred_y, r.pred_yaw_deg, "red")):
            a = math.radians(yaw)
            dx, dy = -math.sin(a) * arrow, math.cos(a) * arrow  # R(yaw) @ (0, 1)
            ax.annotate("", xy=(x + dx, y + dy), xytext=(x, y), arrowprops=dict(arrowstyle="->", color=color, lw=1.5))
            ax.plot([x], [y], "o", color=color, ms=3)
        ax.plot([r.gt_x, r.pred_x], [r.gt_y, r.pred_y], "-", color="white", lw=0.5)
    ax.set_xlim(-tile.length / 2 - arrow, tile.length / 2 + arrow)
    ax.set_ylim(-tile.width / 2 - arrow, tile.width / 2 + arrow)
    ax.set_aspect("equal")
    ax.set_xlabel("tile x (m)")
    ax.set_ylabel("tile y (m)")
    ax.set_title(title or "GT (green) and predicted (red) query poses", fontsize=9)
    return fig
