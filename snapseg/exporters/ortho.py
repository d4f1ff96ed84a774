"""The orthophoto part of `snapseg export`: one GeoTIFF mosaic of every segment's aerial tiles.

The mosaic is north-up in the CRS at the tiles' ground sampling distance (tiles of different gsd are
refused), on the pixel grid of the aerial tiles: its top-left corner is the leftmost tile's x0 and the
topmost tile's y0 (local + origin), and every tile must lie a whole number of pixels from it (within 0.01
pixel; tiles on different grids would need resampling: refused). Pixels are copied as they are, in segment
order (a later tile over an earlier one where they overlap). Uncovered pixels are nodata, through an
internal mask (0 where no tile covers), so that black pixels of a tile stay valid; their RGB values are 0.
Written tiled (512 x 512) with deflate compression, tile by tile: only the covered blocks take space.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
from affine import Affine
from PIL import Image, UnidentifiedImageError
from rasterio.crs import CRS as RioCRS
from rasterio.windows import Window

from snapseg.data.dataset import Aerial, DatasetReader
from snapseg.data.images import read_image
from snapseg.geo.georef import Georef
from snapseg.infra.atomic import atomic_path
from snapseg.infra.errors import InputError

BLOCK = 512
GRID_TOLERANCE = 0.01  # pixels


def aerial_tiles(reader: DatasetReader) -> list[tuple[Aerial, Path]]:
    """Every segment's aerial tiles, each image file once."""
    out, seen = [], set()
    for seg in reader.segments():
        for a in seg.aerial:
            path = reader.path(a.image).resolve()
            if path not in seen:
                seen.add(path)
                out.append((a, path))
    return out


def _grid(tiles: list[tuple[Aerial, Path]], sizes: list[tuple[int, int]], where: Path):
    """(gsd, x0, y0, width, height, [(col, row) of each tile]) of the mosaic, local metres."""
    gsds = sorted({a.gsd for a, _ in tiles})
    if len(gsds) > 1:
        raise InputError(where, f"aerial tiles of different gsd ({', '.join(map(str, gsds))} m): one mosaic needs one")
    g = gsds[0]
    x0 = min(a.origin[0] for a, _ in tiles)
    y0 = max(a.origin[1] for a, _ in tiles)
    offsets = []
    for a, path in tiles:
        col, row = (a.origin[0] - x0) / g, (y0 - a.origin[1]) / g
        off = max(abs(col - round(col)), abs(row - round(row)))
        if off > GRID_TOLERANCE:
            raise InputError(
                path,
                f"aerial tile {a.id!r} lies {off:.2f} pixel off the mosaic's grid: one mosaic needs tiles on one grid",
            )
        offsets.append((round(col), round(row)))
    width = max(c + w for (c, _), (w, _) in zip(offsets, sizes))
    height = max(r + h for (_, r), (_, h) in zip(offsets, sizes))
    return g, x0, y0, width, height, offsets


@dataclass
class Mosaic:
    """The mosaic's plan: its tiles and grid (local metres), checked before anything is written."""

    tiles: list[tuple[Aerial, Path]]
    gsd: float
    x0: float  # top-left corner, local metres
    y0: float
    width: int
    height: int
    offsets: list[tuple[int, int]]  # (col, row) of each tile's top-left pixel


def plan_mosaic(reader: DatasetReader) -> Mosaic | None:
    """The mosaic of the dataset's aerial tiles (None without any); InputError for tiles of different gsd
    or off one pixel grid. Reads only the images' headers."""
    tiles = aerial_tiles(reader)
    if not tiles:
        return None
    sizes = []
    for _, path in tiles:
        try:
            with Image.open(path) as im:
                sizes.append(im.size)
        except (OSError, UnidentifiedImageError) as e:
            raise InputError(path, f"not a readable image: {e}") from None
    return Mosaic(tiles, *_grid(tiles, sizes, reader.root / "dataset.json"))


def write_orthophoto(mosaic: Mosaic, georef: Georef, path: Path) -> dict:
    """Write the mosaic to ``path`` (GeoTIFF, RGB uint8, internal nodata mask). Returns {"size": [w, h],
    "gsd", "tiles", "top_left": [E, N] in the CRS}."""
    g, left, top = mosaic.gsd, mosaic.x0 + georef.origin[0], mosaic.y0 + georef.origin[1]
    profile = {
        "driver": "GTiff",
        "width": mosaic.width,
        "height": mosaic.height,
        "count": 3,
        "dtype": "uint8",
        "crs": RioCRS.from_wkt(georef.pyproj_crs().to_wkt()),
        "transform": Affine(g, 0.0, left, 0.0, -g, top),
        "tiled": True,
        "blockxsize": BLOCK,
        "blockysize": BLOCK,
        "compress": "deflate",
        "photometric": "RGB",
        "sparse_ok": True,
    }
    with atomic_path(path) as tmp:
        with rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True), rasterio.open(tmp, "w", **profile) as dst:
            for (_, src), (c, r) in zip(mosaic.tiles, mosaic.offsets):
                im = read_image(src)  # (H, W, 3) uint8
                window = Window(c, r, im.shape[1], im.shape[0])
                dst.write(np.ascontiguousarray(im.transpose(2, 0, 1)), window=window)
                dst.write_mask(np.full(im.shape[:2], 255, np.uint8), window=window)
    return {"size": [mosaic.width, mosaic.height], "gsd": g, "tiles": len(mosaic.tiles), "top_left": [left, top]}
