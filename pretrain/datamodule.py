"""Localization examples over the dataset format, and their LightningDataModule.

An example is one MAP (one tile of a segment, a subset of that segment's views that see the tile and
its aerial orthophoto) with the QUERIES aligned to it: up to ``queries_per_map`` query images of that
tile from other captures and, at train time, ``view_queries`` held-out views of the map capture. Each
query has its ground-truth pose ``tile_T_q = tile.world_T_tile()^-1 @ gravity_frame(world_T_cam).to_pose2()``.
Building the map is most of a step's cost, so every map is scored against all of its queries.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from snapseg.data.dataset import DatasetReader, Query, Segment, View
from snapseg.data.tensors import AerialTensor, ViewTensors, gt_pose, load_aerial, load_views
from snapseg.data.views import evenly_spaced, views_for_tile
from snapseg.geo.geometry import Pose2
from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError

from .config import PretrainConfig


@dataclass
class QueryItem:
    """One query of a map: a single view, its GT ``tile_T_q`` (float32), the height-plane shift (m), and
    its source: "query" (another capture) or "map_view" (a held-out view of the map capture)."""

    id: str
    view: ViewTensors
    tile_T_q: Pose2
    z_offset: float = 0.0
    source: str = "query"


@dataclass
class Example:
    """One map and its queries. ``tile`` is the grid the map is built on (``train_cell`` if set)."""

    map_id: str
    tile: Tile
    views: ViewTensors | None
    aerial: AerialTensor | None
    queries: list[QueryItem]


def photometric_jitter(images: torch.Tensor, strength: float) -> torch.Tensor:
    """Random per-image appearance changes of (V, 3, H, W) images in [0, 1]: colour gains (white balance),
    brightness, contrast and gamma, each drawn log-uniformly within +-``strength`` (0.2: +-20%)."""
    if strength <= 0:
        return images
    v = images.shape[0]

    def draw(*shape: int) -> torch.Tensor:
        return torch.empty(v, *shape).uniform_(-strength, strength).exp()

    x = images * draw(3, 1, 1) * draw(1, 1, 1)
    mean = x.mean((1, 2, 3), keepdim=True)
    x = (mean + (x - mean) * draw(1, 1, 1)).clamp(0, 1)
    return x.pow(draw(1, 1, 1))


def map_tile(tile: Tile, cell: float | None) -> Tile:
    """The tile on a grid of ``cell`` metres (None: unchanged); InputError if the cell does not divide it."""
    if cell is None or abs(cell - tile.cell) < 1e-9:
        return tile
    try:
        return replace(tile, cell=cell)
    except ValueError as e:
        raise InputError(None, f"train_cell {cell}: {e}") from None


@dataclass
class _MapItem:
    segment: str
    tile: str
    queries: list[Query]


class MapDataset(Dataset):
    """Maps of the tiles of ``split`` that have queries, each with up to ``queries_per_map`` of them
    (a tile with more queries gives several maps)."""

    def __init__(self, root: str | Path, split: str, config: PretrainConfig, train: bool):
        self.root, self.split, self.config, self.train = Path(root), split, config, train
        self.reader = DatasetReader(self.root)
        ids = set(self.reader.splits.get(split, []))
        by_tile: dict[tuple[str, str], list[Query]] = {}
        for q in self.reader.queries():
            if q.segment in ids:
                by_tile.setdefault((q.segment, q.tile), []).append(q)
        k = config.queries_per_map
        self.items = [
            _MapItem(s, t, qs[i : i + k]) for (s, t), qs in sorted(by_tile.items()) for i in range(0, len(qs), k)
        ]
        self._views: dict[tuple[str, str], list[int]] = {}
        for it in self.items:
            if (it.segment, it.tile) not in self._views:
                seg = self.reader.segment(it.segment)
                near = views_for_tile(seg, seg.tile(it.tile).tile, config.view_margin, config.min_view_overlap)
                self._check_inputs(seg, it.tile, near)
                self._views[(it.segment, it.tile)] = near

    def _check_inputs(self, seg: Segment, tile_id: str, near: list[int]) -> None:
        """InputError (when the dataset is opened, not in a loader worker mid-epoch) if the tile has nothing
        to map it from in the mapper's modalities."""
        mods = self.config.mapper.modalities
        if (near and "streetview" in mods) or (seg.aerial and "aerial" in mods):
            return
        missing = ([f"no view sees it within {self.config.view_margin} m"] if "streetview" in mods else []) + (
            ["no aerial image"] if "aerial" in mods else []
        )
        raise InputError(
            self.reader.path(f"segments/{seg.id}/segment.json"), f"tile {tile_id}: {' and '.join(missing)}"
        )

    @property
    def num_queries(self) -> int:
        return sum(len(it.queries) for it in self.items)

    def __len__(self) -> int:
        return len(self.items)

    def _split_views(self, near: list[int]) -> tuple[list[int], list[int]]:
        """(map views, held-out views used as queries): random at train, evenly spaced at validation."""
        k = self.config.map_views
        if not self.train:
            return evenly_spaced(near, k), []
        order = torch.randperm(len(near)).tolist()
        picks = sorted(near[i] for i in order[:k])
        held = [near[i] for i in order[k : k + self.config.view_queries]]
        return picks, held

    def _load(self, views: list[View], where: str) -> ViewTensors:
        vt = load_views(self.reader, views, where)
        if self.train and self.config.photometric_jitter > 0:
            vt = replace(vt, images=photometric_jitter(vt.images, self.config.photometric_jitter))
        return vt

    def _query(self, qid: str, view: View, tile: Tile, source: str) -> QueryItem:
        qv = self._load([view], f"query {qid}")
        j = self.config.query_z_jitter
        z = float(torch.empty(()).uniform_(-j, j)) if self.train and j > 0 else 0.0
        return QueryItem(qid, qv, gt_pose(tile, qv), z, source)

    def __getitem__(self, i: int) -> Example:
        it = self.items[i]
        seg: Segment = self.reader.segment(it.segment)
        tile = seg.tile(it.tile).tile
        near = self._views[(it.segment, it.tile)]  # a tile with nothing to map it from was refused in __init__
        picks, held = self._split_views(near)
        views = self._load([seg.views[j] for j in picks], f"segment {seg.id}") if picks else None
        aerial = load_aerial(self.reader, seg.aerial[0]) if seg.aerial else None
        queries = [self._query(q.id, q.view, tile, "query") for q in it.queries]
        queries += [self._query(seg.views[j].id, seg.views[j], tile, "map_view") for j in held]
        return Example(f"{it.segment}/{it.tile}", map_tile(tile, self.config.train_cell), views, aerial, queries)


