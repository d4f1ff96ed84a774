"""Reading georeferenced rasters for `snapseg import orthophoto` (:mod:`snapseg.importers.orthophoto`): ESRI
world files, the source raster (rasterio, read by window), its CRS (pyproj), and north-up crops in the
dataset's CRS, cut on the source's own pixel grid or resampled by ``rasterio.warp.reproject``.

rasterio and pyproj (0.5 s) are imported at the top: the orthophoto importer imports this module only when
it runs, so `snapseg import --help` stays fast.
"""

from __future__ import annotations

import contextlib
import logging
import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
from affine import Affine
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError
from rasterio.crs import CRS as RioCRS
from rasterio.enums import ColorInterp
from rasterio.errors import NotGeoreferencedWarning, RasterioError
from rasterio.warp import Resampling, reproject
from rasterio.windows import Window

from snapseg.infra.errors import InputError

KINDS = ("geotiff", "worldfile")
MAX_PIXELS = 200_000_000  # one crop; larger ones are refused rather than exhausting memory


def world_file_of(image: Path) -> Path | None:
    """The world file beside ``image`` (``x.jgw``, ``x.jpgw``, ``x.wld``, ...), or None."""
    ext = image.suffix.lower().lstrip(".")
    short = {"jpg": "jgw", "jpeg": "jgw", "png": "pgw", "tif": "tfw", "tiff": "tfw"}.get(ext)
    for suffix in ([short] if short else []) + [f"{ext}w", "wld"]:
        for cand in (image.with_suffix(f".{suffix}"), image.with_suffix(f".{suffix.upper()}")):
            if cand.is_file():
                return cand
    return None


def read_world_file(path: Path):
    """An ESRI world file -> the rasterio Affine mapping pixel-corner (col, row) to CRS (x, y)."""

    try:
        vals = [float(v) for v in path.read_text().split()]
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise InputError(path, f"not a readable world file (six numbers A D B E C F): {e}") from None
    if len(vals) != 6 or not all(math.isfinite(v) for v in vals):
        raise InputError(path, f"a world file holds six finite numbers A D B E C F, got {len(vals)}")
    a, d, b, e, c, f = vals
    if abs(a * e - b * d) < 1e-18:
        raise InputError(path, "degenerate world file: its pixel axes are parallel")
    return Affine(a, b, c - a / 2 - b / 2, d, e, f - d / 2 - e / 2)


# --------------------------------------------------------------------------------------------
# the source raster
# --------------------------------------------------------------------------------------------
@dataclass
class _Source:
    """An open raster: ``transform`` maps pixel-corner (col, row) to source CRS (x, y); ``crs`` is a pyproj
    CRS or None."""

    path: Path
    ds: object  # rasterio DatasetReader
    transform: object  # affine.Affine
    crs: object | None
    lut: np.ndarray | None  # (256, 3) palette, or None

    @property
    def size(self) -> tuple[int, int]:
        return self.ds.width, self.ds.height

    def read_rgb(self, c0: int, r0: int, c1: int, r1: int) -> np.ndarray:
        """Pixels [r0, r1) x [c0, c1) as (3, r1 - r0, c1 - c0) uint8 RGB."""

        bands = (1, 2, 3) if self.ds.count >= 3 else (1,)
        with _gdal_errors(self.path):
            a = self.ds.read(bands, window=Window(c0, r0, c1 - c0, r1 - r0))
        if self.lut is not None:
            return np.ascontiguousarray(self.lut[a[0]].transpose(2, 0, 1))
        return np.repeat(a, 3, 0) if len(bands) == 1 else a


@contextlib.contextmanager
def _gdal_errors(path: Path) -> Iterator[None]:
    """GDAL/rasterio failures (and its log warnings) -> one InputError line naming ``path``."""

    log = logging.getLogger("rasterio")
    level = log.level
    log.setLevel(logging.CRITICAL)  # GDAL's own warnings of a damaged file would go to stderr
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            yield
    except InputError:
        raise
    except (RasterioError, OSError, ValueError, RuntimeError) as e:
        cause = e.__cause__ or e.__context__  # rasterio's "Read failed" hides GDAL's own message there
        lines = [(str(x).strip().splitlines() or [type(x).__name__])[0] for x in (e, cause) if x is not None]
        text = ": ".join(ln.replace(" See previous exception for details.", "").rstrip(".") for ln in lines)
        raise InputError(path, f"not a readable raster ({text})") from None
    finally:
        log.setLevel(level)


def _parse_any_crs(text: str, where: Path):

    try:
        return CRS.from_user_input(text)
    except (CRSError, TypeError) as e:
        raise InputError(where, f"CRS {text[:40]!r}: not a CRS pyproj understands ({str(e).splitlines()[0]})") from None


