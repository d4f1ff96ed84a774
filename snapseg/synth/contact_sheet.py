"""A contact sheet per segment: a few map views with their class images, the aerial orthophoto with the
tile outlines, its class image and the LiDAR bird's-eye view coloured by class (numpy + OpenCV)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from snapseg.data.classes import CLASS_COLORS, CLASSES, NO_LABEL_COLOR, SYNTH_EXTRA_IDS
from snapseg.data.images import write_image

# figure colours of the synthetic ids >= 10 (car, terrain, curb, clutter, other_structure)
EXTRA_COLORS: dict[int, tuple[int, int, int]] = {
    10: (0, 0, 142),
    11: (152, 251, 152),
    12: (196, 196, 196),
    13: (120, 120, 0),
    14: (102, 102, 156),
}


def class_palette() -> np.ndarray:
    """(256, 3) uint8 colour of every class id (black for 255 and unknown ids)."""
    lut = np.zeros((256, 3), np.uint8)
    lut[:] = NO_LABEL_COLOR
    for i, name in enumerate(CLASSES):
        lut[i] = CLASS_COLORS[name]
    for i, c in EXTRA_COLORS.items():
        lut[i] = c
    return lut


def colorize(cls: np.ndarray) -> np.ndarray:
    """Class ids (H, W) -> RGB (H, W, 3) uint8."""
    return class_palette()[np.clip(cls, 0, 255).astype(np.uint8)]


def _fit(img: np.ndarray, height: int) -> np.ndarray:
    import cv2  # lazy: OpenCV (0.3 s); `snapseg synth --help` reaches this module

    w = max(1, round(img.shape[1] * height / img.shape[0]))
    return cv2.resize(img, (w, height), interpolation=cv2.INTER_NEAREST)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2  # lazy: OpenCV (0.3 s); `snapseg synth --help` reaches this module

    out = np.ascontiguousarray(img.copy())
    cv2.putText(out, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _row(images: list[np.ndarray], width: int) -> np.ndarray:
    row = np.concatenate([np.pad(i, ((0, 0), (0, 4), (0, 0)), constant_values=255) for i in images], 1)
    return np.pad(row, ((0, 4), (0, max(0, width - row.shape[1])), (0, 0)), constant_values=255)[:, :width]


def _legend(height: int) -> np.ndarray:
    import cv2  # lazy: OpenCV (0.3 s); `snapseg synth --help` reaches this module

    names = list(CLASSES) + [SYNTH_EXTRA_IDS[i] for i in sorted(EXTRA_COLORS)]
    colours = [CLASS_COLORS[n] for n in CLASSES] + [EXTRA_COLORS[i] for i in sorted(EXTRA_COLORS)]
    out = np.full((max(height, 14 * len(names) + 4), 120, 3), 255, np.uint8)
    for k, (n, c) in enumerate(zip(names, colours)):
        cv2.rectangle(out, (4, 4 + 14 * k), (14, 14 + 14 * k), tuple(int(v) for v in c), -1)
        cv2.putText(out, n, (18, 13 + 14 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def contact_sheet(
    views: list[tuple[str, np.ndarray, np.ndarray]],
    aerial: np.ndarray,
    aerial_cls: np.ndarray,
    lidar_bev: np.ndarray,
    tile_polys: list[np.ndarray],
    title: str,
) -> np.ndarray:
    """Compose the sheet (RGB uint8).

    views: (name, rgb (H, W, 3), class (H, W)); aerial (Ha, Wa, 3) and its class (Ha, Wa); lidar_bev (Ha, Wa)
    top-most LiDAR label per aerial pixel; tile_polys: tile corners (4, 2) in aerial pixel coordinates.
    """
    import cv2  # lazy: OpenCV (0.3 s); `snapseg synth --help` reaches this module

    vh = 128
    top = [_label(_fit(rgb, vh), name) for name, rgb, _ in views]
    mid = [_label(_fit(colorize(c), vh), "class") for _, _, c in views]
    air = np.ascontiguousarray(aerial.copy())
    for k, poly in enumerate(tile_polys):
        cv2.polylines(air, [np.round(poly).astype(np.int32)], True, (255, 255, 0) if k == 0 else (0, 255, 255), 1)
    ah = 256
    bottom = [
        _label(_fit(air, ah), "aerial + tiles"),
        _label(_fit(colorize(aerial_cls), ah), "aerial class"),
        _label(_fit(colorize(lidar_bev), ah), "LiDAR BEV (top label)"),
        _legend(ah)[:ah],
    ]
    width = max(sum(i.shape[1] + 4 for i in top), sum(i.shape[1] + 4 for i in bottom))
    head = np.full((18, width, 3), 255, np.uint8)
    cv2.putText(head, title, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([head, _row(top, width), _row(mid, width), _row(bottom, width)], 0)


def write_contact_sheet(path: str | Path, sheet: np.ndarray) -> None:

    write_image(path, sheet)
