"""Checks of saved figures: the PNG is the figure that was drawn (size), has the expected panels (axes), and
each panel holds drawn data (pixels read back from the PNG), not a blank canvas.

Figures are caught on their way to disk by a spy (``FigureSpy``) so that the axes boxes are known; the
pixels themselves come from the PNG file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.image import imread


class FigureSpy:
    """Wraps a figure-saving function ``save(fig, path, ...)``: remembers {file name: figure}."""

    def __init__(self, save):
        self.save, self.figures = save, {}

    def __call__(self, fig, path, *args, **kwargs):
        self.save(fig, path, *args, **kwargs)
        self.figures[Path(path).name] = fig


def read_png(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a PNG (alpha dropped)."""
    img = imread(str(path))
    assert img.ndim == 3 and img.shape[2] in (3, 4), img.shape
    return np.round(img[..., :3] * 255).astype(np.uint8)


def _box(fig, bbox, shape) -> tuple[slice, slice]:
    """A figure-fraction Bbox -> (rows, cols) slices of an image of ``shape``."""
    h, w = shape[:2]
    return (
        slice(int(np.ceil((1 - bbox.y1) * h)), int((1 - bbox.y0) * h)),
        slice(int(np.ceil(bbox.x0 * w)), int(bbox.x1 * w)),
    )


def panel_pixels(path: str | Path, fig, dpi: float, inset: float = 0.0) -> list[np.ndarray]:
    """Pixels (K, 3) of every axes of ``fig`` (saved at ``dpi`` into ``path``), legends inside an axes
    left out; ``inset`` trims that share of the box on every side (to skip frames and ticks)."""
    img = read_png(path)
    w_in, h_in = fig.get_size_inches()
    # the PNG is this figure: its size in pixels is the figure's size at the saving dpi
    assert abs(img.shape[1] - w_in * dpi) <= 2 and abs(img.shape[0] - h_in * dpi) <= 2, (img.shape, w_in, h_in)
    out = []
    for ax in fig.axes:
        b = ax.get_position()  # after the layout engine and apply_aspect ran while saving
        b = type(b).from_extents(
            b.x0 + inset * b.width, b.y0 + inset * b.height, b.x1 - inset * b.width, b.y1 - inset * b.height
        )
        rows, cols = _box(fig, b, img.shape)
        keep = np.zeros(img.shape[:2], bool)
        keep[rows, cols] = True
        leg = ax.get_legend()
        if leg is not None:
            lb = leg.get_window_extent().transformed(fig.transFigure.inverted())
            lr, lc = _box(fig, lb, img.shape)
            keep[max(0, lr.start - 2) : lr.stop + 2, max(0, lc.start - 2) : lc.stop + 2] = False
        out.append(img[keep])
    return out


def legend_pixels(path: str | Path, ax) -> np.ndarray:
    """Pixels (K, 3) of the legend of ``ax`` in the saved PNG ``path``."""
    img = read_png(path)
    fig = ax.figure
    lr, lc = _box(fig, ax.get_legend().get_window_extent().transformed(fig.transFigure.inverted()), img.shape)
    return img[lr, lc].reshape(-1, 3)


def colours(pixels: np.ndarray) -> int:
    """Number of distinct RGB colours."""
    return len(np.unique(pixels.reshape(-1, 3), axis=0))


def has_colour(pixels: np.ndarray, rgb, tol: int = 6, min_pixels: int = 5) -> bool:
    """Whether at least ``min_pixels`` pixels are within ``tol`` (per channel, 0-255) of ``rgb``."""
    rgb = np.asarray(rgb, np.int16)
    return int((np.abs(pixels.astype(np.int16) - rgb).max(-1) <= tol).sum()) >= min_pixels


def not_background(pixels: np.ndarray, background=(255, 255, 255)) -> float:
    """Share of the pixels that differ from the figure background."""
    return float((np.abs(pixels.astype(np.int16) - np.asarray(background)).max(-1) > 8).mean())


def tab_colour(i: int) -> tuple[int, int, int]:
    """matplotlib's default colour cycle, entry i, as 0-255 RGB."""
    import matplotlib as mpl
    from matplotlib.colors import to_rgb

    c = mpl.rcParams["axes.prop_cycle"].by_key()["color"][i]
    return tuple(round(v * 255) for v in to_rgb(c))


def check_report_figures(fig_dir: Path, figures: dict, num_tiles: int, num_reports: int, trained: bool) -> None:
    """The 5 figures of a fine-tuning report (finetune.report.render_figures), each PNG checked for its panels
    and drawn data. ``trained``: the head has learnt, so its predictions are not one class everywhere."""
    assert sorted(figures) == ["ap.png", "neural_maps.png", "rasters.png", "recall.png", "tsne.png"]
    assert sorted(p.name for p in Path(fig_dir).glob("*.png")) == sorted(figures)
    # recall: one axes, one bar colour per report (pretrained, random, scratch ...), drawn outside the legend;
    # AP: the same, plus the trivial row's bars
    for name, groups in (("recall.png", num_reports), ("ap.png", num_reports + 1)):
        (bars,) = panel_pixels(fig_dir / name, figures[name], dpi=120, inset=0.01)
        assert all(has_colour(bars, tab_colour(i), min_pixels=30) for i in range(groups)), name
    # rasters: ground truth and prediction per test tile, each a class image with several classes
    panels = panel_pixels(fig_dir / "rasters.png", figures["rasters.png"], dpi=120, inset=0.05)
    assert len(panels) == 2 * num_tiles
    for i, px in enumerate(panels):
        if i % 2 == 0 or trained:
            assert colours(px) >= 3, i
        assert not_background(px) > 0.9, i
    # neural maps: one PCA-to-RGB panel per tile, smooth colours
    panels = panel_pixels(fig_dir / "neural_maps.png", figures["neural_maps.png"], dpi=120, inset=0.05)
    assert len(panels) == num_tiles and all(colours(px) > 50 for px in panels)
    # t-SNE: one axes; points of several classes (class colours) outside the legend
    (pts,) = panel_pixels(fig_dir / "tsne.png", figures["tsne.png"], dpi=120, inset=0.01)
    from snapseg.data.classes import CLASS_COLORS

    assert sum(has_colour(pts, rgb, tol=10, min_pixels=3) for rgb in CLASS_COLORS.values()) >= 3
