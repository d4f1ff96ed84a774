"""Coloured preview of a raster: surface colours, object classes drawn over them, and a legend."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from snapseg.data.classes import CLASS_COLORS, NO_LABEL_COLOR, OBJECT_CLASSES, SURFACE_CLASSES
from snapseg.infra.atomic import atomic_path

from .core import RasterResult

OBSERVED_COLOR = (40, 40, 90)  # observed cell without a surface label


def raster_rgb(result: RasterResult) -> np.ndarray:
    """(rows, cols, 3) uint8: unobserved black, observed-without-surface grey, surface class colour,
    and object classes over it (a later class of OBJECT_CLASSES over an earlier one). Row 0 = tile y = -W/2."""
    rgb = np.zeros(result.surface.shape + (3,), np.uint8)
    rgb[:] = NO_LABEL_COLOR
    rgb[result.observed] = OBSERVED_COLOR
    for k, name in enumerate(SURFACE_CLASSES):
        rgb[result.surface == k] = CLASS_COLORS[name]
    for k, name in enumerate(OBJECT_CLASSES):
        rgb[result.objects[..., k]] = CLASS_COLORS[name]
    return rgb


def write_preview(result: RasterResult, path: str | Path, title: str = "") -> Path:
    """Write a PNG of :func:`raster_rgb` (tile +y up, +x right) with a legend, atomically."""
    import matplotlib  # lazy: matplotlib with the Agg backend chosen before pyplot, at the first --preview

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    rows, cols = result.surface.shape
    t = result.tile
    fig, ax = plt.subplots(figsize=(min(16.0, max(6.0, cols / 25)), min(16.0, max(3.0, rows / 25)) + 1.6))
    ax.imshow(
        raster_rgb(result),
        origin="lower",
        interpolation="nearest",
        extent=(-t.length / 2, t.length / 2, -t.width / 2, t.width / 2),
    )
    ax.set_xlabel("tile x (m)")
    ax.set_ylabel("tile y (m)")
    ax.set_title(title or f"tile ({t.cx:.2f}, {t.cy:.2f}), yaw {np.degrees(t.yaw):.1f} deg, {t.cell} m cells")
    entries = [("not observed", NO_LABEL_COLOR), ("observed, no surface", OBSERVED_COLOR)]
    entries += [(n, CLASS_COLORS[n]) for n in SURFACE_CLASSES + OBJECT_CLASSES]
    handles = [Patch(facecolor=np.array(c) / 255, edgecolor="k", linewidth=0.5, label=n) for n, c in entries]
    fig.legend(handles=handles, loc="lower center", ncol=6, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return Path(path)
