"""Summaries of localization records: per summary key (solver, modality, mapper, sequence), recall and AUC with
their slices, map storage per tile, and the chance-level reference."""

from __future__ import annotations

import math

import numpy as np

from .evaluate import BASELINES
from .metrics import slices, summarize
from .records import QueryRecord, chance_errors


def group_records(records: list[QueryRecord]) -> dict[str, list[QueryRecord]]:
    by_name: dict[str, list[QueryRecord]] = {}
    for r in records:
        by_name.setdefault(r.name, []).append(r)
    return by_name


def mb_per_tile(records: list[QueryRecord], storage: dict[tuple[str, str, str], int]) -> float | None:
    """Mean map storage in MB (1e6 bytes) over the distinct tiles of ``records``; ``storage`` is keyed by
    (segment, tile, modality variant) for neural maps (localize.sfm.baseline.neural_map_bytes: fp16 matching
    map + 1-bit validity; the random-init control's maps have the same size) and by (segment, tile, solver)
    for a baseline (SfmMap.storage_bytes). None when no map of them was recorded."""
    keys = {(r.segment, r.tile, r.solver if r.solver in BASELINES else r.modality) for r in records}
    sizes = [storage[k] for k in keys if k in storage]
    return round(float(np.mean(sizes)) / 1e6, 6) if sizes else None


def variant_summary(records: list[QueryRecord]) -> dict:
    a = lambda k: np.array([getattr(r, k) for r in records], np.float64)  # noqa: E731
    out = summarize(a("err_m"), a("err_deg"), a("closest_view_m"), a("closest_view_deg"), a("seconds"))
    out["slices"] = slices(
        a("err_m"),
        a("err_deg"),
        [r.platform for r in records],
        a("gap_days"),
        a("closest_view_m"),
        a("closest_view_deg"),
    )
    return out


def chance_summary(reader, records: list[QueryRecord], draws: int, seed: int) -> dict:
    """Expected recall and AUC of poses drawn uniformly on each query's tile."""
    tiles = {(r.segment, r.tile): reader.segment(r.segment).tile(r.tile).tile for r in records}
    c = chance_errors(records, tiles, draws, seed)
    out = summarize(c["err_m"], c["err_deg"], c["closest_view_m"], c["closest_view_deg"], c["seconds"])
    out["queries"] = len({r.query for r in records})
    return out


def neural_map_bytes(nmap) -> int:
    """Bytes of a SNAP neural map as stored to localize: the fp16 matching map (Cm, rows, cols) -- what the
    solvers read -- plus its validity mask (rows, cols) at one bit per cell:
    ``Cm rows cols 2 + ceil(rows cols / 8)``."""
    cm, rows, cols = (int(v) for v in nmap.matching.shape)
    return cm * rows * cols * 2 + math.ceil(rows * cols / 8)
