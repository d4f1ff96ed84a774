"""Tile lists for many-tile rasterization: a CSV or GeoJSON rectangles (tiles placed along lines or camera
trajectories: :mod:`rasterize.stream.tiles_along`).

CSV: header ``id,cx,cy,yaw`` plus optional ``length,width,cell`` columns (world metres, yaw in radians
CCW from world +x, as ``--tile``); a missing optional value takes the CLI default. GeoJSON: a
FeatureCollection of Polygon features, each a rectangle with an ``id`` property (and optional ``cell``);
centre = mean of the four corners, +x of the tile along the long side, first vertex to its neighbour.
Ids name the output files ``<id>.npz``: letters, digits, ``._-``, not starting with a dot, unique.
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from snapseg.geo.tiles import Tile
from snapseg.infra.atomic import write_text
from snapseg.infra.errors import InputError

_ID = re.compile(r"^[A-Za-z0-9_\-][A-Za-z0-9_.\-]*$")
CSV_REQUIRED = ("id", "cx", "cy", "yaw")
CSV_OPTIONAL = ("length", "width", "cell")
_RECT_TOL = 1e-6  # relative tolerance of the rectangle test and of snapping extents to whole cells


@dataclass(frozen=True)
class TileListConfig:
    """What a tile list does not say: extents (m), cell (m) and the world z-range of every tile."""

    length: float = 64.0  # tile length L along its own +x (m), where the list gives none
    width: float = 16.0  # tile width W along its own +y (m), where the list gives none
    cell: float = 0.2  # cell size (m), where the list gives none
    z_min: float | None = None  # keep points with world z >= z_min (None: unbounded)
    z_max: float | None = None  # keep points with world z <= z_max (None: unbounded)


@dataclass(frozen=True)
class NamedTile:
    """A tile of a list and its id (the output file stem)."""

    id: str
    tile: Tile


def read_tiles(path: str | Path, defaults: TileListConfig = TileListConfig()) -> tuple[list[NamedTile], str | None]:
    """Read a ``.csv`` or ``.geojson``/``.json`` tile list -> (tiles, CRS text of a GeoJSON ``crs`` member or None).

    Every problem is an InputError naming the file and the row (CSV line number) or feature index.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "tile list does not exist")
    suffix = path.suffix.lower()
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read tile list: {e}") from None
    if suffix == ".csv":
        tiles, crs = _read_csv(path, text, defaults), None
    elif suffix in (".geojson", ".json"):
        tiles, crs = _read_geojson(path, text, defaults)
    else:
        raise InputError(path, "tile list must be a .csv or .geojson file")
    if not tiles:
        raise InputError(path, "tile list has no tiles")
    seen: dict[str, str] = {}
    for where, t in tiles:
        if t.id in seen:
            raise InputError(path, f"{where}: duplicate tile id {t.id!r} (first at {seen[t.id]})")
        seen[t.id] = where
    return [t for _, t in tiles], crs


def make_tile(
    path: Path,
    where: str,
    tid: Any,
    cx: float,
    cy: float,
    yaw: float,
    length: float,
    width: float,
    cell: float,
    defaults: TileListConfig,
) -> NamedTile:
    tid = str(tid).strip()
    if not _ID.match(tid):
        raise InputError(path, f"{where}: tile id {tid!r} is not a file name (letters, digits, '._-', no leading dot)")
    try:
        tile = Tile(cx, cy, yaw, length, width, cell, defaults.z_min, defaults.z_max)
    except ValueError as e:
        raise InputError(path, f"{where}: {e}") from None
    return NamedTile(tid, tile)


def _read_csv(path: Path, text: str, defaults: TileListConfig) -> list[tuple[str, NamedTile]]:
    rows = csv.reader(text.splitlines())
    header = [h.strip() for h in next(rows, [])]
    missing = [c for c in CSV_REQUIRED if c not in header]
    if missing:
        raise InputError(
            path,
            f"line 1: header lacks columns {missing}; expected {','.join(CSV_REQUIRED)}[,{','.join(CSV_OPTIONAL)}]",
        )
    unknown = [c for c in header if c not in CSV_REQUIRED + CSV_OPTIONAL]
    if unknown or len(set(header)) != len(header):
        raise InputError(path, f"line 1: unknown or repeated columns {unknown or header}")
    out = []
    for line, row in enumerate(rows, start=2):
        if not any(v.strip() for v in row):
            continue
        where = f"line {line}"
        if len(row) != len(header):
            raise InputError(path, f"{where}: {len(row)} values for {len(header)} columns")
        rec = dict(zip(header, (v.strip() for v in row)))
        vals = {}
        for name in CSV_REQUIRED[1:] + CSV_OPTIONAL:
            if rec.get(name, "") == "":
                if name in CSV_REQUIRED:
                    raise InputError(path, f"{where}: {name} is empty")
                vals[name] = getattr(defaults, name)
                continue
            try:
                vals[name] = float(rec[name])
            except ValueError:
                raise InputError(path, f"{where}: {name} {rec[name]!r} is not a number") from None
            if not math.isfinite(vals[name]):
                raise InputError(path, f"{where}: {name} is not finite")
        out.append(
            (
                where,
                make_tile(
                    path,
                    where,
                    rec["id"],
                    vals["cx"],
                    vals["cy"],
                    vals["yaw"],
                    vals["length"],
                    vals["width"],
                    vals["cell"],
                    defaults,
                ),
            )
        )
    return out


