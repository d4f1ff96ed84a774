"""Tiles placed along lines for many-tile rasterization: every ``--spacing`` m along GeoJSON LineStrings
(:func:`tiles_along_lines`) or along a snapseg dataset's camera trajectories (:func:`tiles_along_trajectory`).

Imports the dataset reader and the tile layout of the core (which bring torch): only the command line
imports this module, never the streaming path.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from snapseg.data.dataset import DatasetReader
from snapseg.importers.layout import stations_along
from snapseg.infra.errors import InputError

from .tiles_list import NamedTile, TileListConfig, make_tile, read_geojson


def tiles_along_lines(path: str | Path, spacing: float, defaults: TileListConfig = TileListConfig()) -> list[NamedTile]:
    """Tiles every ``spacing`` m of arc length along each GeoJSON LineString / MultiLineString, from 0 m
    at the first vertex, centred on the line with +x along the local direction of the segment they lie on.

    Ids are ``l<feature>-<part>-<k>`` (``<k>``: index along the part, 5 digits).
    """
    path = Path(path)
    if not (spacing > 0 and math.isfinite(spacing)):
        raise InputError("--spacing", f"must be a positive number of metres, got {spacing}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read line file: {e}") from None
    doc = read_geojson(path, text)
    tiles = []
    for i, feat in enumerate(doc["features"]):
        geom = feat.get("geometry") if isinstance(feat, dict) else None
        kind = geom.get("type") if isinstance(geom, dict) else None
        if kind not in ("LineString", "MultiLineString"):
            raise InputError(path, f"feature {i}: geometry must be a LineString or MultiLineString")
        parts = [geom.get("coordinates")] if kind == "LineString" else geom.get("coordinates")
        for j, part in enumerate(parts or []):
            try:
                xy = np.asarray(part, np.float64)[:, :2]
            except (TypeError, IndexError, ValueError):
                raise InputError(path, f"feature {i}: coordinates are not a list of [x, y]") from None
            if len(xy) < 2 or not np.isfinite(xy).all():
                raise InputError(path, f"feature {i}: a line needs at least 2 finite vertices")
            for k, (cx, cy, yaw) in enumerate(_stations(xy, spacing)):
                where = f"feature {i}"
                tiles.append(
                    make_tile(
                        path,
                        where,
                        f"l{i}-{j}-{k:05d}",
                        cx,
                        cy,
                        yaw,
                        defaults.length,
                        defaults.width,
                        defaults.cell,
                        defaults,
                    )
                )
    if not tiles:
        raise InputError(path, "no line to place tiles on")
    return tiles


def tiles_along_trajectory(
    dataset: str | Path, spacing: float, defaults: TileListConfig = TileListConfig()
) -> tuple[list[NamedTile], str | None]:
    """Tiles every ``spacing`` m along the camera trajectories of a snapseg dataset -> (tiles, CRS or None).

    A trajectory is one ``sequence``: the camera centres (translation of ``world_T_cam``) of its views in
    all segments, in order of ``time`` (then view id). Views taken at the same time (the cameras of a rig,
    or one view listed by two segments) are one position, the mean of their centres; a position equal to
    the one before (a stopped vehicle) is dropped. Tiles follow :func:`tiles_along_lines` on that polyline:
    from its first position, centred on it, yaw along the travel. Centres are in the points' frame: local
    dataset metres plus the dataset's georeferencing origin (its CRS is returned, for the CRS check).
    Ids are ``<sequence>-<k>`` (``<k>``: index along the sequence, 5 digits; characters other than letters,
    digits and ``._-`` in the sequence name become ``_``). A sequence with fewer than two distinct
    positions gives no tile.
    """
    if not (spacing > 0 and math.isfinite(spacing)):
        raise InputError("--spacing", f"must be a positive number of metres, got {spacing}")
    reader = DatasetReader(dataset, check_files=False)  # poses only: images need not be there
    path = Path(dataset)
    seqs: dict[str, list[tuple[float, str, float, float]]] = {}
    for seg in reader.segments():
        for v in seg.views:
            centre = np.asarray(v.world_T_cam, np.float64)[:3, 3]
            seqs.setdefault(v.sequence, []).append((v.time, v.id, float(centre[0]), float(centre[1])))
    georef = getattr(reader, "georef", None)
    origin = np.zeros(2) if georef is None else np.asarray(georef.origin[:2], np.float64)
    names: dict[str, str] = {}
    tiles = []
    for seq in sorted(seqs):
        name = re.sub(r"[^A-Za-z0-9_.\-]", "_", seq).lstrip(".") or "_"
        if name in names.values():  # two sequence names that differ only in replaced characters
            name = f"{name}_{len(names)}"
        names[seq] = name
        recs = sorted(seqs[seq])
        times = np.array([r[0] for r in recs], np.float64)
        xy = np.array([r[2:] for r in recs], np.float64)
        first = np.flatnonzero(np.concatenate([[True], times[1:] != times[:-1]]))
        xy = np.add.reduceat(xy, first, axis=0) / np.diff(np.append(first, len(xy)))[:, None]  # mean per time
        xy = xy[np.concatenate([[True], np.any(xy[1:] != xy[:-1], axis=1)])]
        for k, (cx, cy, yaw) in enumerate(_stations(xy, spacing) if len(xy) >= 2 else []):
            tiles.append(
                make_tile(
                    path,
                    f"sequence {seq!r}",
                    f"{name}-{k:05d}",
                    cx + origin[0],
                    cy + origin[1],
                    yaw,
                    defaults.length,
                    defaults.width,
                    defaults.cell,
                    defaults,
                )
            )
    if not tiles:
        raise InputError(path, "no camera trajectory to place tiles on (no sequence with two distinct positions)")
    return tiles, None if georef is None else georef.crs


def _stations(xy: np.ndarray, spacing: float) -> list[tuple[float, float, float]]:
    """(x, y, yaw) every ``spacing`` m along the polyline xy (V, 2), from its first vertex."""
    return [(float(x), float(y), float(a)) for x, y, a in stations_along(xy, spacing)]
