"""Triangle meshes of the synthetic city, built from open3d primitives, with per-object materials.

Everything lives in the *street frame* of a segment (x along the street, y to its left, z up, metres;
road surface at z = 0). Every triangle belongs to one object; an object has a class id (snapseg ids
0-9, synthetic ids >= 10), a material and a local frame (yaw about z + origin) in which its procedural
texture is evaluated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cache

import numpy as np


@dataclass(frozen=True)
class Material:
    """Procedural material: ``kind`` (see textures.KINDS), two RGB colours in [0, 1] and 4 parameters."""

    kind: int
    c1: tuple[float, float, float]
    c2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


@cache
def _unit(shape: str, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit primitives centred at the origin: (vertices (V, 3) float64, triangles (T, 3) int32)."""
    import open3d as o3d  # lazy: open3d (2 s); `snapseg synth --help` reaches this module

    G = o3d.geometry.TriangleMesh
    if shape == "box":
        m = G.create_box(1.0, 1.0, 1.0)  # corner at the origin
        v = np.asarray(m.vertices) - 0.5
    elif shape == "cylinder":
        m = G.create_cylinder(radius=1.0, height=1.0, resolution=resolution, split=1)  # centred, axis z
        v = np.asarray(m.vertices).copy()
    elif shape == "sphere":
        m = G.create_sphere(radius=1.0, resolution=resolution)
        v = np.asarray(m.vertices).copy()
    elif shape == "cone":
        m = G.create_cone(radius=1.0, height=1.0, resolution=resolution, split=1)  # base at z = 0
        v = np.asarray(m.vertices) - [0.0, 0.0, 0.5]
    else:
        raise ValueError(shape)
    return v, np.asarray(m.triangles, np.int32).copy()


def _prism() -> tuple[np.ndarray, np.ndarray]:
    """A unit gable prism: ridge along x at z = +0.5, eaves at z = -0.5, y in [-0.5, 0.5]."""
    v = np.array(
        [[-0.5, -0.5, -0.5], [0.5, -0.5, -0.5], [0.5, 0.5, -0.5], [-0.5, 0.5, -0.5], [-0.5, 0, 0.5], [0.5, 0, 0.5]]
    )
    t = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 5], [0, 5, 4], [3, 4, 5], [3, 5, 2], [0, 4, 3], [1, 2, 5]], np.int32)
    return v, t


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@dataclass
class Mesh:
    """Merged triangles with per-triangle object ids and per-object tables (street frame)."""

    vertices: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (T, 3) int32
    tri_object: np.ndarray  # (T,) int32 object index
    obj_class: np.ndarray  # (O,) int32 class id
    obj_kind: np.ndarray  # (O,) int32 material kind
    obj_c1: np.ndarray  # (O, 3) float32
    obj_c2: np.ndarray  # (O, 3) float32
    obj_params: np.ndarray  # (O, 4) float32
    obj_frame: np.ndarray  # (O, 4) float32 [yaw, x0, y0, z0] of the texture frame

    def build_scene(self, nthreads: int = 1):
        """An open3d RaycastingScene holding these triangles as geometry 0."""
        import open3d as o3d  # lazy: open3d (2 s); `snapseg synth --help` reaches this module

        scene = o3d.t.geometry.RaycastingScene(nthreads=nthreads)
        scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles.astype(np.uint32)))
        return scene


@dataclass
class MeshBuilder:
    """Accumulates primitives grouped into objects."""

    _verts: list = field(default_factory=list)
    _tris: list = field(default_factory=list)
    _tri_obj: list = field(default_factory=list)
    _objs: list = field(default_factory=list)

    def new_object(
        self, cls: int, material: Material, yaw: float = 0.0, origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ) -> int:
        self._objs.append((cls, material, (yaw, *origin)))
        return len(self._objs) - 1

    def _add(self, obj: int, v: np.ndarray, t: np.ndarray) -> None:
        self._verts.append(v)
        self._tris.append(t)  # indices local to this part; offset in finish()
        self._tri_obj.append(np.full(len(t), obj, np.int32))

    def _place(self, obj: int, unit, size, centre, R: np.ndarray | None = None) -> None:
        v, t = unit
        v = v * np.asarray(size, np.float64)
        if R is not None:
            v = v @ R.T
        self._add(obj, v + np.asarray(centre, np.float64), t)

    def box(self, obj: int, size, centre, yaw: float = 0.0) -> None:
        """Axis-aligned (then yawed) box of ``size`` (sx, sy, sz) centred at ``centre``."""
        self._place(obj, _unit("box", 0), size, centre, rot_z(yaw) if yaw else None)

    def slab(self, obj: int, x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> None:
        """Axis-aligned box from its bounds."""
        self.box(obj, (x1 - x0, y1 - y0, z1 - z0), ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2))

    def cylinder(self, obj: int, radius: float, z0: float, z1: float, x: float, y: float, resolution: int = 10) -> None:
        """Vertical cylinder from z0 to z1 at (x, y)."""
        self._place(obj, _unit("cylinder", resolution), (radius, radius, z1 - z0), (x, y, (z0 + z1) / 2))

    def plate(self, obj: int, radius: float, thickness: float, centre, facing_yaw: float, resolution: int) -> None:
        """A thin disk/polygon (resolution 3: triangle, 4: diamond, 8: octagon) whose face looks along
        ``facing_yaw`` (radians in the street frame)."""
        R = rot_z(facing_yaw - math.pi / 2) @ rot_x(math.pi / 2)
        self._place(obj, _unit("cylinder", resolution), (radius, radius, thickness), centre, R)

    def sphere(self, obj: int, radii, centre, resolution: int = 6) -> None:
        self._place(obj, _unit("sphere", resolution), radii, centre)

    def cone(self, obj: int, radius: float, height: float, centre, resolution: int = 10) -> None:
        """Cone with its base at centre.z - height/2 and apex at centre.z + height/2."""
        self._place(obj, _unit("cone", resolution), (radius, radius, height), centre)

    def prism(self, obj: int, size, centre, yaw: float = 0.0) -> None:
        """Gable roof prism (ridge along its local x)."""
        self._place(obj, _prism(), size, centre, rot_z(yaw) if yaw else None)

    def finish(self) -> Mesh:
        objs = self._objs
        offsets = np.cumsum([0] + [len(v) for v in self._verts[:-1]])
        return Mesh(
            vertices=np.concatenate(self._verts).astype(np.float32),
            triangles=np.concatenate([t + o for t, o in zip(self._tris, offsets)]).astype(np.int32),
            tri_object=np.concatenate(self._tri_obj),
            obj_class=np.array([o[0] for o in objs], np.int32),
            obj_kind=np.array([o[1].kind for o in objs], np.int32),
            obj_c1=np.array([o[1].c1 for o in objs], np.float32),
            obj_c2=np.array([o[1].c2 for o in objs], np.float32),
            obj_params=np.array([o[1].params for o in objs], np.float32),
            obj_frame=np.array([o[2] for o in objs], np.float32),
        )

    def extend(self, other: MeshBuilder) -> MeshBuilder:
        """A new builder holding this builder's objects followed by ``other``'s."""
        off = len(self._objs)
        return MeshBuilder(
            self._verts + other._verts,
            self._tris + other._tris,
            self._tri_obj + [o + off for o in other._tri_obj],
            self._objs + other._objs,
        )
