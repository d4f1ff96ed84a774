"""Report figures. Each function returns a matplotlib Figure (no pyplot state); the caller saves it.

Rasters are drawn in the tile raster layout: row 0 (tile y = -W/2) at the top, col 0 (tile x = -L/2) at
the left. Class colours come from snapseg.data.classes.CLASS_COLORS; cells not scored are NO_LABEL_COLOR.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from snapseg.data.classes import CLASS_COLORS, CLASSES, NO_LABEL_COLOR, NO_SURFACE, NUM_SURFACE
from snapseg.model.map_colors import pca_rgb

_RGB = np.array([CLASS_COLORS[c] for c in CLASSES], np.uint8)
METRIC_NAMES = {"ap": "average precision", "mean_ap": "mean AP", "calibrated_mean_f1": "calibrated mean F1"}


def _rgb01(name: str) -> tuple[float, float, float]:
    return tuple(v / 255 for v in CLASS_COLORS[name])


def class_image(surface: np.ndarray, objects: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(R, W) surface ids + (R, W, 5) objects + (R, W) mask -> (R, W, 3) uint8: the surface colour, painted
    over by the colour of the last object class present (rarer classes come last), black where not valid."""
    img = np.empty(surface.shape + (3,), np.uint8)
    img[:] = NO_LABEL_COLOR
    s = surface != NO_SURFACE
    img[s] = _RGB[surface[s].astype(np.int64)]
    for k in range(objects.shape[-1]):
        img[objects[..., k]] = _RGB[NUM_SURFACE + k]
    img[~valid] = NO_LABEL_COLOR
    return img


def cell_classes(surface: np.ndarray, objects: np.ndarray) -> np.ndarray:
    """One class id (0-9) per cell for colouring: the last object present, else the surface, else -1."""
    out = np.where(surface != NO_SURFACE, surface.astype(np.int64), -1)
    for k in range(objects.shape[-1]):
        out = np.where(objects[..., k], NUM_SURFACE + k, out)
    return out


def _legend(fig: Figure, names: Sequence[str] = CLASSES) -> None:
    fig.legend(
        handles=[Patch(color=_rgb01(n), label=n) for n in names],
        loc="lower center",
        ncol=min(len(names), 5),
        fontsize=8,
        frameon=False,
    )


def class_bars(reports: dict[str, dict], metric: str = "recall") -> Figure:
    """Grouped per-class bars of ``metric`` (a class entry key: "recall", "ap", ...) for each labelled report
    (e.g. pretrained, the controls, the trivial row). Classes without support (null) are marked "n/a" instead
    of drawn as 0."""
    fig = Figure(figsize=(11, 4), layout="constrained")
    ax = fig.add_subplot()
    n = len(reports)
    width = 0.8 / max(n, 1)
    x = np.arange(len(CLASSES))
    for i, (label, rep) in enumerate(reports.items()):
        vals = [rep["classes"][c].get(metric) for c in CLASSES]
        pos = x - 0.4 + width * (i + 0.5)
        ax.bar(
            pos,
            [np.nan if v is None else v for v in vals],
            width,
            label=f"{label} (mean {_fmt(rep.get('mean_' + metric))})",
        )
        for p, v in zip(pos, vals):
            if v is None:
                ax.text(p, 0.01, "n/a", ha="center", va="bottom", fontsize=7, rotation=90)
    ax.set_xticks(x, CLASSES, rotation=30, ha="right")
    ax.set_ylim(0, 1.05)
    name = METRIC_NAMES.get(metric, metric)
    ax.set_ylabel(name)
    ax.axvline(NUM_SURFACE - 0.5, color="0.6", lw=0.8, ls="--")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(f"per-class {name} (surfaces | objects)")
    return fig


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def raster_comparison(tiles: Sequence[dict], titles: Sequence[str], predicted: str = "prediction") -> Figure:
    """GT (top) vs prediction (bottom, titled ``predicted``) per tile. ``tiles``: prediction-file dicts with
    surface, objects, gt_surface, gt_objects, valid_objects (cells shown) and map_valid."""
    n = len(tiles)
    rows, cols = tiles[0]["gt_surface"].shape if n else (1, 4)
    fig = Figure(figsize=(10, max(1.0, 2 * n * 10 * rows / cols + 0.8 * n + 0.6)), layout="constrained")
    axes = fig.subplots(2 * n, 1, squeeze=False)[:, 0] if n else []
    for i, (t, title) in enumerate(zip(tiles, titles)):
        shown = t["valid_objects"]
        gt = class_image(np.where(t["valid"], t["gt_surface"], NO_SURFACE), t["gt_objects"], shown)
        pred = class_image(t["surface"], t["objects"], shown)
        for ax, img, what in ((axes[2 * i], gt, "ground truth"), (axes[2 * i + 1], pred, predicted)):
            ax.imshow(img, interpolation="nearest")
            ax.set_title(f"{title}: {what}", fontsize=8)
            ax.set_axis_off()
    _legend(fig)
    fig.get_layout_engine().set(rect=(0, 0.08, 1, 0.92))
    return fig


