"""Recordings: the times at which a street was captured, with their light and season (not to be confused
with :class:`snapseg.data.capture.Capture`, an imported capture)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timezone

import numpy as np

from .world import season_of

EPOCH0 = datetime(2019, 1, 1, tzinfo=timezone.utc).timestamp()  # the synthetic city's first day
DAY = 86400.0


@dataclass(frozen=True)
class Recording:
    """One recording of a street. Directions are in the world frame (x east, y north, z up)."""

    id: str
    time: float  # seconds since the Unix epoch
    season: str
    sun_dir: tuple[float, float, float]  # unit vector towards the sun
    sun_color: tuple[float, float, float]  # sun irradiance (RGB, 0 for fully overcast)
    sky_color: tuple[float, float, float]  # zenith colour, also the ambient light colour
    ambient: float  # ambient light strength

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "time": self.time,
            "season": self.season,
            "sun_dir": list(self.sun_dir),
            "sun_color": list(self.sun_color),
            "sky_color": list(self.sky_color),
            "ambient": self.ambient,
        }


def make_recording(cid: str, rng: np.random.Generator, day: int) -> Recording:
    """A capture on ``day`` (days after 2019-01-01) at a random hour with its sun and weather."""
    hour = float(rng.uniform(8.0, 18.0))
    doy = day % 365
    noon = math.radians(40 + 22 * math.sin(2 * math.pi * (doy - 80) / 365))
    elev = max(math.radians(8), noon * math.sin(math.pi * (hour - 6) / 12))
    az = math.radians(180 + 15 * (hour - 12))  # clockwise from north
    sun = (math.sin(az) * math.cos(elev), math.cos(az) * math.cos(elev), math.sin(elev))
    k = math.sqrt(math.sin(elev))
    overcast = rng.random() < 0.25
    strength = 0.25 if overcast else float(rng.uniform(0.9, 1.1))
    sun_c = tuple(strength * c for c in (1.0, 0.8 + 0.2 * k, 0.6 + 0.4 * k))
    sky = (0.7, 0.72, 0.75) if overcast else (0.45 + 0.1 * (1 - k), 0.6, 0.85)
    ambient = 1.1 if overcast else float(rng.uniform(0.35, 0.45))
    return Recording(cid, EPOCH0 + day * DAY + hour * 3600.0, season_of(doy), sun, sun_c, sky, ambient)


def make_recordings(rng: np.random.Generator, n: int) -> list[Recording]:
    """``n`` captures on distinct days over two years (the first one is the map capture) + aerial."""
    days = rng.choice(730, size=n + 1, replace=False)
    caps = [make_recording(f"c{i}", rng, int(d)) for i, d in enumerate(days[:n])]
    return caps + [make_recording("aerial", rng, int(days[n]))]
