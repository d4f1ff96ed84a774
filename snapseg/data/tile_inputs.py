"""A tile's inputs from one call: its map views, its queries' views, its aerial image and its raster path.

Every stage that builds a neural map of a tile gathers the same things from a dataset: the tile, the segment's
views that map it (:func:`snapseg.data.views.views_for_tile`, optionally ``max_views`` of them evenly spread),
their image tensors, poses and times, the segment's aerial image, the views of some of the tile's queries, and
the path of the tile's ground-truth raster. :func:`tile_inputs` gathers them once; every input comes with its
validity (None, or ``has_raster`` False, where the dataset lacks it).

Which views map the tile is a :class:`ViewSelection`; which inputs are loaded is ``modalities`` (the mapper's:
"streetview" loads the map views' images, "aerial" the aerial image). The map views' indices, poses and times
are always given, even where their images are not loaded (localization measures a query's distance to the
closest map view for every modality variant). A caller that picks views itself (pretraining draws them at
random) passes ``picks``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from snapseg.data.dataset import DatasetReader, Query, Segment
from snapseg.data.tensors import AerialTensor, ViewTensors, load_aerial, load_views
from snapseg.data.views import evenly_spaced, views_for_tile
from snapseg.geo.geometry import Pose3
from snapseg.geo.tiles import Tile

MODALITIES = ("streetview", "aerial")


@dataclass(frozen=True)
class ViewSelection:
    """Which of a segment's views map a tile: cameras within ``margin`` metres of it whose ground frustum has at
    least ``min_overlap`` of its area on it, then at most ``max_views`` of them evenly spread (None: all)."""

    margin: float = math.inf  # metres around the tile where a map view's camera may stand
    min_overlap: float = 0.0  # share of a view's ground frustum inside the tile (0: any)
    max_views: int | None = None  # evenly spread subset of the views near the tile (None: all of them)

    def pick(self, seg: Segment, tile: Tile) -> list[int]:
        """Indices into ``seg.views`` of the map views of ``tile``."""
        near = views_for_tile(seg, tile, self.margin, self.min_overlap)
        return near if self.max_views is None else evenly_spaced(near, self.max_views)


@dataclass
class TileInputs:
    """The inputs of one tile (see the module docstring). ``views``: the map views' tensors (None: no map view
    or "streetview" not asked for); ``view_poses`` (world_T_cam, batch (V,), float64) and ``view_times`` (V,)
    of the map views ``view_indices`` (always, even where their images are not loaded); ``aerial``: the
    segment's first aerial image (None: none or "aerial" not asked for), ``aerial_time`` its time (None: the
    segment has none); ``query_views``: query id -> its single view's tensors; ``raster_path``: where the
    tile's ground-truth raster lies, ``has_raster`` whether it exists."""

    segment: str
    tile_id: str
    tile: Tile
    view_indices: list[int]
    views: ViewTensors | None
    view_poses: Pose3
    view_times: np.ndarray
    aerial: AerialTensor | None
    aerial_time: float | None
    query_views: dict[str, ViewTensors] = field(default_factory=dict)
    raster_path: Path | None = None

    @property
    def has_views(self) -> bool:
        return self.views is not None

    @property
    def has_aerial(self) -> bool:
        return self.aerial is not None

    @property
    def has_raster(self) -> bool:
        return self.raster_path is not None and self.raster_path.is_file()


def view_poses(seg: Segment, picks: Sequence[int]) -> Pose3:
    """world_T_cam (batch (V,), float64) of the views ``picks`` of ``seg``, from the dataset records."""
    if not picks:
        return Pose3.from_matrix(torch.zeros(0, 4, 4, dtype=torch.float64))
    return Pose3.from_matrix(torch.as_tensor(np.stack([seg.views[i].world_T_cam for i in picks])))


def load_query_views(reader: DatasetReader, queries: Sequence[Query]) -> dict[str, ViewTensors]:
    """Query id -> the tensors of its single view, in the order of ``queries`` (each loaded once)."""
    out: dict[str, ViewTensors] = {}
    for q in queries:
        if q.id not in out:
            out[q.id] = load_views(reader, [q.view], f"query {q.id}")
    return out


def tile_inputs(
    reader: DatasetReader,
    segment: str,
    tile: str,
    selection: ViewSelection = ViewSelection(),
    modalities: Sequence[str] = MODALITIES,
    queries: Sequence[Query] = (),
    picks: Sequence[int] | None = None,
) -> TileInputs:
    """The inputs of tile ``tile`` of segment ``segment``: the map views chosen by ``selection`` (or the view
    indices ``picks``), their images if "streetview" is in ``modalities``, the segment's aerial image if
    "aerial" is, the views of ``queries`` and the raster path."""
    unknown = [m for m in modalities if m not in MODALITIES]
    if unknown:
        raise ValueError(f"unknown modalities {unknown}; choose from {MODALITIES}")
    seg = reader.segment(segment)
    t = seg.tile(tile).tile
    chosen = list(selection.pick(seg, t) if picks is None else picks)
    views = None
    if chosen and "streetview" in modalities:
        views = load_views(reader, [seg.views[i] for i in chosen], f"segment {seg.id}")
    aerial = load_aerial(reader, seg.aerial[0]) if seg.aerial and "aerial" in modalities else None
    return TileInputs(
        segment=seg.id,
        tile_id=tile,
        tile=t,
        view_indices=chosen,
        views=views,
        view_poses=view_poses(seg, chosen),
        view_times=np.array([seg.views[i].time for i in chosen], np.float64),
        aerial=aerial,
        aerial_time=seg.aerial[0].time if seg.aerial else None,
        query_views=load_query_views(reader, queries),
        raster_path=reader.raster_path(seg.id, tile),
    )
