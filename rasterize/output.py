"""Outputs of the many-tile mode: the raster NPZ (fast deflate), a GeoTIFF per tile, the GeoJSON index.

NPZ: exactly the arrays of :meth:`rasterize.core.RasterResult.save` (docs/format.md) in a plain zip of
``<name>.npy`` members, as ``np.savez_compressed`` writes, but deflated with the run-length strategy
(``Z_RLE``: the counts are runs of zeros and small integers) by zlib-ng where it is installed (stdlib zlib
otherwise, same format). Per 80 x 320 tile that is ~0.4 ms of deflate and ~10 KB instead of numpy's ~6 ms
and ~15 KB; any zip/deflate reader (np.load, RasterResult.load) reads it.

GeoTIFF (rasterio, deflate): band 1 = surface (uint8, 255 = none, the nodata value), bands 2-6 = the
object classes (uint8 0/1, OBJECT_CLASSES order). Pixel (row i, col j) is raster cell [i, j] of the NPZ,
unflipped, and the affine transform maps pixel corner coordinates (col, row) to world xy, rotation
included: x = cx + cell (cos(yaw) col - sin(yaw) row) - cos(yaw) L/2 + sin(yaw) W/2, and likewise y.
For yaw 0 that is a south-up image (row 0 is the tile's -y edge); GIS tools honour the transform.
"""

from __future__ import annotations

import io
import math
import struct
from pathlib import Path

import numpy as np

from snapseg.atomic import atomic_path, write_json
from snapseg.classes import OBJECT_CLASSES, SURFACE_CLASSES

from .core import RasterResult
from .tiles_list import footprint

try:  # zlib-ng: the same deflate streams, ~4x faster than stdlib zlib on raster arrays
    from zlib_ng import zlib_ng as _zlib
except ImportError:  # pragma: no cover - zlib-ng is a dependency; stdlib zlib writes the same format
    import zlib as _zlib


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


def save_raster_npz(result: RasterResult, path: str | Path) -> Path:
    """Write the raster NPZ of ``result`` atomically (see the module doc; no pickle)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(npz_bytes(raster_arrays(result)))
    return Path(path)


_LOCAL = struct.Struct("<IHHHHHIIIHH")  # zip local file header (APPNOTE 4.3.7)
_CENTRAL = struct.Struct("<IHHHHHHIIIHHHHHII")  # central directory header (4.3.12)
_END = struct.Struct("<IHHHHIIH")  # end of central directory record (4.3.16)
_DOS_DATE = (1 << 5) | 1  # 1980-01-01 00:00: fixed, so equal rasters give equal files
# central entries are "made by" Unix (3 << 8) zip 2.0, so that the external attributes hold a file mode


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An NPZ (zip of ``<name>.npy`` members, deflated with ``Z_RLE``, those under 1 KB stored) of ``arrays``
    (none may be an object array). Written here rather than through ``zipfile``, whose members always use zlib's default
    strategy and its slower implementation; members stay under 4 GiB (tiles), so no zip64 is needed."""
    out, central = io.BytesIO(), []
    for name, a in arrays.items():
        a = np.asarray(a)
        a = a if a.flags.c_contiguous else a.copy(order="C")  # (np.ascontiguousarray would make 0-d arrays 1-d)
        if a.dtype.hasobject:
            raise TypeError(f"array {name!r} has dtype object; refusing to pickle")
        npy = io.BytesIO()  # the .npy header (format 1.0), then the array's bytes, uncopied
        np.lib.format.write_array_header_1_0(npy, np.lib.format.header_data_from_array_1_0(a))
        header, body = npy.getvalue(), memoryview(a.reshape(-1)).cast("B")
        size = len(header) + len(body)
        if size < 1024:  # stored: deflating a few bytes costs more (~40 us per stream) than it saves
            method, data = 0, header + body.tobytes()
        else:
            comp = _zlib.compressobj(1, _zlib.DEFLATED, -15, 8, _zlib.Z_RLE)
            method, data = 8, comp.compress(header) + comp.compress(body) + comp.flush()
        crc, fname = _zlib.crc32(body, _zlib.crc32(header)), f"{name}.npy".encode()
        if max(size, len(data), out.tell()) >= 0xFFFFFFFF:
            raise ValueError(f"array {name!r} is too large for a tile NPZ (zip64 needed)")
        head = (20, 0, method, 0, _DOS_DATE, crc, len(data), size, len(fname))
        central.append(_CENTRAL.pack(0x02014B50, 0x0314, *head, 0, 0, 0, 0, 0o100644 << 16, out.tell()) + fname)
        out.write(_LOCAL.pack(0x04034B50, *head, 0) + fname)
        out.write(data)
    start = out.tell()
    for entry in central:
        out.write(entry)
    out.write(_END.pack(0x06054B50, 0, 0, len(central), len(central), out.tell() - start, start, 0))
    return out.getvalue()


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