def _read_geojson(path: Path, text: str, defaults: TileListConfig) -> tuple[list[tuple[str, NamedTile]], str | None]:
    doc = read_geojson(path, text)
    out = []
    for i, feat in enumerate(doc.get("features", [])):
        where = f"feature {i}"
        geom = feat.get("geometry") if isinstance(feat, dict) else None
        props = (feat.get("properties") or {}) if isinstance(feat, dict) else {}
        if not isinstance(geom, dict) or geom.get("type") != "Polygon":
            raise InputError(path, f"{where}: geometry must be a Polygon")
        if not isinstance(props, dict) or props.get("id") in (None, ""):
            raise InputError(path, f"{where}: lacks an 'id' property")
        cell = props.get("cell", defaults.cell)
        if isinstance(cell, bool) or not isinstance(cell, (int, float)):
            raise InputError(path, f"{where}: cell {cell!r} is not a number")
        cx, cy, yaw, length, width = _rectangle(path, where, geom.get("coordinates"), float(cell))
        out.append((where, make_tile(path, where, props["id"], cx, cy, yaw, length, width, float(cell), defaults)))
    return out, _crs_name(path, doc)


_GEOMETRIES = ("Point", "MultiPoint", "LineString", "MultiLineString", "Polygon", "MultiPolygon", "GeometryCollection")


def read_geojson(path: Path, text: str) -> dict:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(path, f"not valid JSON: {e.msg} at line {e.lineno}") from None
    if not isinstance(doc, dict):
        raise InputError(path, "GeoJSON must be an object")
    if doc.get("type") in _GEOMETRIES:  # a bare geometry (valid GeoJSON, RFC 7946 section 3.1) is one Feature
        doc = {"type": "Feature", "geometry": doc, "properties": {}, "crs": doc.get("crs")}
    if doc.get("type") == "Feature":
        doc = {"type": "FeatureCollection", "features": [doc], "crs": doc.get("crs")}
    elif doc.get("type") != "FeatureCollection" or not isinstance(doc.get("features"), list):
        raise InputError(path, "GeoJSON must be a FeatureCollection, a Feature or a geometry")
    return doc


def _crs_name(path: Path, doc: dict) -> str | None:
    crs = doc.get("crs")
    if crs is None:
        return None
    try:
        return str(crs["properties"]["name"])
    except (KeyError, TypeError):
        raise InputError(path, '\'crs\' member must be {"type": "name", "properties": {"name": ...}}') from None


def _rectangle(path: Path, where: str, coords: Any, cell: float) -> tuple[float, float, float, float, float]:
    """A GeoJSON Polygon's coordinates -> (cx, cy, yaw, length, width) of the rectangle, or InputError."""
    try:
        ring = np.asarray(coords[0], np.float64)[:, :2]
        if len(coords) != 1:
            raise InputError(path, f"{where}: polygon has holes; a tile is a plain rectangle")
    except (TypeError, IndexError, ValueError):
        raise InputError(path, f"{where}: polygon coordinates are not a list of [x, y] rings") from None
    if len(ring) == 5 and np.array_equal(ring[0], ring[-1]):
        ring = ring[:4]
    if len(ring) != 4 or not np.isfinite(ring).all():
        raise InputError(path, f"{where}: not a rectangle (a tile needs 4 finite corners, got {len(ring)})")
    e = np.roll(ring, -1, axis=0) - ring  # edges 0->1, 1->2, 2->3, 3->0
    side = np.hypot(e[:, 0], e[:, 1])
    scale = max(side.max(), 1e-12)
    right = abs(np.dot(e[0], e[1])) <= _RECT_TOL * scale**2 and abs(np.dot(e[1], e[2])) <= _RECT_TOL * scale**2
    if (
        not right
        or abs(side[0] - side[2]) > _RECT_TOL * scale
        or abs(side[1] - side[3]) > _RECT_TOL * scale
        or side.min() == 0
    ):
        raise InputError(path, f"{where}: polygon is not a rectangle")
    long_edge = e[0] if side[0] >= side[1] else e[1]
    length, width = max(side[0], side[1]), min(side[0], side[1])
    yaw = math.atan2(long_edge[1], long_edge[0])
    cx, cy = ring.mean(axis=0)
    return float(cx), float(cy), yaw, _snap(length, cell), _snap(width, cell)


def _snap(extent: float, cell: float) -> float:
    """An extent measured from corner coordinates, snapped to whole cells where it is one up to rounding."""
    n = round(extent / cell)
    return n * cell if n and abs(extent / cell - n) <= _RECT_TOL * max(1.0, n) else extent


def write_tiles_csv(path: str | Path, tiles: list[NamedTile]) -> None:
    """Write a tile list CSV (all columns; floats with repr precision, so it reads back exactly)."""
    lines = [",".join(CSV_REQUIRED + CSV_OPTIONAL)]
    for t in tiles:
        g = t.tile
        lines.append(",".join([t.id, *(repr(float(v)) for v in (g.cx, g.cy, g.yaw, g.length, g.width, g.cell))]))
    write_text(path, "\n".join(lines) + "\n")


def footprint(tile: Tile) -> np.ndarray:
    """World xy (5, 2) of the tile's corners, counter-clockwise from the (-L/2, -W/2) corner, closed."""
    hl, hw = tile.length / 2, tile.width / 2
    corners = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]], np.float64)
    return tile.tile_to_world(corners)
