"""Localization pairs over the dataset format, and their LightningDataModule.

An example pairs a MAP (one tile of a segment, a subset of that segment's views near the tile and
its aerial orthophoto) with a QUERY (one query image of that tile, from another capture) and the
ground-truth pose ``tile_T_q = tile.world_T_tile()^-1 @ gravity_frame(world_T_cam).to_pose2()``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from snapseg.data import AerialTensor, ViewTensors, load_aerial, load_views
from snapseg.dataset import DatasetReader, Query, Segment
from snapseg.errors import InputError
from snapseg.geometry import Pose2, gravity_frame
from snapseg.tiles import Tile

from .config import PretrainConfig


@dataclass
class Example:
    """One map/query pair. ``tile_T_q`` is a single Pose2 (float32); ``z_offset`` metres."""

    pair_id: str
    tile: Tile
    views: ViewTensors
    aerial: AerialTensor | None
    query: ViewTensors
    tile_T_q: Pose2
    z_offset: float


def gt_pose(tile: Tile, query: ViewTensors) -> Pose2:
    """Ground-truth tile_T_q of a single query view."""
    world_T_cam = query.world_T_cam.to(torch.float64)[0]
    return (tile.world_T_tile(torch.float64).inverse() @ gravity_frame(world_T_cam).to_pose2()).to(torch.float32)


def views_near(seg: Segment, tile: Tile, margin: float) -> list[int]:
    """Indices of the segment's views whose camera stands within ``margin`` metres of the tile rectangle."""
    xy = np.array([v.world_T_cam[:2, 3] for v in seg.views], np.float64).reshape(-1, 2)
    t = tile.world_to_tile(xy)
    ok = (np.abs(t[:, 0]) <= tile.length / 2 + margin) & (np.abs(t[:, 1]) <= tile.width / 2 + margin)
    return np.nonzero(ok)[0].tolist()


class PairDataset(Dataset):
    """Map/query examples of the queries whose segment is in ``split``."""

    def __init__(self, root: str | Path, split: str, config: PretrainConfig, train: bool):
        self.root, self.split, self.config, self.train = Path(root), split, config, train
        self.reader = DatasetReader(self.root)
        ids = set(self.reader.splits.get(split, []))
        self.queries: list[Query] = [q for q in self.reader.queries() if q.segment in ids]
        self._near: dict[tuple[str, str], list[int]] = {}
        for q in self.queries:
            key = (q.segment, q.tile)
            if key not in self._near:
                seg = self.reader.segment(q.segment)
                self._near[key] = views_near(seg, seg.tile(q.tile).tile, config.view_margin)

    def __len__(self) -> int:
        return len(self.queries)

    @lru_cache(maxsize=4)
    def _segment_views(self, segment_id: str, picks: tuple[int, ...]) -> ViewTensors:
        seg = self.reader.segment(segment_id)
        return load_views(self.reader, [seg.views[i] for i in picks], f"segment {segment_id}")

    def _pick_views(self, near: list[int]) -> tuple[int, ...]:
        k = self.config.map_views
        if len(near) <= k:
            return tuple(near)
        if self.train:
            return tuple(sorted(torch.randperm(len(near))[:k].tolist()))
        return tuple(near[i] for i in np.linspace(0, len(near) - 1, k).round().astype(int))

    def __getitem__(self, i: int) -> Example:
        q = self.queries[i]
        seg = self.reader.segment(q.segment)
        tile = seg.tile(q.tile).tile
        near = self._near[(q.segment, q.tile)]
        if not near and "streetview" in self.config.mapper.modalities and not seg.aerial:
            raise InputError(self.reader.path(f"segments/{seg.id}/segment.json"),
                             f"tile {q.tile}: no view within {self.config.view_margin} m and no aerial image")
        picks = self._pick_views(near)
        if self.train:
            views = self._load(seg, picks)
        else:
            views = self._segment_views(seg.id, picks) if picks else None
        aerial = load_aerial(self.reader, seg.aerial[0]) if seg.aerial else None
        query = load_views(self.reader, [q.view], f"query {q.id}")
        j = self.config.query_z_jitter
        z = float(torch.empty(()).uniform_(-j, j)) if self.train and j > 0 else 0.0
        return Example(q.id, tile, views, aerial, query, gt_pose(tile, query), z)

    def _load(self, seg: Segment, picks: tuple[int, ...]) -> ViewTensors | None:
        return load_views(self.reader, [seg.views[i] for i in picks], f"segment {seg.id}") if picks else None


def collate_examples(batch: list[Example]) -> list[Example]:
    """Examples keep their own sizes (tiles, view counts): a batch is a plain list."""
    return batch


class PairDataModule(L.LightningDataModule):
    """Train pairs from the ``train`` split, validation pairs (at most config.val_examples, evenly
    spread) from the ``val`` split."""

    def __init__(self, root: str | Path, config: PretrainConfig):
        super().__init__()
        self.root, self.config = Path(root), config
        self.train_set: PairDataset | None = None
        self.val_set: Dataset | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        self.train_set = PairDataset(self.root, "train", self.config, train=True)
        if len(self.train_set) == 0:
            raise InputError(self.root / "queries.jsonl", "no query of a train-split segment: nothing to train on")
        val = PairDataset(self.root, "val", self.config, train=False)
        n = min(len(val), self.config.val_examples)
        idx = np.linspace(0, len(val) - 1, n).round().astype(int).tolist() if n else []
        self.val_set = torch.utils.data.Subset(val, idx)

    @property
    def has_val(self) -> bool:
        self.setup()
        return len(self.val_set) > 0

    def transfer_batch_to_device(self, batch: list[Example], device, dataloader_idx: int) -> list[Example]:
        return batch  # the mapper moves each tensor to its device when it uses it

    def _loader(self, ds: Dataset, shuffle: bool) -> DataLoader:
        w = self.config.num_workers
        return DataLoader(ds, batch_size=self.config.batch_size, shuffle=shuffle, num_workers=w,
                          collate_fn=collate_examples, persistent_workers=w > 0)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, False)