@contextlib.contextmanager
def open_source(spec: dict) -> Iterator[_Source]:

    path = Path(spec["file"])
    if not path.is_file():
        raise InputError(path, "orthophoto file does not exist")
    with _gdal_errors(path):
        ds = rasterio.open(path)
    try:
        with _gdal_errors(path):
            dtypes, interp = set(ds.dtypes), ds.colorinterp
            lut = None
            if interp and interp[0] == ColorInterp.palette:
                cmap = ds.colormap(1)
                lut = np.zeros((256, 3), np.uint8)
                for i, rgba in cmap.items():
                    if 0 <= i < 256:
                        lut[i] = rgba[:3]
            file_crs = CRS.from_wkt(ds.crs.to_wkt()) if ds.crs else None
        if dtypes != {"uint8"}:
            raise InputError(
                path,
                f"only 8-bit orthophotos are supported, this one has {sorted(dtypes)} bands "
                f"(convert with gdal_translate -ot Byte -scale)",
            )
        world = world_file_of(path)
        if spec["kind"] == "worldfile" or (ds.transform == Affine.identity() and world is not None):
            if world is None:
                raise InputError(path, "no world file beside it (looked for .wld, .jgw/.pgw/.tfw, .jpgw/.pngw)")
            transform = read_world_file(world)
            prj = path.with_suffix(".prj")
            file_crs = _parse_any_crs(prj.read_text(), prj) if prj.is_file() else None
        elif ds.transform == Affine.identity():
            raise InputError(path, "has no geotransform (not georeferenced) and no world file beside it")
        else:
            transform = ds.transform
        crs = _parse_any_crs(spec["crs"], path) if spec.get("crs") else file_crs
        yield _Source(path, ds, transform, crs, lut)
    finally:
        ds.close()


# --------------------------------------------------------------------------------------------
# placing it
# --------------------------------------------------------------------------------------------
def check_spec(spec: dict) -> None:
    where = spec.get("file") or "orthophoto"
    for key, typ in (("file", str), ("kind", str), ("id", str)):
        if not isinstance(spec.get(key), typ):
            raise InputError(where, f"orthophoto spec: {key!r} must be a string")
    if spec["kind"] not in KINDS:
        raise InputError(where, f"orthophoto spec: kind must be one of {KINDS}, got {spec['kind']!r}")
    if spec["id"] in ("", ".", "..") or "/" in spec["id"] or "\\" in spec["id"]:
        raise InputError(where, f"orthophoto id {spec['id']!r} must be a plain file name")
    margin = spec.get("margin", 8.0)
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0 <= margin < math.inf:
        raise InputError(where, f"orthophoto margin must be a number >= 0, got {margin!r}")
    t = spec.get("time")
    if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t)):
        raise InputError(where, f"orthophoto time must be a finite number, got {t!r}")
    if spec.get("crs") is not None and not isinstance(spec["crs"], str):
        raise InputError(where, "orthophoto crs must be a string (EPSG:<code> or WKT)")


def tile_samples(tile, n: int = 9) -> np.ndarray:
    """(n*n, 2) local world xy on a grid over the tile's rectangle, edges included."""
    s = np.linspace(-0.5, 0.5, n)
    gx, gy = np.meshgrid(s * tile.length, s * tile.width)
    return tile.tile_to_world(np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float64))


def tile_corners(tile) -> np.ndarray:
    c = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * [tile.length / 2, tile.width / 2]
    return tile.tile_to_world(c)


class PixelMapper:
    """Dataset CRS coordinates <-> source pixel-corner coordinates (col, row), vectorized."""

    def __init__(self, src: _Source, dst_crs):

        self.src = src
        self.inv = ~src.transform
        same = dst_crs is None or src.crs is None or src.crs.equals(dst_crs, ignore_axis_order=True)
        self.to_src = None if same else Transformer.from_crs(dst_crs, src.crs, always_xy=True)
        self.to_dst = None if same else Transformer.from_crs(src.crs, dst_crs, always_xy=True)
        self.same = same

    def pixels(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) dataset-CRS xy -> (N, 2) source (col, row), NaN where the transform fails."""
        x, y = xy[:, 0], xy[:, 1]
        if self.to_src is not None:
            x, y = self.to_src.transform(x, y, errcheck=False)
        a = self.inv
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        return np.stack([a.a * x + a.b * y + a.c, a.d * x + a.e * y + a.f], -1)

    def inside(self, xy: np.ndarray) -> np.ndarray:
        cr = self.pixels(xy)
        w, h = self.src.size
        return np.isfinite(cr).all(1) & (cr[:, 0] >= 0) & (cr[:, 0] <= w) & (cr[:, 1] >= 0) & (cr[:, 1] <= h)

    def gsd_at(self, xy: np.ndarray) -> float:
        """Square GSD (dataset units) with the source pixel's area at dataset-CRS point ``xy`` (2,)."""
        col, row = self.pixels(xy[None])[0]
        t = self.src.transform
        cr = np.array([[col, row], [col + 1, row], [col, row + 1]], np.float64)
        pts = np.stack([t.a * cr[:, 0] + t.b * cr[:, 1] + t.c, t.d * cr[:, 0] + t.e * cr[:, 1] + t.f], -1)
        if self.to_dst is not None:
            px, py = self.to_dst.transform(pts[:, 0], pts[:, 1], errcheck=False)
            pts = np.stack([px, py], -1)
        e1, e2 = pts[1] - pts[0], pts[2] - pts[0]
        gsd = math.sqrt(abs(e1[0] * e2[1] - e1[1] * e2[0]))
        if not math.isfinite(gsd) or gsd <= 0:
            raise InputError(self.src.path, "cannot transform its pixels into the dataset's CRS here")
        return gsd


