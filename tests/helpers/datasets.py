"""Torch datasets over a snapseg dataset's records, for the tests: segments of a split (views and first aerial
tile) and queries (one view each), loaded through snapseg.data.tensors."""

from __future__ import annotations

import torch

from snapseg.data.dataset import DatasetReader, Query, Segment
from snapseg.data.tensors import AerialTensor, ViewTensors, load_aerial, load_views


class SegmentDataset(torch.utils.data.Dataset):
    """Segments of one split as (Segment record, ViewTensors, AerialTensor | None)."""

    def __init__(self, reader: DatasetReader, split: str | None = None):
        self.reader = reader
        self.ids = reader.segment_ids if split is None else reader.splits.get(split, [])

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, i: int) -> tuple[Segment, ViewTensors, AerialTensor | None]:
        seg = self.reader.segment(self.ids[i])
        views = load_views(self.reader, seg.views, f"segment {seg.id}")
        aerial = load_aerial(self.reader, seg.aerial[0]) if seg.aerial else None
        return seg, views, aerial


class QueryDataset(torch.utils.data.Dataset):
    """Queries (optionally of one split's segments) as (Query record, ViewTensors of 1 view)."""

    def __init__(self, reader: DatasetReader, split: str | None = None):
        self.reader = reader
        ids = set(reader.segment_ids if split is None else reader.splits.get(split, []))
        self.queries: list[Query] = [q for q in reader.queries() if q.segment in ids]

    def __len__(self) -> int:
        return len(self.queries)

    def __getitem__(self, i: int) -> tuple[Query, ViewTensors]:
        q = self.queries[i]
        return q, load_views(self.reader, [q.view], f"query {q.id}")
