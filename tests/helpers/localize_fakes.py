"""Shared fakes and scenes of the localization tests (tests/localize).

- :class:`Field`, :class:`FieldMapper`: a mapper satisfying the NeuralMapper contract (``build_map`` /
  ``build_query``) whose features are one fixed smooth random field of WORLD xy, so frames and bookkeeping are
  tested independently of the learned mapper;
- :func:`cam_pose`: an OpenCV world_T_cam looking horizontally along a heading;
- :func:`one_tile_dataset`: a dataset of one segment with one tile, five map views, an aerial image and the
  given queries;
- :func:`tiny_city`: the tiny synthetic city with an untrained NeuralMapper saved as a run folder;
- :func:`snapseg_cli`: ``snapseg localize`` / ``snapseg map`` with ``--data --mapper --out`` and flags.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from snapseg import synth
from snapseg.app.cli import main
from snapseg.data.dataset import Aerial, CameraSpec, DatasetReader, DatasetWriter, Query, Segment, TileRecord, View
from snapseg.data.images import write_image
from snapseg.geo.geometry import gravity_frame
from snapseg.geo.tiles import Tile
from snapseg.model import MapperConfig, NeuralMap, NeuralMapper, QueryBEV, query_grid

CELL = 0.2  # metres: the query lattice of the fakes
DAY = 86400.0
CAMERA = CameraSpec("pinhole", 16, 12, 10.0, 10.0, 8.0, 6.0)  # the one-tile dataset's cameras (16 x 12 images)
TILE = Tile(10.0, 5.0, 0.3, length=16.0, width=8.0, cell=CELL)  # the one-tile dataset's tile


def cam_pose(x: float, y: float, heading: float, z: float = 1.5) -> np.ndarray:
    """world_T_cam (4, 4) of an OpenCV camera at (x, y, z) looking horizontally along ``heading`` (radians)."""
    fwd = np.array([math.cos(heading), math.sin(heading), 0.0])
    right = np.array([math.sin(heading), -math.cos(heading), 0.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([right, [0, 0, -1.0], fwd], 1)
    T[:3, 3] = [x, y, z]
    return T


class Field(nn.Module):
    """Smooth random features of world xy: normalised sums of random sinusoids (wavelengths 1.5-4 m)."""

    def __init__(self, dim: int = 8, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        ang = torch.rand(dim, 6, generator=g) * 2 * math.pi
        k = 2 * math.pi / (1.5 + 2.5 * torch.rand(dim, 6, generator=g))
        self.register_buffer("freq", torch.stack([torch.cos(ang), torch.sin(ang)], -1).double() * k[..., None].double())
        self.register_buffer("phase", (torch.rand(dim, 6, generator=g) * 2 * math.pi).double())

    def forward(self, xy: torch.Tensor) -> torch.Tensor:
        f = torch.cos(torch.einsum("...j,ckj->...ck", xy.double(), self.freq) + self.phase).sum(-1)
        return F.normalize(f.float(), dim=-1)


class FieldMapper(nn.Module):
    """``build_map`` / ``build_query`` reading a :class:`Field` of world xy (matching = features; no matching
    head, so fused sequence queries pool their matching features). ``calls``: (views given, aerial given) of
    every ``build_map``; ``derived``: the modalities of every ``map_of``; ``queries``: the number of
    ``build_query`` calls."""

    def __init__(
        self, dim: int = 8, modalities=("streetview", "aerial"), seed: int = 0, query_depth: float = 8.0
    ) -> None:
        super().__init__()
        self.field = Field(dim, seed)
        self.query_depth = query_depth
        self.config = SimpleNamespace(modalities=list(modalities))
        self.calls: list[tuple[bool, bool]] = []
        self.derived: list[tuple[str, ...]] = []
        self.queries = 0

    def build_map(self, tile, views, aerial, train=False):
        self.calls.append((views is not None, aerial is not None))
        f = self.field(torch.from_numpy(tile.cell_centers("world"))).permute(2, 0, 1)
        valid = torch.ones(tile.shape, dtype=torch.bool)
        given = ("streetview",) * (views is not None) + ("aerial",) * (aerial is not None)
        return NeuralMap(f, valid, f, tile, {m: (f, valid) for m in given})

    def use_frozen_cache(self, cache) -> None:
        """No encoder, so nothing to cache."""

    def map_of(self, nm, modalities):
        self.derived.append(tuple(modalities))
        return NeuralMap(nm.features, nm.valid, nm.matching, nm.tile, {m: nm.planes[m] for m in modalities})

    def build_query(self, view, z_offset=0.0):
        self.queries += 1
        pts = query_grid(self.query_depth, 72.0, CELL)
        world_T_grav = gravity_frame(view.world_T_cam.to(torch.float64)[0]).to_pose2()
        f = self.field(world_T_grav.transform(pts.double()))
        return QueryBEV(pts, f, torch.ones(len(pts), dtype=torch.bool), f)


def map_views(tile: Tile, sequence: str) -> list[View]:
    """Five car views along the tile's -y edge, looking across it, a second apart on day 100."""
    return [
        View(
            f"v{i}",
            "img.png",
            CAMERA,
            cam_pose(*tile.tile_to_world(np.array([-6.0 + 3 * i, -3.5])), tile.yaw + 1.2),
            100 * DAY + i,
            "car",
            sequence,
            "c0",
        )
        for i in range(5)
    ]


