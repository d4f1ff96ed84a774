"""Outputs of the many-tile mode: the raster NPZ (fast deflate), a GeoTIFF per tile, the GeoJSON index.

NPZ: exactly the arrays of :meth:`rasterize.core.RasterResult.save` (docs/format.md), deflated at zlib
level 1 instead of ``np.savez_compressed``'s 6: about 3x less CPU per tile for files ~1.5x larger; np.load
(and RasterResult.load) read any level.

GeoTIFF (rasterio, deflate): band 1 = surface (uint8, 255 = none, the nodata value), bands 2-6 = the
object classes (uint8 0/1, OBJECT_CLASSES order). Pixel (row i, col j) is raster cell [i, j] of the NPZ,
unflipped, and the affine transform maps pixel corner coordinates (col, row) to world xy, rotation
included: x = cx + cell (cos(yaw) col - sin(yaw) row) - cos(yaw) L/2 + sin(yaw) W/2, and likewise y.
For yaw 0 that is a south-up image (row 0 is the tile's -y edge); GIS tools honour the transform.
"""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import numpy as np

from snapseg.atomic import atomic_path, write_json
from snapseg.classes import OBJECT_CLASSES, SURFACE_CLASSES

from .core import RasterResult
from .tiles_list import footprint

NPZ_LEVEL = 1  # zlib level of the tiles' NPZs


def raster_arrays(result: RasterResult) -> dict[str, np.ndarray]:
    """The named arrays of a raster NPZ, as :meth:`RasterResult.save` writes them (tests hold the two equal)."""
    t = result.tile
    z_range = [np.nan if t.z_min is None else t.z_min, np.nan if t.z_max is None else t.z_max]
    return dict(
        surface=np.asarray(result.surface, np.uint8),  # no copies where the dtype is already right
        objects=np.asarray(result.objects, bool),
        counts=np.asarray(result.counts, np.uint32),
        observed=np.asarray(result.observed, bool),
        surface_classes=np.array(SURFACE_CLASSES),
        object_classes=np.array(OBJECT_CLASSES),
        tile=t.to_array(),
        z_range=np.array(z_range, np.float64),
        min_points=np.array([result.params.min_surface_points, result.params.object_min_points], np.int64),
    )


def save_raster_npz(result: RasterResult, path: str | Path, level: int = NPZ_LEVEL) -> Path:
    """Write the raster NPZ of ``result`` atomically, deflated at zlib ``level`` (a zip of ``<name>.npy``
    members, as np.savez writes; no pickle)."""
    arrays = raster_arrays(result)
    with (
        atomic_path(path) as tmp,
        zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, allowZip64=True, compresslevel=level) as zf,
    ):
        for name, a in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(a), allow_pickle=False)
    return Path(path)


def tile_transform(result: RasterResult):
    """The affine.Affine world_xy = A * (col, row) of a tile's raster (pixel corners)."""
    from affine import Affine

    t = result.tile
    c, s = math.cos(t.yaw), math.sin(t.yaw)
    hl, hw = t.length / 2, t.width / 2
    return Affine(c * t.cell, -s * t.cell, t.cx - c * hl + s * hw, s * t.cell, c * t.cell, t.cy - s * hl - c * hw)


def write_geotiff(result: RasterResult, path: str | Path, crs=None) -> Path:
    """Write the tile's surface + object bands as a GeoTIFF atomically; ``crs``: a pyproj CRS or None."""
    import rasterio
    from rasterio.crs import CRS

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
