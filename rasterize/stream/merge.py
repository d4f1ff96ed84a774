"""Merging the tasks' partial histograms in the parent, and finalising a tile from its summed counts.

The parent keeps a tile's sparse partial sums (or, once they would outgrow it, its dense histogram) until
every task whose file's bounding box overlaps the tile is in (integer addition: any task order and any
number of workers give the same sums), then hands them to a writer (:class:`rasterize.stream.writer.TileWriter`),
which finalises the tile with :func:`finalize_sparse` (core's ``finalize`` on the occupied cells).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from snapseg.geo.tiles import Tile

from ..config import RasterConfig
from ..core import SLOTS, RasterResult, finalize
from .plan import Task
from .runner import Partial

Counts = list  # a tile's summed counts in the making: [(flat index int32, count uint32), ...] partial sums


@dataclass
class TileMerger:
    """Sums the partial histograms of the tasks; a tile is finished once every task that may touch it is in.

    A tile in flight keeps the sparse partial sums it received (8 B per nonzero entry) until they would
    take more than half its dense histogram (rows * cols * 11 uint32: 1.1 MB at 80 x 320), then one dense
    histogram: a sparsely hit tile costs what its points cost, a dense one at most 1.1 MB.
    """

    tiles: tuple[Tile, ...]
    tasks: list[Task]
    hists: dict[int, np.ndarray | Counts] = field(default_factory=dict)
    waiting: np.ndarray = field(init=False)  # (T,) tasks still to come per tile

    def __post_init__(self):
        self.waiting = np.zeros(len(self.tiles), np.int64)
        for task in self.tasks:
            self.waiting[list(task.tiles)] += 1
        self._entries: dict[int, int] = {}

    def untouched(self) -> list[int]:
        """Tiles no task can touch (no file overlaps them): finished from the start, empty."""
        return np.flatnonzero(self.waiting == 0).tolist()

    def add(self, part: Partial) -> list[int]:
        """Merge one task's partial sums; returns the tiles this completes."""
        for t, (nz, vals) in part.hists.items():
            if t not in part.task.tiles:
                raise RuntimeError(f"task {part.task} returned counts for tile {t} it was not planned for")
            held = self.hists.get(t)
            if isinstance(held, np.ndarray):
                held[nz] += vals
                continue
            if held is None:
                held = self.hists[t] = []
            held.append((nz, vals))
            self._entries[t] = self._entries.get(t, 0) + len(nz)
            rows, cols = self.tiles[t].shape
            if self._entries[t] * 2 > rows * cols * SLOTS // 2:  # 8 B per sparse entry vs 4 B per dense one
                hist = self.hists[t] = np.zeros(rows * cols * SLOTS, np.uint32)
                for nz, vals in held:  # nz are unique within one partial: fancy += adds each entry once
                    hist[nz] += vals
                del self._entries[t]
        done = []
        for t in part.task.tiles:
            self.waiting[t] -= 1
            if self.waiting[t] == 0:
                done.append(t)
        return done

    def take(self, t: int) -> np.ndarray | Counts:
        """The summed counts of finished tile t, handed over (the merger forgets them): a dense histogram
        or the list of partial sums (see :func:`finalize_sparse`)."""
        self._entries.pop(t, None)
        return self.hists.pop(t, [])


def occupied_cells(tile: Tile, counts: np.ndarray | Counts) -> tuple[np.ndarray, np.ndarray]:
    """A tile's summed counts (dense histogram or partial sums) -> (ascending flat cell indices of the cells
    with any count (m,), their histogram rows (m, 11) uint32)."""
    if isinstance(counts, np.ndarray):
        nz = np.flatnonzero(counts)
        vals = counts[nz]
    elif not counts:
        nz, vals = np.zeros(0, np.int64), np.zeros(0, np.uint32)
    elif len(counts) == 1:
        nz, vals = counts[0]
    else:  # partial sums of several tasks: sum the entries they share
        nz = np.concatenate([a for a, _ in counts])
        vals = np.concatenate([v for _, v in counts])
        order = np.argsort(nz, kind="stable")
        nz, vals = nz[order], vals[order]
        if len(nz):
            first = np.flatnonzero(np.concatenate([[True], nz[1:] != nz[:-1]]))
            nz, vals = nz[first], np.add.reduceat(vals, first).astype(np.uint32)
    nz = nz.astype(np.int64)
    cell = nz // SLOTS  # non-decreasing, as nz ascends: a cell's entries are adjacent
    new = np.empty(len(cell), bool)
    new[:1] = True
    np.not_equal(cell[1:], cell[:-1], out=new[1:])
    cells, row = cell[new], np.cumsum(new) - 1
    hist = np.zeros((len(cells), SLOTS), np.uint32)
    hist[row, nz - cell * SLOTS] = vals  # entries are unique: plain assignment
    return cells, hist


def finalize_sparse(tile: Tile, counts: np.ndarray | Counts, params: RasterConfig = RasterConfig()) -> RasterResult:
    """``finalize`` (rasterize.core) of a tile from its summed counts, run on its occupied cells only.

    core.finalize works cell by cell (a cell's rasters depend on its own 11 counts alone), so it runs here
    on the m occupied cells plus one empty cell, laid out as a 1 x (m + 1) tile, and the result is scattered
    back; every unoccupied cell gets the empty cell's values. Equal to ``finalize`` on the dense histogram
    (tested), in a tenth of the time when few cells are hit: the dense form spends ~2 ms per 80 x 320 tile
    in numpy reductions over the 11-long slot axis.
    """
    rows, cols = tile.shape
    cells, hist = occupied_cells(tile, counts)
    m = len(cells)
    packed = np.zeros((m + 1) * SLOTS, np.uint32)  # the last cell stays empty
    packed[: m * SLOTS] = hist.ravel()
    part = finalize(packed, Tile(0.0, 0.0, 0.0, float(m + 1), 1.0, 1.0), params)
    surface = np.full(rows * cols, part.surface[0, m], part.surface.dtype)
    surface[cells] = part.surface[0, :m]
    observed = np.full(rows * cols, part.observed[0, m], part.observed.dtype)
    observed[cells] = part.observed[0, :m]
    objects = np.empty((rows * cols, part.objects.shape[-1]), part.objects.dtype)
    objects[:] = part.objects[0, m]
    objects[cells] = part.objects[0, :m]
    out = np.zeros((rows * cols, part.counts.shape[-1]), part.counts.dtype)
    out[cells] = part.counts[0, :m]
    return RasterResult(
        surface.reshape(rows, cols),
        objects.reshape(rows, cols, -1),
        out.reshape(rows, cols, -1),
        observed.reshape(rows, cols),
        tile,
        params,
        0,
        part.num_in_tile,
        0,
    )