def query_view(vid: str, xy, heading: float, time: float, platform: str, sequence: str, capture: str) -> View:
    """A query view of the one-tile dataset (its image img.png) at world ``xy`` looking along ``heading``."""
    return View(vid, "img.png", CAMERA, cam_pose(*xy, heading), time, platform, sequence, capture)


def one_tile_dataset(root: Path, name: str, query_views: Sequence[View], map_sequence: str = "s0") -> Path:
    """A dataset of segment seg0 (split test) with tile t0 (:data:`TILE`), the five :func:`map_views`, a 40 x 40 m
    aerial image of day 90 and one query of tile t0 per view of ``query_views``; black images."""
    w = DatasetWriter(root, name)
    write_image(root / "img.png", np.zeros((12, 16, 3), np.uint8))
    write_image(root / "aerial.png", np.zeros((40, 40, 3), np.uint8))
    aerial = Aerial("a0", "aerial.png", (-10.0, 30.0), 1.0, 90 * DAY)
    w.write_segment(Segment("seg0", "test", map_views(TILE, map_sequence), [TileRecord("t0", TILE)], [aerial]))
    w.write_queries([Query(v.id, "seg0", "t0", v) for v in query_views])
    w.write_index({"test": ["seg0"]})
    return root


def save_untrained_mapper(run: Path, fresh: bool = False) -> Path:
    """An untrained tiny NeuralMapper saved in ``run`` (``fresh``: ``NeuralMapper.fresh(config, 0)``, else built
    after ``torch.manual_seed(0)``)."""
    if fresh:
        NeuralMapper.fresh(MapperConfig.preset("tiny"), 0).save(run)
    else:
        torch.manual_seed(0)
        NeuralMapper(MapperConfig.preset("tiny")).save(run)
    return run


def tiny_city(data: Path, run: Path, segments: int = 2, fresh: bool = False) -> tuple[Path, Path, str]:
    """The tiny synthetic city in ``data`` and an untrained tiny NeuralMapper saved in ``run``
    (:func:`save_untrained_mapper`) -> (dataset folder, run folder, the first split that has queries)."""
    root = synth.generate(data, preset="tiny", segments=segments, seed=0)
    save_untrained_mapper(run, fresh)
    reader = DatasetReader(root)
    split = next(s for s, ids in reader.splits.items() if any(q.segment in ids for q in reader.queries()))
    return root, run, split


def snapseg_cli(command: str, data, mapper, out, *flags) -> int:
    """``snapseg <command> --data DATA --mapper MAPPER --out OUT FLAGS...`` (flags str()-ed); its exit code."""
    return main([command, "--data", str(data), "--mapper", str(mapper), "--out", str(out), *map(str, flags)])
