"""Outputs of the many-tile mode beside the raster NPZs (:meth:`rasterize.core.RasterResult.save`): a GeoTIFF
per tile and the GeoJSON index.

GeoTIFF (rasterio, deflate): band 1 = surface (uint8, 255 = none, the nodata value), bands 2-6 = the
object classes (uint8 0/1, OBJECT_CLASSES order). Pixel (row i, col j) is raster cell [i, j] of the NPZ,
unflipped, and the affine transform maps pixel corner coordinates (col, row) to world xy, rotation
included: x = cx + cell (cos(yaw) col - sin(yaw) row) - cos(yaw) L/2 + sin(yaw) W/2, and likewise y.
For yaw 0 that is a south-up image (row 0 is the tile's -y edge); GIS tools honour the transform.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import rasterio
from affine import Affine
from rasterio.crs import CRS

from snapseg.data.classes import OBJECT_CLASSES
from snapseg.infra.atomic import atomic_path, write_json

from .core import RasterResult
from .stream.tiles_list import footprint


def tile_transform(result: RasterResult):
    """The affine.Affine world_xy = A * (col, row) of a tile's raster (pixel corners)."""
    t = result.tile
    c, s = math.cos(t.yaw), math.sin(t.yaw)
    hl, hw = t.length / 2, t.width / 2
    return Affine(c * t.cell, -s * t.cell, t.cx - c * hl + s * hw, s * t.cell, c * t.cell, t.cy - s * hl - c * hw)


def write_geotiff(result: RasterResult, path: str | Path, crs=None) -> Path:
    """Write the tile's surface + object bands as a GeoTIFF atomically; ``crs``: a pyproj CRS or None."""
    rows, cols = result.tile.shape
    bands = np.concatenate([result.surface[None], np.moveaxis(result.objects, -1, 0)]).astype(np.uint8)
    profile = dict(
        driver="GTiff",
        width=cols,
        height=rows,
        count=len(bands),
        dtype="uint8",
        nodata=255,
        transform=tile_transform(result),
        compress="deflate",
        crs=None if crs is None else CRS.from_wkt(crs.to_wkt()),
    )
    with atomic_path(path) as tmp:
        with rasterio.open(tmp, "w", **profile) as ds:
            ds.write(bands)
            ds.set_band_description(1, "surface")
            for k, name in enumerate(OBJECT_CLASSES, start=2):
                ds.set_band_description(k, name)
    return Path(path)


def tile_index_feature(tile_id: str, result: RasterResult) -> dict:
    """GeoJSON Feature of a written tile: footprint polygon (world xy) and id, points (of the 10 classes),
    observed share of the cells, and the tile's parameters."""
    t = result.tile
    return {
        "type": "Feature",
        "geometry": {"type": "Polygon", "coordinates": [footprint(t).tolist()]},
        "properties": {
            "id": tile_id,
            "points": int(result.counts.sum(dtype=np.int64)),
            "observed_share": round(float(result.observed.mean()), 6),
            "cx": t.cx,
            "cy": t.cy,
            "yaw": t.yaw,
            "length": t.length,
            "width": t.width,
            "cell": t.cell,
        },
    }


def write_index(path: str | Path, features: list[dict], crs=None) -> None:
    """Write the index FeatureCollection atomically; the CRS goes in a (GeoJSON 2008) ``crs`` member."""
    doc: dict = {"type": "FeatureCollection", "features": features}
    if crs is not None:
        auth = crs.to_authority()
        name = f"urn:ogc:def:crs:{auth[0]}::{auth[1]}" if auth else crs.to_wkt()
        doc["crs"] = {"type": "name", "properties": {"name": name}}
    write_json(path, doc)