def _north_up(t) -> bool:
    return t.b == 0 and t.d == 0 and t.a > 0 and t.e < 0


def _square_enough(t, n: int) -> bool:
    """n pixels of width t.a drift less than 0.05 pixel from n rows of height -t.e (RGB.byte.tif's pixels
    are 300.038 x 300.042 m)."""
    return abs(t.a + t.e) * n < 0.05 * t.a


def crop(m: PixelMapper, box: tuple[float, float, float, float], dst_crs) -> tuple[np.ndarray, float, float, float]:
    """The crop of dataset-CRS box (xmin, ymin, xmax, ymax): (3, H, W) uint8, x0, y0 (top-left corner), gsd."""
    src, t = m.src, m.src.transform
    w_src, h_src = src.size
    xmin, ymin, xmax, ymax = box
    if m.same and _north_up(t):
        g, gy = t.a, -t.e
        c0, c1 = math.floor((xmin - t.c) / g + 1e-9), math.ceil((xmax - t.c) / g - 1e-9)
        r0, r1 = math.floor((t.f - ymax) / gy + 1e-9), math.ceil((t.f - ymin) / gy - 1e-9)
    if m.same and _north_up(t) and _square_enough(t, max(c1 - c0, r1 - r0)):  # its own grid: no resampling
        check_size(src.path, c1 - c0, r1 - r0)
        out = np.zeros((3, r1 - r0, c1 - c0), np.uint8)
        ic0, ic1, ir0, ir1 = max(c0, 0), min(c1, w_src), max(r0, 0), min(r1, h_src)
        if ic0 < ic1 and ir0 < ir1:
            out[:, ir0 - r0 : ir1 - r0, ic0 - c0 : ic1 - c0] = src.read_rgb(ic0, ir0, ic1, ir1)
        return out, t.c + c0 * g, t.f - r0 * gy, g

    g = m.gsd_at(np.array([(xmin + xmax) / 2, (ymin + ymax) / 2]))
    w, h = max(1, math.ceil((xmax - xmin) / g)), max(1, math.ceil((ymax - ymin) / g))
    check_size(src.path, w, h)
    out = np.zeros((3, h, w), np.uint8)
    dst_t = Affine(g, 0, xmin, 0, -g, ymax)
    # the source window under the crop: map a grid over the crop to source pixels
    u, v = np.meshgrid(np.linspace(0, w, 33), np.linspace(0, h, 33))
    cr = m.pixels(np.stack([xmin + u.ravel() * g, ymax - v.ravel() * g], -1))
    cr = cr[np.isfinite(cr).all(1)]
    if not len(cr):
        return out, xmin, ymax, g
    c0, r0 = (max(0, math.floor(lo) - 2) for lo in cr.min(0))
    c1, r1 = min(w_src, math.ceil(cr[:, 0].max()) + 2), min(h_src, math.ceil(cr[:, 1].max()) + 2)
    if c0 >= c1 or r0 >= r1:
        return out, xmin, ymax, g
    arr = src.read_rgb(c0, r0, c1, r1)
    # no CRS on either side: the same placeholder CRS on both, so the warp is the geotransforms alone
    placeholder = RioCRS.from_epsg(3857)
    s_crs = RioCRS.from_wkt(src.crs.to_wkt()) if src.crs is not None and not m.same else placeholder
    d_crs = RioCRS.from_wkt(dst_crs.to_wkt()) if dst_crs is not None and not m.same else placeholder
    nodata = src.ds.nodata if src.lut is None else None
    with _gdal_errors(src.path):
        reproject(
            arr,
            out,
            src_transform=_shifted(t, c0, r0),
            src_crs=s_crs,
            src_nodata=nodata,
            dst_transform=dst_t,
            dst_crs=d_crs,
            dst_nodata=0,
            resampling=Resampling.bilinear,
        )
    return out, xmin, ymax, g


def _shifted(t, c0: int, r0: int):
    """The geotransform of the window whose top-left pixel is (c0, r0) of ``t``'s raster."""

    return Affine(t.a, t.b, t.c + t.a * c0 + t.b * r0, t.d, t.e, t.f + t.d * c0 + t.e * r0)


def check_size(path: Path, w: int, h: int) -> None:
    if w * h > MAX_PIXELS:
        raise InputError(
            path,
            f"a segment's crop would be {w} x {h} pixels (more than {MAX_PIXELS:,}); "
            f"use smaller segments or a coarser orthophoto",
        )
