"""`snapseg rasterize`: labelled points -> surface / object rasters of a tile (see docs/rasterize.md).

File mode:    snapseg rasterize INPUT... --classes NAME|FILE.json --tile CX,CY,YAW --out OUT.npz
Dataset mode: snapseg rasterize --data DIR [--kind auto|lidar|sfm] [--workers N]
Tiles mode:   snapseg rasterize INPUT... --classes NAME|FILE.json --tiles TILES.(csv|geojson) --out DIR
              [--workers N] [--scheduler local|ADDRESS] [--chunk-points N] [--geotiff]
              (or --tiles-from-line LINE.geojson / --tiles-from-trajectory DATASET --spacing M: tiles along
              lines or camera trajectories, listed in DIR/tiles.csv)
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from snapseg.data.classes import get_class_map
from snapseg.data.pointio import FORMATS
from snapseg.geo.tiles import Tile
from snapseg.infra import settings as settings_io
from snapseg.infra.errors import InputError
from snapseg.infra.settings import add_settings_arguments

from .config import RasterConfig
from .core import bin_points, result_warnings


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="*", metavar="INPUT", help="labelled point files (file mode)")
    p.add_argument("--classes", help="class map: a name (snapseg, semantickitti, asprs) or a JSON file")
    p.add_argument("--tile", metavar="CX,CY,YAW", help="tile centre (world m) and yaw (radians, CCW from world +x)")
    p.add_argument("--out", type=Path, help="output raster .npz (file mode) or folder (tiles mode)")
    p.add_argument("--format", default="auto", choices=FORMATS, help="input format (auto: from the suffix)")
    p.add_argument("--label-attribute", default="labels", help="PLY/PCD point attribute holding the labels")
    p.add_argument("--length", type=float, default=64.0, help="tile length L along its +x (m)")
    p.add_argument("--width", type=float, default=16.0, help="tile width W along its +y (m)")
    p.add_argument("--cell", type=float, default=0.2, help="cell size (m)")
    p.add_argument("--z-range", metavar="ZMIN,ZMAX", help="keep points with ZMIN <= world z <= ZMAX")
    p.add_argument("--poses", type=Path, help="KITTI poses.txt: accumulate scans (scan i = file stem i)")
    p.add_argument("--calib", type=Path, help="KITTI calib.txt with Tr (velodyne -> cam0), used with --poses")
    p.add_argument("--preview", type=Path, help="also write a coloured PNG preview with a legend")
    d = p.add_argument_group("dataset mode")
    d.add_argument("--data", type=Path, help="dataset folder: rasterize every segment's tiles into DIR/rasters")
    d.add_argument(
        "--kind",
        default="auto",
        choices=("auto", "lidar", "sfm"),
        help="which point files to rasterize (auto: lidar when the dataset has lidar files, else sfm)",
    )
    d.add_argument(
        "--workers",
        type=int,
        help="processes (dataset mode: one segment each, default 1; tiles mode: default all CPUs)",
    )
    d.add_argument("--overwrite", action="store_true", help="redo tiles whose raster already exists")
    m = p.add_argument_group("tiles mode (many tiles in one streaming pass)")
    m.add_argument("--tiles", type=Path, help="tile list: CSV id,cx,cy,yaw[,length,width,cell] or GeoJSON rectangles")
    m.add_argument(
        "--tiles-from-line",
        type=Path,
        metavar="LINE",
        help="GeoJSON LineString(s): tiles every --spacing m along them (written to OUT/tiles.csv)",
    )
    m.add_argument(
        "--tiles-from-trajectory",
        type=Path,
        metavar="DATASET",
        help="a snapseg dataset: tiles every --spacing m along each sequence's camera trajectory "
        "(written to OUT/tiles.csv)",
    )
    m.add_argument(
        "--spacing",
        type=float,
        default=16.0,
        help="metres between tiles along --tiles-from-line / --tiles-from-trajectory",
    )
    m.add_argument("--chunk-points", type=int, default=500_000, help="points read and binned at a time")
    m.add_argument("--scheduler", help="dask: 'local' (a LocalCluster of --workers processes) or a scheduler address")
    m.add_argument("--geotiff", action="store_true", help="also write OUT/<id>.tif (surface + object bands)")
    add_settings_arguments(p, RasterConfig, RasterConfig(), title="raster semantics")


def settings(args: argparse.Namespace):
    """RasterConfig: defaults < --config < flags < --set."""
    return settings_io.resolve(RasterConfig, args, RasterConfig())


def _numbers(text: str | None, n: int, flag: str, names: str) -> list[float]:
    parts = [] if text is None else text.split(",")
    try:
        vals = [float(v) for v in parts]
    except ValueError:
        vals = []
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise InputError(flag, f"expected {n} finite comma-separated numbers {names}, got {text!r}")
    return vals


def _warn(lines: list[str]) -> None:
    for line in lines:
        print(f"snapseg rasterize: warning: {line}", file=sys.stderr)


def output_folder(args: argparse.Namespace) -> Path | None:
    """What this run writes, for the run lock: DATASET/rasters in dataset mode, else the output file."""
    return args.data / "rasters" if args.data is not None else args.out


def run(args: argparse.Namespace) -> int:
    if args.data is not None:
        return _run_dataset(args)
    if args.tiles is not None or args.tiles_from_line is not None or args.tiles_from_trajectory is not None:
        return _run_tiles(args)
    return _run_files(args)


def _run_dataset(args: argparse.Namespace) -> int:
    from .dataset_mode import rasterize_dataset  # the dataset reader (torch) only in dataset mode

    if args.inputs:
        raise InputError(args.inputs[0], "give either INPUT files or --data, not both")
    summary = rasterize_dataset(args.data, args.kind, args.workers or 1, _params(args), args.overwrite)
    _warn(summary.warnings)
    print(f"{args.data}: wrote {len(summary.written)} rasters, {len(summary.skipped)} already done")
    return 0


def _run_tiles(args: argparse.Namespace) -> int:
    # the many-tile path (process pools, writer threads) only in tiles mode: `rasterize --help` stays light
    from .stream.pipeline import StreamConfig, default_workers, rasterize_tiles
    from .stream.tiles_list import TileListConfig, write_tiles_csv

    _check_tiles_args(args)
    z_min, z_max = _numbers(args.z_range, 2, "--z-range", "ZMIN,ZMAX") if args.z_range else (None, None)
    defaults = TileListConfig(args.length, args.width, args.cell, z_min, z_max)
    params = _params(args)
    tiles, tiles_crs = _tile_list(args, defaults)
    if args.tiles is None:
        write_tiles_csv(args.out / "tiles.csv", tiles)
        if not args.inputs:
            along = args.tiles_from_line or args.tiles_from_trajectory
            print(f"{args.out / 'tiles.csv'}: {len(tiles)} tiles along {along}")
            return 0
    if not args.inputs:
        raise InputError(None, "no INPUT files")
    config = StreamConfig(
        fmt=args.format,
        label_attribute=args.label_attribute,
        workers=args.workers or default_workers(),
        scheduler=args.scheduler,
        chunk_points=args.chunk_points,
        geotiff=args.geotiff,
    )
    summary = rasterize_tiles(
        args.inputs, tiles, get_class_map(args.classes), args.out, config, params=params, tiles_crs=tiles_crs
    )
    _warn(summary.warnings)
    print(
        f"{args.out}: wrote {len(summary.written)} tiles from {summary.points} points, "
        f"{len(summary.skipped)} already done"
    )
    return 0


def _check_tiles_args(args: argparse.Namespace) -> None:
    """InputError for flags that do not go together in tiles mode."""
    lists = [
        f
        for f, v in (
            ("--tiles", args.tiles),
            ("--tiles-from-line", args.tiles_from_line),
            ("--tiles-from-trajectory", args.tiles_from_trajectory),
        )
        if v is not None
    ]
    if len(lists) > 1:
        raise InputError(lists[0], f"give one of {', '.join(lists)}, not several")
    for flag, value in (("--tile", args.tile), ("--poses", args.poses), ("--preview", args.preview)):
        if value is not None:
            raise InputError(flag, "not available with --tiles / --tiles-from-line")
    if args.out is None:
        raise InputError("--out", "required: the output folder")
    if args.out.suffix.lower() == ".npz" or args.out.is_file():
        raise InputError(args.out, "with --tiles, --out is a folder (one <id>.npz per tile)")
    if args.inputs and args.classes is None:
        raise InputError("--classes", "required with INPUT files")


def _tile_list(args: argparse.Namespace, defaults):
    """(tiles, CRS text of the tile list or None) of --tiles, --tiles-from-line or --tiles-from-trajectory."""
    if args.tiles is not None:
        from .stream.tiles_list import read_tiles  # tiles mode only, as in _run_tiles

        return read_tiles(args.tiles, defaults)
    from .stream.tiles_along import tiles_along_lines, tiles_along_trajectory  # the dataset reader (torch)

    if args.tiles_from_line is not None:
        return tiles_along_lines(args.tiles_from_line, args.spacing, defaults), None
    return tiles_along_trajectory(args.tiles_from_trajectory, args.spacing, defaults)


def _params(args: argparse.Namespace):
    return settings(args)


def _run_files(args: argparse.Namespace) -> int:
    # the point sources and KITTI poses only in file mode: `rasterize --help` stays light
    from snapseg.data.kitti_calib import read_calib, read_poses, world_T_scans

    from .sources import PointSource, load_sources

    if not args.inputs:
        raise InputError(None, "no INPUT files (or use --data DIR)")
    for flag, value in (("--classes", args.classes), ("--tile", args.tile), ("--out", args.out)):
        if value is None:
            raise InputError(flag, "required in file mode")
    if args.out.suffix.lower() != ".npz":
        raise InputError(args.out, "output raster must be a .npz file")
    if args.preview is not None and args.preview.suffix.lower() != ".png":
        raise InputError(args.preview, "preview must be a .png file")
    if args.calib is not None and args.poses is None:
        raise InputError(args.calib, "--calib needs --poses")
    cx, cy, yaw = _numbers(args.tile, 3, "--tile", "CX,CY,YAW")
    z_min, z_max = _numbers(args.z_range, 2, "--z-range", "ZMIN,ZMAX") if args.z_range else (None, None)
    try:
        tile = Tile(cx, cy, yaw, args.length, args.width, args.cell, z_min, z_max)
    except ValueError as e:
        raise InputError("--tile", str(e)) from None
    params = _params(args)
    cmap = get_class_map(args.classes)
    poses = None
    if args.poses is not None:
        poses = world_T_scans(read_poses(args.poses), read_calib(args.calib) if args.calib else None)
    sources = [PointSource(Path(p), cmap, args.format, args.label_attribute) for p in args.inputs]
    points = load_sources(sources, poses)
    result = bin_points(points.xyz, points.ids, tile, params)
    if result.num_nonfinite:
        _warn([f"{f}: dropped {n} points with non-finite coordinates" for f, n in points.nonfinite_by_file().items()])
    _warn([f"{args.out}: {w}" for w in result_warnings(result) if "non-finite" not in w])
    if args.preview is not None:
        from .preview import write_preview  # matplotlib only with --preview

        write_preview(result, args.preview)
    result.save(args.out)
    print(
        f"{args.out}: {result.num_in_tile} of {result.num_points} points in the tile, "
        f"{int(result.observed.sum())} cells observed, {int((result.surface != 255).sum())} with a surface"
    )
    return 0
