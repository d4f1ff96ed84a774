"""Neural maps as pictures: a 3-component PCA of the features of valid cells, stretched to RGB."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def pca_rgb(
    maps: Sequence[tuple[np.ndarray, np.ndarray]], percentiles: tuple[float, float] = (1, 99), seed: int = 0
) -> list[np.ndarray]:
    """Neural maps [(features (C, R, W), valid (R, W))] -> RGB images (R, W, 3) float in [0, 1], from one PCA
    fitted jointly on all their valid cells (so that the maps share colours), each component stretched from
    its ``percentiles`` over those cells to [0, 1]; invalid cells are black (all black with < 3 valid cells)."""
    from sklearn.decomposition import PCA  # lazy: scikit-learn (2-4 s); `snapseg map --help` reaches this module

    cells = [np.asarray(f, np.float32).reshape(f.shape[0], -1).T[np.asarray(v, bool).reshape(-1)] for f, v in maps]
    stacked = np.concatenate(cells) if cells else np.zeros((0, 1), np.float32)
    if len(stacked) < 3:
        return [np.zeros(np.shape(v) + (3,)) for _, v in maps]
    pca = PCA(n_components=min(3, stacked.shape[1]), random_state=seed).fit(stacked)
    proj = pca.transform(stacked)
    lo, hi = np.percentile(proj, percentiles[0], axis=0), np.percentile(proj, percentiles[1], axis=0)
    out = []
    for (_f, v), c in zip(maps, cells):
        img = np.zeros(np.shape(v) + (3,))
        p = np.clip((pca.transform(c) - lo) / np.maximum(hi - lo, 1e-12), 0, 1)
        img.reshape(-1, 3)[np.asarray(v, bool).reshape(-1), : p.shape[1]] = p
        out.append(img)
    return out
