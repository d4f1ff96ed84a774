"""Localization records: one row per localized query, the closest map view, and the chance-level reference."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from snapseg.geo.geometry import Pose3
from snapseg.geo.tiles import Tile


@dataclass(kw_only=True)
class QueryRecord:
    """One localized query. Errors of the final pose; poses in the tile frame (m, deg). Built by keywords."""

    query: str
    segment: str
    tile: str
    solver: str
    modality: str
    err_m: float
    err_deg: float
    closest_view_m: float  # distance from the query camera to the closest map-view camera
    closest_view_deg: float  # 3D angle between the optical axes of the query and that view
    platform: str
    gap_days: float  # |query time - median time of the map views| in days
    score: float
    seconds: float  # query BEV + solver (the map is built once per tile: map_seconds)
    map_seconds: float
    pred_x: float
    pred_y: float
    pred_yaw_deg: float
    gt_x: float
    gt_y: float
    gt_yaw_deg: float
    # "trained" (the run's mapper), "random" (the frozen random-init control) or "imagenet" (the frozen mapper as
    # pretraining started it)
    mapper: str = "trained"
    sequence: int = 1  # sequence length asked for (--sequence; 1: single images)
    frames: int = 1  # frames the sequence query had (fewer than ``sequence`` where fewer precede the query)

    def to_row(self) -> dict:
        return asdict(self)

    @property
    def name(self) -> str:
        """Summary key: "<solver>-<modality>", prefixed "<mapper>-" for a control ("random-", "imagenet-") and
        suffixed "-seq<N>" for sequence queries of length N > 1."""
        seq = f"-seq{self.sequence}" if self.sequence > 1 else ""
        control = "" if self.mapper == "trained" else f"{self.mapper}-"
        return f"{control}{self.solver}-{self.modality}{seq}"


def closest_view(query_T_cam: Pose3, views_T_cam: Pose3) -> tuple[float, float]:
    """(distance m, angle deg) from a query camera (world_T_cam, batch ()) to the closest of the map
    view cameras (batch (V,)): the nearest camera centre, and the 3D angle between the two optical axes."""
    if views_T_cam.shape[0] == 0:
        return math.inf, 180.0
    d = (views_T_cam.t.double() - query_T_cam.t.double()).norm(dim=-1)
    i = int(d.argmin())
    cos = (views_T_cam.R[i, :, 2].double() @ query_T_cam.R[:, 2].double()).clamp(-1, 1)
    return float(d[i]), math.degrees(math.acos(float(cos)))


def chance_errors(
    records: list[QueryRecord], tiles: dict[tuple[str, str], Tile], draws: int = 1000, seed: int = 0
) -> dict[str, np.ndarray]:
    """The chance-level reference: for every distinct query of ``records``, ``draws`` poses drawn uniformly
    on its tile (position uniform over the rectangle, yaw uniform) -> per-draw arrays err_m, err_deg,
    closest_view_m, closest_view_deg, seconds (0), so that summaries over them are expected recalls/AUCs."""
    rng = np.random.default_rng(seed)
    first = {r.query: r for r in records}
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("err_m", "err_deg", "closest_view_m", "closest_view_deg")}
    for r in first.values():
        tile = tiles[(r.segment, r.tile)]
        x = rng.uniform(-tile.length / 2, tile.length / 2, draws)
        y = rng.uniform(-tile.width / 2, tile.width / 2, draws)
        yaw = rng.uniform(-180.0, 180.0, draws)
        cols["err_m"].append(np.hypot(x - r.gt_x, y - r.gt_y))
        cols["err_deg"].append(np.abs((yaw - r.gt_yaw_deg + 180.0) % 360.0 - 180.0))
        cols["closest_view_m"].append(np.full(draws, r.closest_view_m))
        cols["closest_view_deg"].append(np.full(draws, r.closest_view_deg))
    out = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    out["seconds"] = np.zeros_like(out["err_m"])
    return out
