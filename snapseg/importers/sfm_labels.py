"""Labels of SfM points from per-image 2D label masks, and the ``points/sfm.npz`` point file.

Each observation of a point (point index, image, pixel) looks up the class id of the image's mask at that
pixel; the ids go through a class map (snapseg.data.classes) to snapseg classes and the point takes the majority
class. Rule (docs/import.md): a point is labelled when it has at least ``min_votes`` votes for snapseg classes
(mask ids the class map ignores cast no vote) and one class has strictly more votes than every other; else it
is 255 (no label). A pixel (u, v) in the corner convention (docs/conventions.md) is looked up in the pixel
(row, col) = (floor(v), floor(u)), the pixel that contains it.

Masks: ``<labels dir>/<image name>.png`` (e.g. ``seq/0001.jpg.png``), else the image name with its extension
replaced by ``.png`` (``seq/0001.png``): single-channel 8- or 16-bit PNGs (palette images give their indices),
of the image's size.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from snapseg.data.classes import CLASSES, IGNORED, ClassMap, get_class_map
from snapseg.data.dataset import PointCloud
from snapseg.infra.atomic import save_npz
from snapseg.infra.errors import InputError

NO_LABEL = 255
POINTS_FILE = "points/sfm.npz"


def add_label_arguments(p: argparse.ArgumentParser) -> None:
    """--labels, --class-map, --min-votes (shared by the COLMAP and OpenSfM importers)."""
    p.add_argument(
        "--labels",
        type=Path,
        default=None,
        metavar="DIR",
        help="folder of per-image label masks (<image name>.png or the name with .png as extension); "
        "SfM points are labelled by majority vote over their observations",
    )
    p.add_argument(
        "--class-map",
        default="snapseg",
        help="how mask ids map to snapseg classes: a registered class map or a .json class-map file",
    )
    p.add_argument(
        "--min-votes", type=int, default=2, help="votes a point needs to be labelled (fewer, or a tie: label 255)"
    )


@dataclass
class Observations:
    """M observations of points in images: ``point`` (M,) int64 point index, ``image`` (M,) int64 image index,
    ``uv`` (M, 2) float64 pixel coordinates in the corner convention."""

    point: np.ndarray
    image: np.ndarray
    uv: np.ndarray

    @classmethod
    def empty(cls) -> Observations:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)))

    @classmethod
    def concat(cls, parts: Sequence[Observations]) -> Observations:
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([o.point for o in parts]).astype(np.int64),
            np.concatenate([o.image for o in parts]).astype(np.int64),
            np.concatenate([o.uv for o in parts]).astype(np.float64).reshape(-1, 2),
        )


def vote_labels(
    num_points: int,
    obs: Observations,
    masks: Sequence[np.ndarray | None] | Callable[[int], np.ndarray | None],
    class_map: ClassMap,
    min_votes: int = 2,
) -> np.ndarray:
    """(num_points,) int32 snapseg class ids by majority vote, 255 where unlabelled (see the module rule).

    ``masks``: per image index a (H, W) integer mask or None (no mask: no votes); a sequence or a function of
    the image index (called once per image that has observations, so masks can be loaded lazily).
    Observations outside their mask are skipped.
    """
    counts = np.zeros((num_points, len(CLASSES)), np.int64)
    get = masks if callable(masks) else masks.__getitem__
    for img in np.unique(obs.image):
        mask = get(int(img))
        if mask is None:
            continue
        sel = obs.image == img
        col = np.floor(obs.uv[sel, 0]).astype(np.int64)
        row = np.floor(obs.uv[sel, 1]).astype(np.int64)
        inside = (col >= 0) & (row >= 0) & (col < mask.shape[1]) & (row < mask.shape[0])
        ids = class_map.apply(mask[row[inside], col[inside]].astype(np.int64))
        pts = obs.point[sel][inside]
        ok = ids != IGNORED
        np.add.at(counts, (pts[ok], ids[ok].astype(np.int64)), 1)
    best = counts.argmax(1)
    top = counts.max(1)
    unique_top = (counts == top[:, None]).sum(1) == 1
    labelled = (counts.sum(1) >= min_votes) & unique_top & (top > 0)
    return np.where(labelled, best, NO_LABEL).astype(np.int32)


def find_mask(labels_dir: Path, image_name: str) -> Path | None:
    """``labels_dir/<image name>.png``, else ``labels_dir/<image name with .png as extension>``, else None."""
    for cand in (labels_dir / f"{image_name}.png", (labels_dir / image_name).with_suffix(".png")):
        if cand.is_file():
            return cand
    return None


def read_mask(path: Path, width: int, height: int) -> np.ndarray:
    """(height, width) integer class ids of a single-channel PNG; InputError if unreadable, RGB or mis-sized."""

    try:
        with Image.open(path) as im:
            if im.mode not in ("L", "P", "I", "I;16", "I;16B", "I;16L"):
                raise InputError(path, f"label mask must be a single-channel PNG of class ids, got mode {im.mode}")
            arr = np.asarray(im)
    except (OSError, UnidentifiedImageError) as e:
        raise InputError(path, f"not a readable label mask: {e}") from None
    if arr.shape != (height, width):
        raise InputError(path, f"label mask is {arr.shape[1]}x{arr.shape[0]}, its image is {width}x{height}")
    return arr.astype(np.int64)


def label_points(
    args: argparse.Namespace, num_points: int, obs: Observations, images: Sequence[tuple[str, int, int]]
) -> np.ndarray:
    """Labels (num_points,) int32 from ``args.labels`` (all 255 without it). ``images``: per image index its
    (name, width, height); ``obs`` index into it. InputError if no image has a mask."""

    labels_dir: Path | None = getattr(args, "labels", None)
    if labels_dir is None:
        return np.full(num_points, NO_LABEL, np.int32)
    if args.min_votes < 1:
        raise InputError(None, f"--min-votes must be at least 1, got {args.min_votes}")
    if not labels_dir.is_dir():
        raise InputError(labels_dir, "label folder does not exist")
    cmap = get_class_map(args.class_map)
    paths = [find_mask(labels_dir, name) for name, _, _ in images]
    if images and not any(paths):
        name = images[0][0]
        raise InputError(
            labels_dir,
            f"no label mask for any image (looked for e.g. {name}.png and {Path(name).with_suffix('.png').as_posix()})",
        )

    def load(i: int) -> np.ndarray | None:
        return None if paths[i] is None else read_mask(paths[i], images[i][1], images[i][2])

    return vote_labels(num_points, obs, load, cmap, args.min_votes)


def write_sfm_points(
    root: Path,
    xyz: np.ndarray,
    labels: np.ndarray,
    colors: np.ndarray,
    track_length: np.ndarray,
    reprojection_error: np.ndarray,
) -> PointCloud:
    """Write ``root/points/sfm.npz``: xyz (N, 3) float64 local metres, labels (N,) int32 snapseg ids (255 none),
    colors (N, 3) uint8, track_length (N,) int32, reprojection_error (N,) float32 pixels (0 = unknown).
    Returns its Points record (kind "sfm", class map "snapseg": the labels are already snapseg ids)."""

    n = len(xyz)
    save_npz(
        root / POINTS_FILE,
        xyz=np.asarray(xyz, np.float64).reshape(n, 3),
        labels=np.asarray(labels, np.int32).reshape(n),
        colors=np.clip(np.rint(np.asarray(colors, np.float64)), 0, 255).astype(np.uint8).reshape(n, 3),
        track_length=np.asarray(track_length, np.int32).reshape(n),
        reprojection_error=np.asarray(reprojection_error, np.float32).reshape(n),
    )
    return PointCloud("sfm", POINTS_FILE, kind="sfm", class_map="snapseg")
