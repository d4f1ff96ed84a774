"""Readers for labelled point files: PLY / PCD / NPZ (open3d), LAS / LAZ (laspy), SemanticKITTI ``.bin`` +
``.label``. They live in :mod:`snapseg.data.pointio` (``snapseg import points`` reads the same files); this
module names them for the rasterizer.

Every reader returns ``(xyz, labels)``: xyz (N, 3) float64 in the file's own frame, labels (N,) integer
source ids (to be mapped by a :class:`snapseg.data.classes.ClassMap`). Bad files raise InputError naming the file.
"""

from __future__ import annotations

from snapseg.data.pointio import (
    FORMATS,
    detect_format,
    read_las,
    read_points,
    read_semantickitti,
    semantickitti_label_path,
)

__all__ = ["FORMATS", "detect_format", "read_las", "read_points", "read_semantickitti", "semantickitti_label_path"]
