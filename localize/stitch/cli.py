"""`snapseg map`: build the neural map of every tile of a split's segments and stitch them into one large map.

Each tile's map is built as `snapseg localize` builds it (the same map views: the run's map_views evenly
spread over those within view_margin of the tile and facing it), resampled onto one north-up grid in the
dataset's local frame, and overlapping tiles are combined by cell-wise max (localize.stitch.grid).

OUT/ (written whole, then swapped in; an existing OUT is replaced only with --overwrite):
  map.safetensors   features float16 (C, rows, cols) (0 where invalid), valid bool (rows, cols)
  map.json          format snapseg.stitched_map, version, origin_local (top-left corner, local metres),
                    origin_crs (the same in the dataset's CRS), crs, cell, shape, channels, modality, tiles
                    used, mapper digest and config, resampling conventions
  preview.png       PCA-to-RGB of the valid cells (north up; invalid cells black)
  map.yaml          the resolved settings (MapConfig; accepted back by --config)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from snapseg.data.dataset import DatasetReader
from snapseg.infra import settings as settings_io
from snapseg.infra.atomic import atomic_dir
from snapseg.infra.errors import InputError
from snapseg.infra.progress import log
from snapseg.infra.settings import add_settings_arguments, dump
from snapseg.model import NeuralMapper

from ..evaluate import VARIANTS
from .build import MapConfig, build_stitched
from .files import SETTINGS_FILE, save_stitched


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="dataset folder")
    p.add_argument("--mapper", type=Path, required=True, help="pretraining run folder (or its mapper.json)")
    p.add_argument("--out", type=Path, required=True, help="output folder (written whole)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    add_settings_arguments(p, MapConfig, MapConfig())


def settings(args: argparse.Namespace):
    return settings_io.resolve(MapConfig, args, MapConfig())


def run(args: argparse.Namespace) -> int:
    from ..run import read_run, torch_device  # localization's run module (its report, the SfM baseline) only here

    opts = settings(args)
    if args.out.exists() and not args.overwrite:
        raise InputError(args.out, "exists; pass --overwrite to replace it")
    reader = DatasetReader(args.data)
    mapper = NeuralMapper.load(args.mapper).to(torch_device(opts.accelerator)).eval()
    if not set(VARIANTS[opts.modality]) <= set(mapper.config.modalities):
        raise InputError(
            args.mapper,
            f"modality {opts.modality!r} needs {list(VARIANTS[opts.modality])} but the "
            f"mapper was trained with {sorted(mapper.config.modalities)}",
        )
    c = read_run(Path(args.mapper)).config
    st = build_stitched(reader, mapper, opts, c.map_views, c.view_margin, c.min_view_overlap, progress=True)
    st.meta["mapper"]["path"] = str(args.mapper)
    with atomic_dir(args.out) as tmp:
        save_stitched(tmp, st, preview=opts.preview)
        (tmp / SETTINGS_FILE).write_text(dump(opts))
    g = st.grid
    log.info(f"{len(st.meta['tiles'])} tiles stitched in {st.meta['seconds']:.1f} s")
    print(
        f"map of {g.rows} x {g.cols} cells at {g.cell:g} m ({st.meta['valid_cells']} valid), top-left corner "
        f"({g.x0:.2f}, {g.y0:.2f}) local, written to {args.out}"
    )
    return 0
