"""Labelled point sources -> one cloud of snapseg class ids in the world frame.

Each file keeps its own class map (a dataset records one per point file), so labels are mapped to
snapseg ids per file before the clouds are concatenated.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snapseg.data.classes import ClassMap
from snapseg.data.kitti_calib import scan_index, transform_points
from snapseg.data.pointio import read_points
from snapseg.infra.errors import InputError

from .core import count_nonfinite


@dataclass
class PointSource:
    """One labelled point file and how to read it."""

    path: Path
    class_map: ClassMap
    fmt: str = "auto"
    label_attribute: str = "labels"
    origin: tuple[float, float, float] | None = None  # subtracted from the file's coordinates (CRS -> local)


@dataclass
class WorldPoints:
    """xyz (N, 3) float64 world coordinates and ids (N,) int16 snapseg class ids (-1 = ignored)."""

    xyz: np.ndarray
    ids: np.ndarray
    files: list[tuple[str, int]]  # (file, number of points) in the order of the rows

    def nonfinite_by_file(self) -> dict[str, int]:
        """file -> number of its points with a non-finite coordinate (only files that have some)."""
        out, start = {}, 0
        for name, n in self.files:
            bad = count_nonfinite(self.xyz[start : start + n])
            if bad:
                out[name] = bad
            start += n
        return out


def load_sources(sources: list[PointSource], world_T_scans: np.ndarray | None = None) -> WorldPoints:
    """Read, map and (with ``world_T_scans`` (S, 4, 4), indexed by each file's scan number) transform
    every source into the world frame, then concatenate."""
    xyz_parts, id_parts, files = [], [], []
    for src in sources:
        xyz, labels = read_points(src.path, src.fmt, src.label_attribute)
        if world_T_scans is not None:
            i = scan_index(src.path)
            if i >= len(world_T_scans):
                raise InputError(src.path, f"scan {i} has no pose (the poses file has {len(world_T_scans)} lines)")
            xyz = transform_points(world_T_scans[i], xyz)
        if src.origin is not None:
            xyz = xyz - np.asarray(src.origin, np.float64)
        try:
            ids = src.class_map.apply(labels)
        except TypeError as e:
            raise InputError(src.path, str(e)) from None
        files.append((str(src.path), len(xyz)))
        xyz_parts.append(xyz)
        id_parts.append(ids)
    if len(xyz_parts) == 1:
        return WorldPoints(xyz_parts[0], id_parts[0], files)
    return WorldPoints(np.concatenate(xyz_parts), np.concatenate(id_parts), files)
