"""The SfM+SIFT localization baseline (`snapseg localize --solver sfm-sift`, pycolmap): COLMAP settings and
cameras (colmap), the triangulated map of a tile (map), query localization and its evaluation loop (baseline)."""
