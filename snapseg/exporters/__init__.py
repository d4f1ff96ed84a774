"""Exporters: a dataset written in the formats other tools read (and the importers read back): `snapseg export`
(export, cli), its COLMAP model and images (colmap), LAS/LAZ point files (points) and a GeoTIFF orthophoto (ortho).
They read the dataset format and import neither the importers nor the synthetic city."""
