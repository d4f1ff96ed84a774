"""Ray casting with open3d: colour, class and depth of pinhole views, orthophotos and LiDAR returns.

All rays are in the street frame (see world.py). Colour = procedural albedo (textures.py) x (ambient
sky light + sun light where a second ray towards the sun is not blocked).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .meshes import Mesh
from .recordings import Recording
from .textures import shade_albedo

NO_HIT = 255


@dataclass
class Hits:
    """First hits of N rays: t (N,) in units of the ray direction (inf on a miss), obj (N,) object index
    (-1 on a miss), cls (N,) class id (255 on a miss), points (N, 3), normals (N, 3) facing the ray."""

    t: np.ndarray
    obj: np.ndarray
    cls: np.ndarray
    points: np.ndarray
    normals: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.obj >= 0


class Renderer:
    """A scene of one capture. ``street_R_world`` (3, 3) rotates world directions into the street frame."""

    def __init__(self, mesh: Mesh, capture: Recording, street_R_world: np.ndarray, nthreads: int = 1):
        self.mesh = mesh
        self.capture = capture
        self.nthreads = nthreads
        self.scene = mesh.build_scene(nthreads)
        self.sun = (street_R_world @ np.asarray(capture.sun_dir)).astype(np.float32)

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> Hits:
        """origins, dirs (N, 3) street frame (dirs need not be unit)."""
        import open3d as o3d  # lazy: open3d (2 s); `snapseg synth --help` reaches this module

        rays = np.concatenate([origins, dirs], 1).astype(np.float32)
        out = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.nthreads)
        t = out["t_hit"].numpy()
        prim = out["primitive_ids"].numpy()
        hit = np.isfinite(t)
        obj = np.full(len(t), -1, np.int32)
        obj[hit] = self.mesh.tri_object[prim[hit].astype(np.int64)]
        cls = np.full(len(t), NO_HIT, np.int32)
        cls[hit] = self.mesh.obj_class[obj[hit]]
        normals = out["primitive_normals"].numpy()
        flip = np.sum(normals * dirs, 1) > 0
        normals[flip] *= -1
        points = origins + dirs * np.where(hit, t, 0)[:, None]
        return Hits(t, obj, cls, points.astype(np.float32), normals)

    def shade(self, hits: Hits, dirs: np.ndarray) -> np.ndarray:
        """RGB (N, 3) float in [0, 1] of the hits (sky colour where a ray missed)."""
        import open3d as o3d  # lazy: open3d (2 s); `snapseg synth --help` reaches this module

        cap = self.capture
        rgb = np.zeros((len(dirs), 3), np.float32)
        h = hits.hit
        if h.any():
            alb = shade_albedo(hits.points[h], hits.normals[h], hits.obj[h], self.mesh)
            n = hits.normals[h]
            cos = np.clip(n @ self.sun, 0, None)
            lit = cos > 0
            if lit.any():
                o = hits.points[h][lit] + n[lit] * 0.03
                rays = np.concatenate([o, np.broadcast_to(self.sun, o.shape)], 1).astype(np.float32)
                blocked = self.scene.test_occlusions(
                    o3d.core.Tensor(rays), tnear=0.0, tfar=300.0, nthreads=self.nthreads
                ).numpy()
                cos[np.flatnonzero(lit)[blocked]] = 0
            sky_light = np.asarray(cap.sky_color) * cap.ambient * (0.75 + 0.25 * n[:, 2:3])
            light = sky_light + np.asarray(cap.sun_color) * cos[:, None]
            rgb[h] = alb * light * 1.25
        if (~h).any():
            d = dirs[~h] / np.linalg.norm(dirs[~h], axis=1, keepdims=True)
            e = np.clip(d[:, 2:3], 0, 1)
            horizon = np.array([0.85, 0.87, 0.9])
            rgb[~h] = horizon * (1 - e) + np.asarray(cap.sky_color) * e
        return np.clip(rgb, 0, 1)

    def pinhole(
        self, street_T_cam: np.ndarray, width: int, height: int, fx: float, fy: float, cx: float, cy: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render a pinhole camera (corner pixel convention, OpenCV axes).

        Returns rgb (H, W, 3) uint8, class (H, W) uint8 (255 = sky) and z-depth (H, W) float32 metres
        (inf = sky), one ray through each pixel centre.
        """
        v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
        rays_cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).reshape(-1, 3)
        R, t = street_T_cam[:3, :3], street_T_cam[:3, 3]
        dirs = (rays_cam @ R.T).astype(np.float32)
        origins = np.broadcast_to(t, dirs.shape).astype(np.float32)
        hits = self.cast(origins, dirs)  # t_hit is the z-depth: the camera-frame ray has z = 1
        rgb = self.shade(hits, dirs)
        return (
            _to_u8(rgb).reshape(height, width, 3),
            hits.cls.astype(np.uint8).reshape(height, width),
            hits.t.reshape(height, width).astype(np.float32),
        )

    def orthophoto(self, xy: np.ndarray, z_top: float = 120.0) -> tuple[np.ndarray, np.ndarray]:
        """Rays straight down through street-frame pixel centres ``xy`` (H, W, 2) -> rgb (H, W, 3) uint8 and
        class (H, W) uint8."""
        H, W = xy.shape[:2]
        origins = np.concatenate([xy.reshape(-1, 2), np.full((H * W, 1), z_top)], 1).astype(np.float32)
        dirs = np.broadcast_to(np.array([0, 0, -1], np.float32), origins.shape).copy()
        hits = self.cast(origins, dirs)
        rgb = self.shade(hits, dirs)
        return _to_u8(rgb).reshape(H, W, 3), hits.cls.astype(np.uint8).reshape(H, W)


def _to_u8(rgb: np.ndarray) -> np.ndarray:
    return np.round(rgb * 255).astype(np.uint8)
