"""Georeferencing of a dataset: a CRS and a float64 local origin.

World coordinates in records and tensors are **local metres**: ``local = crs_coords - origin``. The CRS
must be projected (metres, x east, y north); a geographic CRS (degrees) is refused, since a tile's metric
grid cannot live in it. At a UTM northing of 5,000,000 m float32 steps are 0.5 m, so recentring keeps
tensors exact to far below a cell; the origin itself is kept as float64.

``dataset.json`` carries it as ``"crs": "EPSG:32633"`` (or WKT) and ``"origin": [e0, n0, u0]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from snapseg.infra.errors import InputError


@dataclass(frozen=True)
class Georef:
    """``crs``: "EPSG:<code>" or WKT (None: an unreferenced local frame); ``origin``: (e0, n0, u0) float64
    metres in the CRS of the local frame's (0, 0, 0)."""

    crs: str | None = None
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def to_dict(self) -> dict:
        return {"crs": self.crs, "origin": [float(v) for v in self.origin]}

    def to_local(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 2|3) CRS coordinates (float64) -> local metres (float64)."""
        xyz = np.asarray(xyz, np.float64)
        return xyz - np.asarray(self.origin[: xyz.shape[-1]], np.float64)

    def to_crs(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 2|3) local metres -> CRS coordinates (float64)."""
        xyz = np.asarray(xyz, np.float64)
        return xyz + np.asarray(self.origin[: xyz.shape[-1]], np.float64)

    def pyproj_crs(self):
        """The pyproj CRS (None when unreferenced)."""
        return None if self.crs is None else parse_crs(self.crs, "crs")


def parse_crs(text: Any, where: str | object):
    """A projected pyproj CRS from "EPSG:<code>", an integer code or WKT; InputError naming ``where``."""
    from pyproj import CRS  # lazy: pyproj (0.5 s); most commands' --help reach this module
    from pyproj.exceptions import CRSError

    try:
        crs = CRS.from_user_input(text)
    except (CRSError, TypeError) as e:
        raise InputError(where, f"not a CRS pyproj understands: {str(e).splitlines()[0]}") from None
    if not crs.is_projected:
        raise InputError(
            where,
            f"CRS {crs.name!r} is not projected (its units are not metres); "
            f"reproject to a projected CRS such as UTM first",
        )
    unit = crs.axis_info[0].unit_name if crs.axis_info else "metre"
    if unit not in ("metre", "meter", "m"):
        raise InputError(where, f"CRS {crs.name!r} has {unit} units; snapseg needs a metric CRS")
    return crs


def crs_string(crs) -> str:
    """The shortest faithful text for a pyproj CRS: "EPSG:<code>" when it has one, else WKT2."""
    auth = crs.to_authority(min_confidence=90)
    return f"{auth[0]}:{auth[1]}" if auth else crs.to_wkt()


def same_crs(a, b) -> bool:
    return a.equals(b, ignore_axis_order=True)


def parse_georef(meta: dict, where: object) -> Georef:
    """Read ``crs``/``origin`` of a dataset.json object (both optional; InputError on a bad value)."""
    crs = meta.get("crs")
    origin = meta.get("origin")
    if crs is not None:
        if not isinstance(crs, str):
            raise InputError(where, 'dataset.crs: expected a string ("EPSG:<code>" or WKT)')
        parse_crs(crs, where)
    if origin is None:
        return Georef(crs)
    if (
        not isinstance(origin, list)
        or len(origin) not in (2, 3)
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in origin)
    ):
        raise InputError(where, "dataset.origin: expected [e0, n0] or [e0, n0, u0], finite numbers")
    o = [float(v) for v in origin] + [0.0] * (3 - len(origin))
    return Georef(crs, (o[0], o[1], o[2]))
