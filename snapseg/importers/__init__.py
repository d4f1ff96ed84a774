"""Importers: COLMAP, OpenSfM and KITTI captures and orthophotos into a snapseg dataset folder.

Each capture importer module exposes ``add_arguments(parser)`` and ``read(args, root) -> Capture``: it
places the capture's images and point files under ``root`` (dataset-relative paths) and returns the
:class:`snapseg.data.capture.Capture`; :mod:`snapseg.importers.cli` then lays it out, validates it and prints a
summary. World coordinates of the returned capture are local metres around ``capture.georef.origin``.
"""
