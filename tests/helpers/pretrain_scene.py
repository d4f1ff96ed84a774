"""A tiny dataset folder for the pretraining tests: a textured ground plane seen by posed pinhole
cameras (rendered by ray-plane intersection), one tile per segment, an orthophoto and queries."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from helpers.model_scene import look_pose
from snapseg.data.dataset import Aerial, CameraSpec, DatasetWriter, Query, Segment, TileRecord, View
from snapseg.data.images import write_image
from snapseg.geo.tiles import Tile

W, H, F = 64, 48, 40.0


def _texture(rng: np.random.Generator, n: int = 150, extent: float = 40.0):
    c = rng.uniform(-extent / 2, extent / 2, (n, 2))
    col = rng.uniform(0, 1, (n, 3))
    s = rng.uniform(0.6, 2.0, n)

    def tex(xy: np.ndarray) -> np.ndarray:
        d2 = ((xy[:, None, :] - c[None]) ** 2).sum(-1) / s[None] ** 2
        w = np.exp(-d2)
        return np.clip(0.2 + w @ col, 0, 1)

    return tex


def _render(tex, world_T_cam: np.ndarray) -> np.ndarray:
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(u - W / 2) / F, (v - H / 2) / F, np.ones_like(u)], -1).reshape(-1, 3) @ world_T_cam[:3, :3].T
    o = world_T_cam[:3, 3]
    t = -o[2] / np.where(rays[:, 2] < -1e-6, rays[:, 2], -1e-6)
    hit = (rays[:, 2] < -1e-6) & (t < 60)
    rgb = np.tile([0.6, 0.7, 0.9], (len(rays), 1))
    rgb[hit] = tex(o[None, :2] + t[hit, None] * rays[hit, :2])
    return (rgb.reshape(H, W, 3) * 255).astype(np.uint8)


def write_dataset(root: Path, segments: dict[str, str] | None = None, queries_per_segment: int = 4) -> Path:
    """Segments {id: split}; each has one 16 x 8 m tile at 0.5 m, 6 map views, an orthophoto (gsd 0.5)
    and ``queries_per_segment`` queries from another capture."""
    segments = segments or {"s0": "train", "s1": "train", "s2": "val"}
    writer = DatasetWriter(root, "pretrain-test")
    cam = CameraSpec("pinhole", W, H, F, F, W / 2, H / 2, [0.0] * 5)
    queries, splits = [], {}
    for n, (sid, split) in enumerate(segments.items()):
        rng = np.random.default_rng(n)
        tex = _texture(rng)
        tile = Tile(0.0, 0.0, float(rng.uniform(-0.3, 0.3)), length=16.0, width=8.0, cell=0.5)
        d = f"segments/{sid}"
        views = []
        for i, x in enumerate(np.linspace(-7, 7, 6)):
            c = tile.tile_to_world(np.array([x, -7.0]))
            T = look_pose([c[0], c[1], 1.6], tile.yaw + math.pi / 2 + rng.uniform(-0.2, 0.2), pitch=0.45)
            write_image(root / d / f"v{i}.png", _render(tex, T))
            views.append(View(f"v{i}", f"{d}/v{i}.png", cam, T, float(i), "car", "map", "map"))
        gsd, half = 0.5, 16.0
        u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5)
        xy = np.stack([-half + u * gsd, half - v * gsd], -1).reshape(-1, 2)
        write_image(root / d / "aerial.png", (tex(xy).reshape(64, 64, 3) * 255).astype(np.uint8))
        aerial = Aerial("ortho", f"{d}/aerial.png", (-half, half), gsd)
        writer.write_segment(Segment(sid, split, views, [TileRecord("t0", tile)], [aerial]))
        for k in range(queries_per_segment):
            c = tile.tile_to_world(np.array([rng.uniform(-5, 5), rng.uniform(-6, -4)]))
            T = look_pose([c[0], c[1], 1.5], tile.yaw + math.pi / 2 + rng.uniform(-0.4, 0.4), pitch=0.5)
            write_image(root / d / f"q{k}.png", _render(tex, T))
            qv = View(f"q{k}", f"{d}/q{k}.png", cam, T, 100.0 + k, "backpack", "query", "other")
            queries.append(Query(f"{sid}-q{k}", sid, "t0", qv))
        splits.setdefault(split, []).append(sid)
    writer.write_queries(queries)
    writer.write_index(splits)
    return root


def seeded_per_example(forward):
    """Wrap PoseObjective.forward so that a training example's random draws (modality dropout, RANSAC
    negatives) are a fixed function of (its map and queries, the global step), whichever process, batch
    position or attempt computes it. Runs that see the same examples at the same steps are then
    comparable number for number; the library's own seeding is left as it is everywhere else."""
    import zlib

    import torch

    def wrapped(self, mapper, ex, train, generator=None, step=0):
        if train:
            key = "|".join([ex.map_id, *(q.id for q in ex.queries)])
            torch.manual_seed(zlib.crc32(key.encode()) + 1_000_003 * int(step))
        return forward(self, mapper, ex, train, generator, step)

    return wrapped


# No draw in MapDataset.__getitem__ either: every view of the tile is a map view (6 per segment, all in
# view_margin), no height jitter, no held-out view queries, no photometric jitter.
DETERMINISTIC_DATA = dict(map_views=6, query_z_jitter=0.0, view_queries=0, photometric_jitter=0.0)
