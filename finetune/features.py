"""Ground-truth rasters in, cached frozen neural maps out.

A *labelled tile* is a dataset tile with a raster ``DATASET/rasters/<segment>/<tile>.npz``. Its key is
``<segment>__<tile>``. :func:`extract_split` runs a mapper frozen (eval mode, ``torch.no_grad``) over the
labelled tiles of one split and caches, per tile, ``CACHE/<split>/<key>.npz`` (see docs/finetune.md):

    features (C, R, W) float16   neural map, 0 where invalid
    valid    (R, W) bool         neural-map validity
    surface  (R, W) uint8        GT surface ids 0-4, 255 = none (raster layout)
    objects  (R, W, 5) bool      GT objects
    observed (R, W) bool         cells with at least one labelled point
    tile     (6,) float64        [cx, cy, yaw, L, W, cell]
    segment, tile_id             unicode scalars
    mapper_digest, raster_digest unicode scalars (sha256): a cache entry is reused only if both match
    content_digest               unicode scalar: sha256 of all the arrays above; a damaged entry is rebuilt
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from snapseg.data.classes import NO_SURFACE
from snapseg.data.dataset import DatasetReader
from snapseg.data.rasters import load_raster
from snapseg.data.tile_inputs import ViewSelection, tile_inputs
from snapseg.geo.tiles import Tile
from snapseg.infra.atomic import read_json, save_npz
from snapseg.infra.digests import file_digest, module_digest
from snapseg.infra.errors import InputError
from snapseg.infra.progress import bar


def tile_key(segment: str, tile_id: str) -> str:
    return f"{segment}__{tile_id}"


def labelled_tiles(reader: DatasetReader, split: str) -> list[tuple[str, str]]:
    """(segment, tile id) of every tile of ``split``; InputError naming the first missing raster."""
    out = []
    for seg in reader.segments(split):
        for t in seg.tiles:
            path = reader.raster_path(seg.id, t.id)
            if not path.is_file():
                raise InputError(path, "ground-truth raster does not exist (run `snapseg rasterize --data` first)")
            out.append((seg.id, t.id))
    return out


@dataclass
class CachedTile:
    """One cached tile: neural map + validity + GT, as stored (features float16)."""

    key: str
    segment: str
    tile_id: str
    tile: Tile
    features: np.ndarray
    valid: np.ndarray
    surface: np.ndarray
    objects: np.ndarray
    observed: np.ndarray

    def scored(self) -> tuple[np.ndarray, np.ndarray]:
        """(valid surface cells, valid object cells) (R, W) bool: labelled/observed and map-valid."""
        obj = self.observed & self.valid
        return obj & (self.surface != NO_SURFACE), obj


def load_cached(path: Path) -> CachedTile:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
        return CachedTile(
            str(a["key"]),
            str(a["segment"]),
            str(a["tile_id"]),
            Tile.from_array(a["tile"]),
            a["features"],
            a["valid"].astype(bool),
            a["surface"],
            a["objects"].astype(bool),
            a["observed"].astype(bool),
        )
    except (OSError, ValueError, KeyError) as e:
        raise InputError(path, f"not a readable feature cache file: {e}") from None


def content_digest(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over arrays' names, dtypes, shapes and bytes (in name order)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _cache_is_fresh(path: Path, mapper_digest: str, raster_digest: str) -> bool:
    """True if ``path`` is a complete cache entry of this mapper and raster whose arrays still hash to its
    ``content_digest``; a truncated, corrupt or stale entry is False (and rebuilt)."""
    if not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
        stored = str(a.pop("content_digest"))
        return (
            str(a["mapper_digest"]) == mapper_digest
            and str(a["raster_digest"]) == raster_digest
            and stored == content_digest(a)
        )
    except Exception:  # noqa: BLE001 -- np.load raises zipfile, EOF, OS and value errors on damaged files
        return False


@dataclass(frozen=True)
class ViewChoice:
    """Which of a segment's views map a tile (``snapseg.data.views.views_for_tile``): cameras within ``margin``
    metres of the tile whose ground frustum has at least ``min_overlap`` of its area on it. The default
    takes every view; :meth:`of_run` takes the pretraining run's own choice, so the frozen mapper sees the
    kind of maps it was trained on. ``modalities``: the inputs the mapper reads (its config's)."""

    margin: float = math.inf
    min_overlap: float = 0.0
    modalities: tuple[str, ...] = ("streetview", "aerial")

    @classmethod
    def of_run(cls, mapper_json: Path) -> ViewChoice:
        """From ``pretrain.json`` beside a mapper (keys ``view_margin``, ``min_view_overlap``), else all views."""
        path = Path(mapper_json).parent / "pretrain.json"
        if not path.is_file():
            return cls()
        d = read_json(path)
        return cls(float(d.get("view_margin", math.inf)), float(d.get("min_view_overlap", 0.0)))

    @property
    def tag(self) -> str:
        return f"views(margin={self.margin:g}, min_overlap={self.min_overlap:g})"


def mapper_inputs(reader: DatasetReader, segment: str, tile_id: str, choice: ViewChoice = ViewChoice()):
    """The mapper inputs of one tile: (ViewTensors of its map views or None, AerialTensor or None), of the
    modalities in ``choice``; InputError naming the segment if the tile has none of them."""
    selection = ViewSelection(margin=choice.margin, min_overlap=choice.min_overlap)
    inputs = tile_inputs(reader, segment, tile_id, selection, choice.modalities)
    if inputs.views is None and inputs.aerial is None:
        use_views, use_aerial = "streetview" in choice.modalities, "aerial" in choice.modalities
        within = f" within {choice.margin:g} m" if math.isfinite(choice.margin) else ""
        missing = ([f"no view sees it{within}"] if use_views else []) + (["no aerial image"] if use_aerial else [])
        raise InputError(reader.path(f"segments/{segment}/segment.json"), f"tile {tile_id}: {' and '.join(missing)}")
    return inputs.views, inputs.aerial


def extract_split(
    reader: DatasetReader,
    mapper: torch.nn.Module,
    split: str,
    cache_dir: Path,
    progress: bool = True,
    items: list[tuple[str, str]] | None = None,
    views: ViewChoice = ViewChoice(),
) -> list[Path]:
    """Cache the frozen neural maps of every labelled tile of ``split`` (or of ``items``, (segment, tile)
    pairs) under ``cache_dir/split``.

    The mapper runs in eval mode under ``torch.no_grad``; its training flag is restored afterwards.
    Entries whose mapper and raster digests match are reused. Returns the cache files in tile order.
    """
    items = labelled_tiles(reader, split) if items is None else items
    digest = module_digest(mapper) + "+" + views.tag  # a cached map depends on the mapper and its inputs
    was_training = mapper.training
    mapper.eval()
    paths = []

    try:
        for seg_id, tile_id in bar(items, desc=f"neural maps ({split})", enabled=progress and bool(items)):
            key = tile_key(seg_id, tile_id)
            out = Path(cache_dir) / split / f"{key}.npz"
            raster_path = reader.raster_path(seg_id, tile_id)
            raster_digest = file_digest(raster_path)
            paths.append(out)
            if _cache_is_fresh(out, digest, raster_digest):
                continue
            tile = reader.segment(seg_id).tile(tile_id).tile
            labels = load_raster(raster_path, tile)
            with torch.no_grad():
                nm = mapper.build_map(tile, *mapper_inputs(reader, seg_id, tile_id, views), train=False)
            feats, valid = nm.features, nm.valid
            if tuple(valid.shape) != labels.surface.shape:
                raise InputError(
                    raster_path, f"raster shape {labels.surface.shape} differs from the neural map {tuple(valid.shape)}"
                )
            arrays = dict(
                features=feats.detach().cpu().to(torch.float16).numpy(),
                valid=valid.cpu().numpy().astype(bool),
                surface=labels.surface,
                objects=labels.objects,
                observed=labels.observed,
                tile=tile.to_array(),
                key=np.array(key),
                segment=np.array(seg_id),
                tile_id=np.array(tile_id),
                mapper_digest=np.array(digest),
                raster_digest=np.array(raster_digest),
            )
            # uncompressed: zlib saves a third of a float16 map's bytes but costs 0.2 s per tile
            save_npz(out, compressed=False, content_digest=np.array(content_digest(arrays)), **arrays)
    finally:
        mapper.train(was_training)
    return paths