def collate_examples(batch: list[Example]) -> list[Example]:
    """Examples keep their own sizes (tiles, view counts): a batch is a plain list."""
    return batch


def evenly(ds: Dataset, n: int) -> Dataset:
    """At most ``n`` items of ``ds``, evenly spread."""
    n = min(len(ds), n)
    return torch.utils.data.Subset(ds, np.linspace(0, len(ds) - 1, n).round().astype(int).tolist() if n else [])


class MapDataModule(L.LightningDataModule):
    """Train maps from the ``train`` split; validation maps (at most config.val_examples, evenly spread)
    from the ``val`` split and, with config.train_eval_examples, train maps scored the same way."""

    def __init__(self, root: str | Path, config: PretrainConfig):
        super().__init__()
        self.root, self.config = Path(root), config
        self.train_set: MapDataset | None = None
        self.val_sets: list[Dataset] = []

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        self.train_set = MapDataset(self.root, "train", self.config, train=True)
        if not self.train_set.reader.splits.get("train"):
            raise InputError(self.root / "dataset.json", "split 'train' lists no segment: nothing to train on")
        if len(self.train_set) == 0:
            raise InputError(self.root / "queries.jsonl", "no query of a train-split segment: nothing to train on")
        val = evenly(MapDataset(self.root, "val", self.config, train=False), self.config.val_examples)
        self.val_sets = [val] if len(val) else []
        if self.val_sets and self.config.train_eval_examples > 0:
            self.val_sets.append(
                evenly(MapDataset(self.root, "train", self.config, train=False), self.config.train_eval_examples)
            )

    @property
    def has_val(self) -> bool:
        self.setup()
        return bool(self.val_sets)

    def transfer_batch_to_device(self, batch: list[Example], device, dataloader_idx: int) -> list[Example]:
        return batch  # the mapper moves each tensor to its device when it uses it

    def _loader(self, ds: Dataset, shuffle: bool) -> DataLoader:
        w = self.config.num_workers
        return DataLoader(
            ds,
            batch_size=self.config.batch_size,
            shuffle=shuffle,
            num_workers=w,
            collate_fn=collate_examples,
            persistent_workers=w > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, True)

    def val_dataloader(self) -> list[DataLoader]:
        return [self._loader(ds, False) for ds in self.val_sets]
