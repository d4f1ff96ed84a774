"""Size presets of the synthetic city: how many segments, images, views, queries and points."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class SynthPreset:
    name: str
    segments: int  # default number of street segments (one mapping segment each)
    image_width: int  # ground-level image width, pixels (maps and queries)
    image_height: int  # ground-level image height, pixels
    map_hfov_deg: float  # horizontal field of view of the car's side cameras
    query_hfov_deg: float  # horizontal field of view of query cameras (the mapper's query_hfov_deg)
    view_step: float  # metres driven between two map frames (each frame = one left + one right view)
    view_span: float  # map frames cover x in [-view_span/2, view_span/2] around the segment middle, metres
    queries: int  # queries per segment, drawn from the captures other than the map capture
    captures: int  # captures (times) per street: 1 map capture + the others for queries
    lidar_beams: int  # LiDAR beams (vertical channels), spread over lidar_fov_deg
    lidar_azimuth_step_deg: float  # horizontal angle between two LiDAR firings
    lidar_sweep_step: float  # metres driven between two LiDAR sweeps
    lidar_max_range: float  # LiDAR returns beyond this range are dropped, metres
    sfm_samples_per_view: int  # candidate SfM points drawn per map view (kept if seen by >= 2 views)
    sheet_views: int  # views shown on the contact sheet

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, SynthPreset] = {
    "tiny": SynthPreset(
        "tiny",
        segments=2,
        image_width=96,
        image_height=64,
        map_hfov_deg=90.0,
        query_hfov_deg=72.0,
        view_step=12.0,
        view_span=72.0,
        queries=4,
        captures=3,
        lidar_beams=32,
        lidar_azimuth_step_deg=1.0,
        lidar_sweep_step=8.0,
        lidar_max_range=40.0,
        sfm_samples_per_view=300,
        sheet_views=4,
    ),
    "default": SynthPreset(
        "default",
        segments=40,
        image_width=192,
        image_height=128,
        map_hfov_deg=90.0,
        query_hfov_deg=72.0,
        view_step=8.0,
        view_span=72.0,
        queries=16,
        captures=4,
        lidar_beams=32,
        lidar_azimuth_step_deg=1.0,
        lidar_sweep_step=6.0,
        lidar_max_range=40.0,
        sfm_samples_per_view=600,
        sheet_views=4,
    ),
    "paper": SynthPreset(
        "paper",
        segments=200,
        image_width=684,
        image_height=456,
        map_hfov_deg=90.0,
        query_hfov_deg=72.0,
        view_step=6.0,
        view_span=72.0,
        queries=12,
        captures=5,
        lidar_beams=32,
        lidar_azimuth_step_deg=0.4,
        lidar_sweep_step=4.0,
        lidar_max_range=60.0,
        sfm_samples_per_view=3000,
        sheet_views=6,
    ),
}

LIDAR_FOV_DEG = (-25.0, 15.0)  # vertical field of view of the simulated LiDAR (min, max elevation)
LIDAR_HEIGHT = 2.0  # LiDAR centre above the road, metres
LIDAR_RANGE_NOISE = 0.02  # standard deviation of the range noise, metres
CAR_CAMERA_HEIGHT = 2.5  # car camera centre above the road, metres
MAP_PITCH_DEG = -8.0  # downward tilt of the car's side cameras
SFM_LABEL_NOISE = 0.10  # fraction of SfM points whose label is replaced by a random other label
SFM_POSITION_NOISE = 0.03  # standard deviation of the SfM point position noise, metres


def get_preset(name: str) -> SynthPreset:
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[name]
