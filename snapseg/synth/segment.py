"""Generate one segment of the synthetic city: map views, tiles, aerial, LiDAR, SfM points, queries."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snapseg.data.dataset import Aerial, CameraSpec, PointCloud, Query, Segment, TileRecord, View
from snapseg.data.images import write_image
from snapseg.data.pointio import write_labelled_ply
from snapseg.geo.tiles import Tile
from snapseg.infra.atomic import write_json

from .contact_sheet import contact_sheet, write_contact_sheet
from .lidar import bev_top_labels, lidar_centres, lidar_sweeps, sfm_points
from .presets import CAR_CAMERA_HEIGHT, MAP_PITCH_DEG, SynthPreset
from .recordings import Recording, make_recordings
from .render import Renderer
from .world import Street, capture_mesh, generate_street

GENERATOR_VERSION = 1
TILE_LENGTH, TILE_WIDTH, CELL = 64.0, 16.0, 0.2
AERIAL_GSD = 0.2
AERIAL_MARGIN = 4.0  # metres of orthophoto around the tiles
DEPTH_SCALE = 0.001  # depth PNG: uint16 millimetres, 0 = no surface (sky) or beyond 65.535 m
SPLIT_OF_DIGIT = ["train", "val", "test", "train", "train", "train", "test", "train", "train", "train"]
DISTRICT_Y = {"train": 0.0, "val": 2000.0, "test": 4000.0}  # splits live in separate districts
BLOCK = 250.0  # metres between the centres of two segments of a district


def segment_id(index: int) -> str:
    return f"s{index:04d}"


def split_of(index: int) -> str:
    """Split of segment ``index`` (independent of the number of segments: 1 in 10 val, 2 in 10 test)."""
    return SPLIT_OF_DIGIT[index % 10]


def world_T_street(index: int, yaw: float) -> np.ndarray:
    """Placement of segment ``index``'s street frame: a grid of blocks in its split's district."""
    col, row = divmod(index, 4)
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [BLOCK * col, DISTRICT_Y[split_of(index)] + BLOCK * row, 0.0]
    return T


def rng_for(seed: int, index: int, stream: int) -> np.random.Generator:
    """An independent random stream per (seed, segment, purpose)."""
    return np.random.default_rng([seed, index, stream])


def look(x: float, y: float, z: float, heading: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """street_T_cam (4, 4) of an OpenCV camera at (x, y, z) looking along ``heading`` (radians from +x,
    counter-clockwise) tilted up by ``pitch`` and rolled by ``roll``."""
    f = np.array([math.cos(heading) * math.cos(pitch), math.sin(heading) * math.cos(pitch), math.sin(pitch)])
    r = np.array([math.sin(heading), -math.cos(heading), 0.0])
    r = r - f * (r @ f)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    cr, sr = math.cos(roll), math.sin(roll)
    r, d = cr * r + sr * d, -sr * r + cr * d
    T = np.eye(4)
    T[:3, :3] = np.stack([r, d, f], 1)
    T[:3, 3] = [x, y, z]
    return T


def intrinsics(width: int, height: int, hfov_deg: float) -> CameraSpec:
    f = width / 2 / math.tan(math.radians(hfov_deg) / 2)
    return CameraSpec("pinhole", width, height, f, f, width / 2, height / 2, [0.0] * 5)


@dataclass
class _Shot:
    view: View
    street_T_cam: np.ndarray
    rgb: np.ndarray
    cls: np.ndarray
    depth: np.ndarray


class SegmentBuilder:
    """Builds segment ``index`` into ``folder`` (a temporary folder that becomes segments/<id>)."""

    def __init__(self, index: int, seed: int, preset: SynthPreset, folder: Path, nthreads: int = 1):
        self.index, self.seed, self.preset, self.folder, self.nthreads = index, seed, preset, Path(folder), nthreads
        self.id = segment_id(index)
        self.rel = f"segments/{self.id}"
        layout_rng = rng_for(seed, index, 0)
        self.street: Street = generate_street(layout_rng)
        self.yaw = float(layout_rng.uniform(-math.pi, math.pi))
        self.world_T_street = world_T_street(index, self.yaw)
        self.captures: list[Recording] = make_recordings(rng_for(seed, index, 1), preset.captures)
        self.drive_y = -self.street.lane_width / 2  # the map car keeps to the inner right lane
        self._renderers: dict[str, Renderer] = {}

    # --- helpers -----------------------------------------------------------------------------
    def renderer(self, k: int) -> Renderer:
        """Renderer of capture k (index into self.captures; the last one is the aerial capture)."""
        cap = self.captures[k]
        if cap.id not in self._renderers:
            mesh = capture_mesh(self.street, rng_for(self.seed, self.index, 10 + k), cap.season, is_map=k == 0)
            self._renderers[cap.id] = Renderer(mesh, cap, self.world_T_street[:3, :3].T, self.nthreads)
        return self._renderers[cap.id]

    def to_world(self, street_T: np.ndarray) -> np.ndarray:
        return self.world_T_street @ street_T

    def points_to_world(self, p: np.ndarray) -> np.ndarray:
        return p @ self.world_T_street[:3, :3].T + self.world_T_street[:3, 3]

    def _shoot(
        self,
        k: int,
        street_T_cam: np.ndarray,
        cam: CameraSpec,
        vid: str,
        sub: str,
        time: float,
        platform: str,
        sequence: str,
    ) -> _Shot:
        rgb, cls, depth = self.renderer(k).pinhole(street_T_cam, cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
        base = f"{sub}/{vid}"
        write_image(self.folder / f"{base}.png", rgb)
        write_image(self.folder / f"{base}_class.png", cls)
        mm = np.where(np.isfinite(depth) & (depth < 65.535), np.round(depth / DEPTH_SCALE), 0).astype(np.uint16)
        write_image(self.folder / f"{base}_depth.png", mm)
        view = View(
            vid,
            f"{self.rel}/{base}.png",
            cam,
            self.to_world(street_T_cam),
            time,
            platform,
            sequence,
            self.captures[k].id,
            f"{self.rel}/{base}_class.png",
            f"{self.rel}/{base}_depth.png",
        )
        return _Shot(view, street_T_cam, rgb, cls, depth)

    # --- parts -------------------------------------------------------------------------------
    def map_views(self) -> list[_Shot]:
        p = self.preset
        cam = intrinsics(p.image_width, p.image_height, p.map_hfov_deg)
        cap = self.captures[0]
        xs = np.arange(-p.view_span / 2, p.view_span / 2 + 1e-6, p.view_step)
        shots = []
        for f, x in enumerate(xs):
            time = cap.time + f * p.view_step / 8.0  # driving at 8 m/s
            for side, heading in (("L", math.pi / 2), ("R", -math.pi / 2)):
                T = look(float(x), self.drive_y, CAR_CAMERA_HEIGHT, heading, math.radians(MAP_PITCH_DEG))
                shots.append(
                    self._shoot(
                        0,
                        T,
                        cam,
                        f"{self.id}_{cap.id}_{f:03d}{side}",
                        "views",
                        time,
                        "car",
                        f"{self.id}_{cap.id}_car_{side}",
                    )
                )
        return shots

    def tiles(self) -> list[TileRecord]:
        """Two tiles facing each side of the street, aligned with the mid-frame car pose: tile rows grow
        away from the car (row 0 is along the car's path) on both sides."""
        out = []
        for tid, sgn, yaw in (("left", 1, 0.0), ("right", -1, math.pi)):
            c = self.world_T_street @ np.array([0.0, self.drive_y + sgn * TILE_WIDTH / 2, 0.0, 1.0])
            out.append(
                TileRecord(
                    tid, Tile(float(c[0]), float(c[1]), float(_wrap(self.yaw + yaw)), TILE_LENGTH, TILE_WIDTH, CELL)
                )
            )
        return out

    def aerial(self, tiles: list[TileRecord]) -> tuple[Aerial, np.ndarray, np.ndarray, tuple[float, float]]:
        corners = np.concatenate(
            [t.tile.tile_to_world(np.array([[-32.0, -8.0], [32, -8], [32, 8], [-32, 8]])) for t in tiles]
        )
        lo, hi = corners.min(0) - AERIAL_MARGIN, corners.max(0) + AERIAL_MARGIN
        x0, y0 = math.floor(lo[0] / AERIAL_GSD) * AERIAL_GSD, math.ceil(hi[1] / AERIAL_GSD) * AERIAL_GSD
        W = math.ceil((hi[0] - x0) / AERIAL_GSD)
        H = math.ceil((y0 - lo[1]) / AERIAL_GSD)
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        world_xy = np.stack([x0 + u * AERIAL_GSD, y0 - v * AERIAL_GSD], -1)
        R, t = self.world_T_street[:2, :2], self.world_T_street[:2, 3]
        street_xy = (world_xy - t) @ R  # R^T (p - t)
        k = len(self.captures) - 1
        rgb, cls = self.renderer(k).orthophoto(street_xy)
        write_image(self.folder / "aerial" / "aerial.png", rgb)
        write_image(self.folder / "aerial" / "aerial_class.png", cls)
        rec = Aerial("ortho", f"{self.rel}/aerial/aerial.png", (x0, y0), AERIAL_GSD, self.captures[k].time)
        return rec, rgb, cls, (x0, y0)

    def lidar(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.preset
        centres = lidar_centres(-p.view_span / 2 - 4, p.view_span / 2 + 4, p.lidar_sweep_step, self.drive_y)
        xyz, lab = lidar_sweeps(
            self.renderer(0),
            centres,
            p.lidar_beams,
            p.lidar_azimuth_step_deg,
            p.lidar_max_range,
            rng_for(self.seed, self.index, 2),
        )
        xyz = self.points_to_world(xyz)
        write_labelled_ply(self.folder / "points" / "lidar.ply", xyz, lab)
        return xyz, lab

    def sfm(self, shots: list[_Shot]) -> None:
        rng = rng_for(self.seed, self.index, 3)
        pts, labs, cams, depths = [], [], [], []
        for s in shots:
            cam = s.view.camera
            ok = np.flatnonzero(np.isfinite(s.depth).reshape(-1))
            pick = rng.choice(ok, size=min(len(ok), self.preset.sfm_samples_per_view), replace=False)
            v, u = np.divmod(pick, cam.width)
            z = s.depth.reshape(-1)[pick].astype(np.float64)
            pc = np.stack([(u + 0.5 - cam.cx) / cam.fx * z, (v + 0.5 - cam.cy) / cam.fy * z, z], 1)
            pts.append(pc @ s.street_T_cam[:3, :3].T + s.street_T_cam[:3, 3])
            labs.append(s.cls.reshape(-1)[pick].astype(np.int32))
            cams.append(
                (
                    s.street_T_cam,
                    {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "width": cam.width, "height": cam.height},
                )
            )
            depths.append(s.depth)
        ids = np.unique(np.concatenate(labs))
        xyz, lab = sfm_points(pts, labs, cams, depths, ids, rng)
        write_labelled_ply(self.folder / "points" / "sfm.ply", self.points_to_world(xyz), lab)

    def queries(self, tiles: list[TileRecord]) -> list[Query]:
        p = self.preset
        rng = rng_for(self.seed, self.index, 4)
        cam = intrinsics(p.image_width, p.image_height, p.query_hfov_deg)
        st = self.street
        out = []
        for qi in range(p.queries):
            k = 1 + qi % (len(self.captures) - 2)  # query captures: all but the map and the aerial one
            for _ in range(50):
                if rng.random() < 0.35:
                    platform = "car"
                    lane = 1 if rng.random() < 0.5 else -1
                    drive = 0.0 if lane < 0 else math.pi
                    heading = drive + float(
                        rng.choice([math.pi / 2, -math.pi / 2, math.pi / 2, -math.pi / 2, 0.0, math.pi])
                    )
                    heading += float(rng.normal(0, math.radians(10)))
                    x, y = float(rng.uniform(-26, 26)), lane * st.lane_width / 2
                    z, pitch, roll = (
                        CAR_CAMERA_HEIGHT + float(rng.normal(0, 0.05)),
                        math.radians(float(rng.normal(-3, 2))),
                        0.0,
                    )
                else:
                    platform = "backpack"
                    side = 1 if rng.random() < 0.5 else -1
                    a, b = st.sidewalk_band()
                    x, y = float(rng.uniform(-26, 26)), side * float(rng.uniform(a, b))
                    z = st.curb_height + float(rng.uniform(1.6, 1.8))
                    heading = float(rng.uniform(-math.pi, math.pi))
                    pitch, roll = math.radians(float(rng.normal(0, 4))), math.radians(float(rng.normal(0, 2)))
                T = look(x, y, z, heading, pitch, roll)
                tile_id, frac = _best_tile(self.to_world(T), tiles, p.query_hfov_deg)
                if frac >= 0.3:
                    break
            cap = self.captures[k]
            vid = f"{self.id}_q{qi:02d}"
            shot = self._shoot(
                k,
                T,
                cam,
                vid,
                "queries",
                cap.time + float(rng.uniform(0, 900)),
                platform,
                f"{self.id}_{cap.id}_{platform}",
            )
            out.append(Query(vid, self.id, tile_id, shot.view))
        return out

    # --- all ---------------------------------------------------------------------------------
    def write_contact_sheet(self, shots, tiles, a_rgb, a_cls, origin, xyz, lab) -> None:
        """contact_sheet.png: some map views, the aerial image and classes, the LiDAR's top labels, the tiles."""
        bev = bev_top_labels(xyz, lab, origin, AERIAL_GSD, a_cls.shape)
        polys = [
            (
                (t.tile.tile_to_world(np.array([[-32.0, -8.0], [32, -8], [32, 8], [-32, 8]])) - origin)
                * [1, -1]
                / AERIAL_GSD
            )
            for t in tiles
        ]
        n = self.preset.sheet_views
        pick = np.linspace(0, len(shots) - 1, n).round().astype(int)
        sheet = contact_sheet(
            [(shots[i].view.id, shots[i].rgb, shots[i].cls) for i in pick],
            a_rgb,
            a_cls,
            bev,
            polys,
            f"{self.id} ({self.preset.name}, seed {self.seed}, split {split_of(self.index)})",
        )
        write_contact_sheet(self.folder / "contact_sheet.png", sheet)

    def metadata(self) -> dict:
        """segment.json's ``meta``: how the segment was generated (seed, street layout, captures, files)."""
        st = self.street
        meta = {
            "generator": "snapseg.synth",
            "generator_version": GENERATOR_VERSION,
            "seed": self.seed,
            "preset": self.preset.name,
            "index": self.index,
            "world_T_street": self.world_T_street.tolist(),
            "street": {
                "half_width": st.half_width,
                "lane_width": st.lane_width,
                "curb_height": st.curb_height,
                "sidewalk_width": st.sidewalk_width,
                "crossing_x": st.crossing_x,
                "cross_half_width": st.cross_half_width,
                "parking_lane": st.parking_lane,
            },
            "map_capture": self.captures[0].id,
            "captures": [c.to_dict() for c in self.captures],
            "aerial_class": f"{self.rel}/aerial/aerial_class.png",
            "depth_scale": DEPTH_SCALE,
            "contact_sheet": f"{self.rel}/contact_sheet.png",
        }
        return meta

    def build(self) -> tuple[Segment, list[Query]]:
        shots = self.map_views()
        tiles = self.tiles()
        aerial, a_rgb, a_cls, origin = self.aerial(tiles)
        xyz, lab = self.lidar()
        self.sfm(shots)
        queries = self.queries(tiles)
        self.write_contact_sheet(shots, tiles, a_rgb, a_cls, origin, xyz, lab)
        meta = self.metadata()
        seg = Segment(
            self.id,
            split_of(self.index),
            [s.view for s in shots],
            tiles,
            [aerial],
            [
                PointCloud("lidar", f"{self.rel}/points/lidar.ply", "lidar"),
                PointCloud("sfm", f"{self.rel}/points/sfm.ply", "sfm"),
            ],
            meta,
        )
        write_json(self.folder / "queries.json", [q.to_dict() for q in queries])
        write_json(self.folder / "segment.json", seg.to_dict())  # last: marks the segment complete
        return seg, queries


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _best_tile(
    world_T_cam: np.ndarray, tiles: list[TileRecord], hfov_deg: float, depth: float = 16.0
) -> tuple[str, float]:
    """The tile that the camera's ground frustum (to ``depth`` m) overlaps most, and the overlap fraction."""
    fwd = world_T_cam[:2, 2]
    heading = math.atan2(fwd[1], fwd[0])
    r = np.arange(1.0, depth, 0.5)
    a = np.radians(np.linspace(-hfov_deg / 2, hfov_deg / 2, 25))
    R, A = np.meshgrid(r, a)
    pts = world_T_cam[:2, 3] + np.stack([R * np.cos(heading + A), R * np.sin(heading + A)], -1).reshape(-1, 2)
    fracs = [float(t.tile.world_to_cell(pts)[2].mean()) for t in tiles]
    k = int(np.argmax(fracs))
    return tiles[k].id, fracs[k]