def neural_map_pca(maps: Sequence[tuple[np.ndarray, np.ndarray]], titles: Sequence[str], seed: int = 0) -> Figure:
    """PCA-to-RGB rendering of neural maps, one row per map."""
    n = len(maps)
    rows, cols = maps[0][1].shape if n else (1, 4)
    fig = Figure(figsize=(10, max(1.0, n * (10 * rows / cols + 0.4))), layout="constrained")
    axes = fig.subplots(max(n, 1), 1, squeeze=False)[:, 0]
    for ax, img, title in zip(axes, pca_rgb(maps, seed=seed), titles):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(f"{title}: neural map (PCA to RGB)", fontsize=8)
        ax.set_axis_off()
    return fig


def tsne_points(
    maps: Sequence[tuple[np.ndarray, np.ndarray]], per_class: int = 200, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Sample up to ``per_class`` cells of every class from [(features (C, R, W), class ids (R, W), -1 =
    skip)] -> (features (N, C) float32, class ids (N,))."""
    feats = np.concatenate([f.reshape(f.shape[0], -1).T for f, _ in maps]) if maps else np.zeros((0, 1))
    ids = np.concatenate([c.reshape(-1) for _, c in maps]) if maps else np.zeros(0, np.int64)
    rng = np.random.default_rng(seed)
    keep = []
    for k in range(len(CLASSES)):
        idx = np.flatnonzero(ids == k)
        keep.append(rng.choice(idx, size=min(per_class, len(idx)), replace=False))
    keep = np.sort(np.concatenate(keep)).astype(np.int64)
    return feats[keep].astype(np.float32), ids[keep]


def tsne_figure(features: np.ndarray, class_ids: np.ndarray, seed: int = 0, max_iter: int = 500) -> Figure:
    """2D t-SNE of neural-map cells (N, C) coloured by GT class (paper Fig. 5, left)."""
    from sklearn.manifold import TSNE  # lazy: scikit-learn (2-4 s) only for the t-SNE figure

    fig = Figure(figsize=(6, 6), layout="constrained")
    ax = fig.add_subplot()
    n = len(features)
    if n >= 5:
        emb = TSNE(
            n_components=2, perplexity=min(30.0, (n - 1) / 3), init="pca", max_iter=max_iter, random_state=seed
        ).fit_transform(features)
        for k, name in enumerate(CLASSES):
            m = class_ids == k
            if m.any():
                ax.scatter(
                    emb[m, 0],
                    emb[m, 1],
                    s=4,
                    color=_rgb01(name),
                    label=f"{name} ({m.sum()})",
                    edgecolors="0.3" if name == "crosswalk" else "none",
                    linewidths=0.2,
                )
        ax.legend(fontsize=7, markerscale=3, loc="best")
    else:
        ax.text(0.5, 0.5, "too few labelled cells for t-SNE", ha="center", va="center", transform=ax.transAxes)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title("t-SNE of neural-map cells by GT class", fontsize=9)
    return fig


def label_efficiency(rows: Sequence[dict], metric: str = "mean_recall") -> Figure:
    """``metric`` against the number of labelled train tiles, one line per mode (the trivial rows dashed).
    ``rows``: sweep rows with mode, num_train_tiles and the metric."""
    fig = Figure(figsize=(6, 4), layout="constrained")
    ax = fig.add_subplot()
    for mode in sorted({r["mode"] for r in rows}):
        pts = sorted((r["num_train_tiles"], r[metric]) for r in rows if r["mode"] == mode and r.get(metric) is not None)
        if pts:
            x, y = zip(*pts)
            ax.plot(x, y, "o--" if mode == "trivial" else "o-", label=mode, color="0.5" if mode == "trivial" else None)
    ax.set_xlabel("labelled train tiles")
    ax.set_ylabel(METRIC_NAMES.get(metric, metric.replace("_", " ")))
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("label efficiency")
    return fig
