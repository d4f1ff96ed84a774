"""`snapseg localize --stitched DIR`: tile maps cropped from a stitched map (localize.stitch.grid.crop_tile) instead of
built, so the solvers run unchanged against a large-area map."""

from __future__ import annotations

from dataclasses import replace

import torch

from snapseg.geo.tiles import Tile
from snapseg.infra.errors import InputError
from snapseg.infra.progress import log
from snapseg.model import NeuralMap

from ..evaluate import VARIANTS
from .build import mapper_digest
from .files import META_FILE, load_stitched
from .grid import Stitched, crop_tile


class StitchedMapper:
    """A mapper whose ``build_map`` crops the tile's map from a stitched map (matching features by the
    mapper's head on the cropped features) instead of building it; everything else is the mapper's.
    Only the stitched map's modality variant can be asked for: the inputs ``build_map`` gets must match it."""

    def __init__(self, mapper, stitched: Stitched, check_digest: bool = True):
        self.mapper, self.stitched = mapper, stitched
        mod = stitched.meta.get("modality", "multi")
        self.modality = mod
        self.needs = set(VARIANTS.get(mod, ()))
        if check_digest and "mapper" in stitched.meta:
            want, have = stitched.meta["mapper"].get("digest"), mapper_digest(mapper)
            if want != have:
                where = stitched.folder / META_FILE if stitched.folder is not None else META_FILE
                raise InputError(where, "the stitched map was built by another mapper (its mapper digest differs)")

    def __getattr__(self, name):  # config, parameters, build_query, ...
        if name in ("mapper", "stitched"):
            raise AttributeError(name)
        return getattr(self.mapper, name)

    def build_map(self, tile: Tile, views, aerial, train: bool = False) -> NeuralMap:
        given = ({"streetview"} if views is not None and len(views) > 0 else set()) | (
            {"aerial"} if aerial is not None else set()
        )
        if given != self.needs:
            raise ValueError(f"the stitched map is the {self.modality!r} variant; asked for inputs {sorted(given)}")
        dev = self.mapper.matching_head.weight.device if hasattr(self.mapper, "matching_head") else torch.device("cpu")
        f, v = crop_tile(self.stitched, tile)
        f, v = f.to(dev), v.to(dev)
        with torch.no_grad():
            m = self.mapper.match(f.permute(1, 2, 0), v).permute(2, 0, 1)
        return NeuralMap(f, v, m, tile)


def stitched_localization(mapper, reader, opts):
    """`snapseg localize --stitched DIR`: (the mapper wrapped so that tile maps are cropped from DIR's stitched
    map, the options with modalities = the map's variant). The reader's split keeps only the segments the map
    was built from, so every evaluated query's tile lies on the map."""
    st = load_stitched(opts.stitched)
    wrapped = StitchedMapper(mapper, st)
    if list(opts.modalities) != [wrapped.modality]:
        log.info(
            f"note: --stitched: the map is the {wrapped.modality!r} variant, which replaces --modalities "
            f"{','.join(opts.modalities)}"
        )
        opts = replace(opts, modalities=[wrapped.modality])
    segs = {t["segment"] for t in st.meta.get("tiles", [])}
    if opts.split in reader.splits:
        reader.queries()  # parsed (and checked against every segment) before the split is narrowed
        reader.splits[opts.split] = [s for s in reader.splits[opts.split] if s in segs]
    return wrapped, opts
