"""Shared pytest fixtures. Keep each fixture small and self-contained; add new ones in their own section."""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

# --- hypothesis ---------------------------------------------------------------------------------
# No per-example deadline: the first torch call of a test and a busy shared CPU make timings noisy.
# "ci" (the default, so CI and `make test` are reproducible): derandomized, i.e. the examples are a
# fixed function of each test, and no example database, so a failure recurs on every run and machine.
# "explore": fresh random examples on each run (HYPOTHESIS_PROFILE=explore), to hunt for new failures;
# the reproduce blob of a failure is printed either way.
settings.register_profile("ci", derandomize=True, deadline=None, database=None, print_blob=True)
settings.register_profile("explore", deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


# --- a tiny hand-made dataset folder ---------------------------------------------------------------
TINY_IMAGE_SIZE = (32, 24)  # (width, height) of every view and query image
TINY_AERIAL_SIZE = (40, 30)  # (width, height) of the aerial orthophoto

# OpenCV camera looking along world +x: x_cam = -y_world (right), y_cam = -z_world (down), z_cam = +x_world.
LOOK_ALONG_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _pose(R: np.ndarray, t: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def write_tiny_dataset(root: Path) -> Path:
    """A valid dataset: split train = [seg0]; seg0 has 2 views (car, backpack), 1 tile, 1 aerial, 1 NPZ
    point file; 2 queries. Images are seeded random RGB PNGs. Returns ``root``."""
    from snapseg.data.dataset import (
        Aerial,
        CameraSpec,
        DatasetWriter,
        PointCloud,
        Query,
        Segment,
        TileRecord,
        View,
    )
    from snapseg.data.images import write_image
    from snapseg.data.pointio import write_points_npz
    from snapseg.geo.tiles import Tile

    rng = np.random.default_rng(0)
    w, h = TINY_IMAGE_SIZE
    for name in ("v0", "v1", "q0", "q1"):
        write_image(root / "images" / f"{name}.png", rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    aw, ah = TINY_AERIAL_SIZE
    write_image(root / "aerial" / "a0.png", rng.integers(0, 256, (ah, aw, 3), dtype=np.uint8))
    xyz = rng.uniform(-3, 3, (50, 3))
    write_points_npz(root / "points" / "lidar.npz", xyz, np.arange(50) % 15)

    pinhole = CameraSpec("pinhole", w, h, 20.0, 20.0, 16.0, 12.0, [0.0] * 5)
    distorted = CameraSpec("pinhole", w, h, 22.0, 21.0, 16.5, 11.5, [-0.1, 0.01, 0.001, -0.001, 0.0], 120.0)
    yawed = _pose(
        np.array([[math.cos(0.5), -math.sin(0.5), 0], [math.sin(0.5), math.cos(0.5), 0], [0, 0, 1]]) @ LOOK_ALONG_X,
        [1.0, 0.5, 1.2],
    )

    def view(vid: str, cam: CameraSpec, T: np.ndarray, platform: str, seq: str, time: float) -> View:
        return View(vid, f"images/{vid}.png", cam, T, time, platform, seq, capture=seq)

    seg = Segment(
        "seg0",
        "train",
        [
            view("v0", pinhole, _pose(LOOK_ALONG_X, [-2.0, 0.0, 1.5]), "car", "cap0", 1.6e9),
            view("v1", distorted, yawed, "backpack", "cap1", 1.6e9 + 1.5),
        ],
        [TileRecord("t0", Tile(0.5, -0.2, 0.3, 6.4, 1.6, 0.2, -1.0, 3.0))],
        [Aerial("a0", "aerial/a0.png", (-4.0, 3.0), 0.2, 1.5e9)],
        [PointCloud("lidar", "points/lidar.npz", "lidar", "snapseg", "labels")],
        {"source": "tests/conftest.py"},
    )
    queries = [
        Query("q0", "seg0", "t0", view("q0", pinhole, _pose(LOOK_ALONG_X, [0.0, 0.3, 1.5]), "car", "cap2", 1.7e9)),
        Query("q1", "seg0", "t0", view("q1", distorted, yawed, "backpack", "cap3", 1.7e9 + 2)),
    ]
    writer = DatasetWriter(root, name="tiny")
    writer.write_segment(seg)
    writer.write_queries(queries)
    writer.write_index({"train": ["seg0"], "val": [], "test": []})
    return root


def tiny_with_splits(tmp_path: Path, splits: dict[str, str]) -> Path:
    """The tiny dataset (seg0, one tile t0) with copies of seg0 as the segments ``{id: split}``."""
    root = write_tiny_dataset(tmp_path / "ds")
    index: dict[str, list[str]] = {}
    for sid, split in splits.items():
        if sid != "seg0":
            shutil.copytree(root / "segments" / "seg0", root / "segments" / sid)
        seg = json.loads((root / "segments" / sid / "segment.json").read_text())
        seg.update(id=sid, split=split)
        (root / "segments" / sid / "segment.json").write_text(json.dumps(seg))
        index.setdefault(split, []).append(sid)
    meta = json.loads((root / "dataset.json").read_text())
    meta["splits"] = index
    (root / "dataset.json").write_text(json.dumps(meta))
    return root


@pytest.fixture
def tiny_dataset(tmp_path: Path) -> Path:
    """A fresh copy of the tiny dataset (see :func:`write_tiny_dataset`) that a test may corrupt."""
    return write_tiny_dataset(tmp_path / "tiny")


# --- torch threads ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def one_thread():
    """Small convs run ~10x faster on one thread than on two contended cores (use via usefixtures)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
