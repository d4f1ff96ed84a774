"""Fine-tuning data: the tile datasets, their collation, the train subset and class frequencies, and the
data module.

Two kinds of input feed the same :class:`finetune.module.SemanticModule`:

- pretrained (frozen) mode: cached neural maps (:class:`CachedTileDataset`), the head alone trains;
- from-scratch mode: raw tiles (:class:`RawTileDataset`: views + aerial + GT); a trainable mapper builds
  each neural map in the training step, and mapper and head train end to end on the same labels.

A batch is a dict: ``surface`` (B, R, W) int64 (255 = not scored), ``objects`` (B, 5, R, W) float32,
``object_mask`` (B, R, W) bool, ``key`` list[str], then either ``features`` (B, C, R, W) + ``valid``
(B, R, W) or ``inputs``: a list of (tile, views, aerial) for the mapper.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from snapseg.data.classes import NO_SURFACE
from snapseg.data.dataset import DatasetReader
from snapseg.data.rasters import load_raster

from .features import CachedTile, ViewChoice, load_cached, mapper_inputs, tile_key
from .head import label_frequencies


def select_fraction(keys: list[str], fraction: float, seed: int = 0) -> list[str]:
    """A deterministic share of ``keys``: max(1, round(fraction * n)) of them, drawn by one seeded
    permutation of the sorted keys, so a smaller fraction's subset is contained in a larger one's."""
    if not 0 < fraction <= 1:
        raise ValueError(f"train fraction must be in (0, 1], got {fraction}")
    keys = sorted(keys)
    n = max(1, round(fraction * len(keys))) if keys else 0
    order = np.random.default_rng(seed).permutation(len(keys))
    return sorted(keys[i] for i in order[:n])


def label_tensors(
    surface: np.ndarray, objects: np.ndarray, observed: np.ndarray, valid: np.ndarray | Tensor | None = None
) -> dict[str, Tensor]:
    """GT in raster layout -> training targets; ``valid`` (map validity) may be applied later."""
    scored = torch.from_numpy(observed.copy())
    if valid is not None:
        scored &= torch.as_tensor(valid).bool()
    s = torch.from_numpy(surface.astype(np.int64))
    s[~scored] = NO_SURFACE
    return {"surface": s, "objects": torch.from_numpy(objects.copy()).permute(2, 0, 1).float(), "object_mask": scored}


class CachedTileDataset(Dataset):
    """Cached neural maps with GT (fp16 on disk and in memory, float32 per item)."""

    def __init__(self, tiles: list[CachedTile]):
        self.tiles = tiles

    @classmethod
    def from_files(cls, paths: list[Path]) -> CachedTileDataset:
        return cls([load_cached(p) for p in paths])

    def __len__(self) -> int:
        return len(self.tiles)

    def labels(self, i: int) -> dict[str, Tensor]:
        t = self.tiles[i]
        return label_tensors(t.surface, t.objects, t.observed, t.valid)

    def __getitem__(self, i: int) -> dict:
        t = self.tiles[i]
        item = self.labels(i)
        item.update(
            key=t.key, features=torch.from_numpy(t.features.astype(np.float32)), valid=torch.from_numpy(t.valid.copy())
        )
        return item


class RawTileDataset(Dataset):
    """Labelled tiles as mapper inputs + GT (map validity is applied in the step). A tile's images are
    decoded once and kept (a few MB per tile at the CPU preset's image size)."""

    def __init__(self, reader: DatasetReader, items: list[tuple[str, str]], views: ViewChoice = ViewChoice()):
        self.reader, self.items, self.views = reader, items, views
        self._inputs: dict[tuple[str, str], tuple] = {}

    def __len__(self) -> int:
        return len(self.items)

    def labels(self, i: int) -> dict[str, Tensor]:
        seg_id, tile_id = self.items[i]
        tile = self.reader.segment(seg_id).tile(tile_id).tile
        labels = load_raster(self.reader.raster_path(seg_id, tile_id), tile)
        return label_tensors(labels.surface, labels.objects, labels.observed)

    def __getitem__(self, i: int) -> dict:
        seg_id, tile_id = self.items[i]
        tile = self.reader.segment(seg_id).tile(tile_id).tile
        item = self.labels(i)
        if (seg_id, tile_id) not in self._inputs:
            self._inputs[(seg_id, tile_id)] = mapper_inputs(self.reader, seg_id, tile_id, self.views)
        item.update(key=tile_key(seg_id, tile_id), inputs=(tile, *self._inputs[(seg_id, tile_id)]))
        return item


def collate(items: list[dict]) -> dict:
    """Stack tensors, keep everything else (keys, mapper inputs) as lists."""
    out = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        out[k] = torch.stack(vals) if isinstance(vals[0], Tensor) else vals
    return out


def dataset_frequencies(dataset: CachedTileDataset | RawTileDataset) -> tuple[Tensor, Tensor]:
    """Class frequencies over the scored cells of every tile of a dataset (see head.label_frequencies)."""
    labels = [dataset.labels(i) for i in range(len(dataset))]
    if not labels:
        return torch.zeros(5), torch.zeros(5)
    s = torch.cat([t["surface"].flatten() for t in labels])
    o = torch.cat([t["objects"].flatten(1).T for t in labels])
    m = torch.cat([t["object_mask"].flatten() for t in labels])
    return label_frequencies(s, o, m)


class SemanticDataModule(L.LightningDataModule):
    """Train and val loaders. The train items are one fixed draw with replacement of ``steps * batch_size``
    tiles (a function of ``seed``), served ``epoch_steps`` steps per epoch: an epoch is one validation
    interval, ended by a checkpoint, and a run resumed from it continues the same draw (the loader is
    rebuilt every epoch from the trainer's global step). With ``ranks`` DDP processes the draw is the same
    and ``batch_size`` stays the global batch: rank r takes items r, r + ranks, ... of each step's batch, so
    the all-reduced gradient is that of the one-process batch (``batch_size`` is rounded down to a
    multiple of ``ranks``). Validation is not sharded: every rank scores all val tiles."""

    def __init__(
        self,
        train: Dataset,
        val: Dataset | None,
        batch_size: int = 4,
        steps: int = 5000,
        seed: int = 0,
        num_workers: int = 0,
        epoch_steps: int | None = None,
        ranks: int = 1,
    ):
        super().__init__()
        self.train_set, self.val_set = train, val
        # at most the train set, a whole number of items per rank
        self.batch_size = max(ranks, min(batch_size, max(1, len(train))) // ranks * ranks)
        self.steps, self.seed, self.num_workers, self.ranks = steps, seed, num_workers, ranks
        self.epoch_steps = epoch_steps or steps

    def train_order(self) -> Tensor:
        """(steps, batch_size) item indices of the whole run."""
        g = torch.Generator().manual_seed(self.seed)
        return torch.randint(len(self.train_set), (self.steps * self.batch_size,), generator=g).view(self.steps, -1)

    def train_dataloader(self) -> DataLoader:
        done = self.trainer.global_step if self.trainer is not None else 0
        rank = self.trainer.global_rank if self.trainer is not None else 0
        bs = self.batch_size // self.ranks
        block = self.train_order()[done : done + self.epoch_steps, rank :: self.ranks].flatten().tolist()
        return DataLoader(
            self.train_set,
            batch_size=bs,
            sampler=block,
            collate_fn=collate,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
        )

    def val_dataloader(self) -> DataLoader:
        # persistent workers: a validation reuses the workers (and the tiles they decoded) of the last one, and
        # Lightning shuts them down when fitting ends or fails (a worker's error would otherwise leave them to the
        # garbage collector, whose teardown of the queues can wait 5 s per worker)
        return DataLoader(
            self.val_set if self.val_set is not None else [],
            batch_size=1,
            collate_fn=collate,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
        )

    def transfer_batch_to_device(self, batch: dict, device: torch.device, dataloader_idx: int) -> dict:
        """Move the batch's tensors; mapper inputs (tiles, views, aerial) stay put: the mapper moves them."""
        return {k: v.to(device) if isinstance(v, Tensor) else v for k, v in batch.items()}
