"""Writing finished tiles of the many-tile path on threads of the parent while it goes on merging."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from snapseg.geo.tiles import Tile

from ..config import RasterConfig
from ..output import tile_index_feature, write_geotiff
from .merge import Counts, finalize_sparse


class TileWriter:
    """Finalises and writes finished tiles on ``threads`` threads of the parent while it goes on merging
    (zlib, numpy's reductions and GDAL release the GIL). At most ``2 * threads`` tiles wait, each holding its
    counts; :meth:`submit` blocks beyond that, which bounds the parent's memory when writing is the
    slower side. Per tile: finalize, GeoTIFF (optional), then the NPZ last, atomically (snapseg.infra.atomic): an
    existing NPZ is a complete tile, which is what resume relies on."""

    def __init__(self, out: Path, params: RasterConfig, geotiff: bool, crs, threads: int):
        self.out, self.params, self.geotiff, self.crs = out, params, geotiff, crs
        self._pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="snapseg-write")
        self._slots = threading.Semaphore(2 * threads)
        self._futures: set = set()
        self.features: dict[str, dict] = {}  # tile id -> its index.geojson feature
        self.empty: set[str] = set()  # ids of tiles with no point

    def submit(self, name: str, tile: Tile, counts: np.ndarray | Counts) -> None:
        self._slots.acquire()
        try:
            fut = self._pool.submit(self._write, name, tile, counts)
        except BaseException:
            self._slots.release()
            raise
        fut.add_done_callback(lambda _: self._slots.release())
        self._futures.add(fut)
        self._collect([f for f in self._futures if f.done()])  # a failed write stops the run early

    def _write(self, name: str, tile: Tile, counts: np.ndarray | Counts) -> tuple[str, dict, bool]:
        result = finalize_sparse(tile, counts, self.params)
        del counts
        if self.geotiff:
            write_geotiff(result, self.out / f"{name}.tif", self.crs)
        result.save(self.out / f"{name}.npz")  # last: an existing NPZ means the tile is complete
        return name, tile_index_feature(name, result), result.num_in_tile == 0

    def _collect(self, done) -> None:
        for fut in done:
            self._futures.discard(fut)
            name, feature, empty = fut.result()
            self.features[name] = feature
            if empty:
                self.empty.add(name)

    def close(self) -> None:
        """Wait for every submitted tile (raises the first write error)."""
        try:
            self._collect(list(as_completed(list(self._futures))))
        finally:
            self._pool.shutdown(wait=True, cancel_futures=True)

    def abort(self) -> None:
        """Drop the tiles not yet started; let the running ones finish their (atomic) writes."""
        self._pool.shutdown(wait=True, cancel_futures=True)
