"""Procedural textures: the albedo of a surface point from its object's material and its position.

Textures are evaluated in each object's local frame (see meshes.Material / Mesh.obj_frame), so they
stick to the object whatever the camera. Value noise is hash-based (no state, deterministic).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property, partial

import numpy as np

# material kinds
ASPHALT, PAVING, CROSSWALK, FACADE, ROOF, BARK, FOLIAGE, METAL, SIGN, SIGNAL, CAR, GRASS, CURB, PLAIN, LAMP = range(15)


def _hash(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice coordinates (int64 arrays) -> pseudo-random values in [0, 1)."""
    h = (
        (ix.astype(np.uint32) * np.uint32(73856093))
        ^ (iy.astype(np.uint32) * np.uint32(19349663))
        ^ (iz.astype(np.uint32) * np.uint32(83492791))
        ^ np.uint32(seed * 2654435761 & 0xFFFFFFFF)
    )
    h ^= h >> np.uint32(13)
    h *= np.uint32(1274126177)
    h ^= h >> np.uint32(16)
    return (h & np.uint32(0xFFFFFF)).astype(np.float32) / np.float32(0x1000000)


def value_noise(p: np.ndarray, freq: float, seed: int = 0) -> np.ndarray:
    """Smooth 3D value noise of points (N, 3) at ``freq`` cycles per metre -> (N,) in [0, 1]."""
    q = p * freq
    i = np.floor(q)
    f = q - i
    f = f * f * (3 - 2 * f)
    i = i.astype(np.int64)
    out = np.zeros(len(p), np.float32)
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1 - f[:, 2]
                out += (wx * wy * wz) * _hash(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


def fbm(p: np.ndarray, freq: float, octaves: int = 3, seed: int = 0) -> np.ndarray:
    """Fractal sum of value noise, (N,) in [0, 1]."""
    out, amp, total = np.zeros(len(p), np.float32), 1.0, 0.0
    for o in range(octaves):
        out += amp * value_noise(p, freq * 2**o, seed + 101 * o)
        total += amp
        amp *= 0.5
    return out / total


def cell_random(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """A random value per integer 2D cell (tiles, bricks, windows)."""
    return _hash(ix, iy, np.zeros_like(ix), seed)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a * (1 - t[:, None]) + b * t[:, None]


def _frac(x: np.ndarray) -> np.ndarray:
    return x - np.floor(x)


@dataclass
class _Hits:
    """N hits on objects of one material: points ``pl`` and normals ``nl`` (N, 3) in the object's local frame,
    colours ``c1``, ``c2`` (N, 3), parameters ``prm`` (N, 4) and the object index ``seed`` (N,)."""

    pl: np.ndarray
    nl: np.ndarray
    c1: np.ndarray
    c2: np.ndarray
    prm: np.ndarray
    seed: np.ndarray

    @property
    def x(self) -> np.ndarray:
        return self.pl[:, 0]

    @property
    def y(self) -> np.ndarray:
        return self.pl[:, 1]

    @property
    def z(self) -> np.ndarray:
        return self.pl[:, 2]

    @cached_property
    def up(self) -> np.ndarray:
        """Upward-facing hits."""
        return self.nl[:, 2] > 0.5

    @cached_property
    def grain(self) -> np.ndarray:
        """Fine noise in [-0.5, 0.5)."""
        return value_noise(self.pl, 9.0, 7) - 0.5


def _road_base(h: _Hits) -> np.ndarray:
    return h.c1 * (0.8 + 0.4 * fbm(h.pl, 0.35, 3, 1))[:, None] + 0.07 * h.grain[:, None]


def _asphalt(h: _Hits) -> np.ndarray:
    """Road surface with painted centre (dashed, or solid yellow), edge and lane-divider lines."""
    x, y, pl, prm, grain = h.x, h.y, h.pl, h.prm, h.grain
    base = _road_base(h)
    hw, lw, lanes, yellow = prm[:, 0], prm[:, 1], prm[:, 2], prm[:, 3]
    ay = np.abs(y)
    centre = (ay < 0.08) & ((_frac(x / 6.0) < 0.5) | (yellow > 0.5))
    edge = np.abs(ay - (hw - 0.3)) < 0.07
    divider = (lanes > 1.5) & (np.abs(ay - lw) < 0.07) & (_frac(x / 9.0) < 0.35)
    paint = h.up & (centre | edge | divider) & (value_noise(pl, 4.0, 3) > 0.2)
    col = np.where((centre & (yellow > 0.5))[:, None], np.array([0.85, 0.7, 0.15]), np.array([0.85, 0.85, 0.82]))
    return np.where(paint[:, None], col * (0.85 + 0.2 * grain[:, None]), base)


def _crosswalk(h: _Hits) -> np.ndarray:
    """Road surface with worn stripes of colour c2 (width prm[0]) across x."""
    base = _road_base(h)
    stripe = h.up & (_frac(h.x / (2 * h.prm[:, 0])) < 0.5) & (value_noise(h.pl, 3.0, 5) > 0.15)
    return np.where(stripe[:, None], h.c2 * (0.85 + 0.25 * h.grain[:, None]), base)


def _paving(h: _Hits) -> np.ndarray:
    """Staggered slabs (size prm[0], half-height rows if prm[1] > 0.5), some of colour c2, dark joints."""
    x, y, prm = h.x, h.y, h.prm
    s = prm[:, 0]
    u, v = x / s, y / (s * np.where(prm[:, 1] > 0.5, 0.5, 1.0))
    iu, iv = np.floor(u + 0.5 * (np.floor(v) % 2)), np.floor(v)
    r = cell_random(iu.astype(np.int64), iv.astype(np.int64), 11)
    joint = (np.minimum(_frac(u + 0.5 * (np.floor(v) % 2)), _frac(v)) < 0.06) & h.up
    col = _mix(h.c1, h.c2, (r > 0.7).astype(np.float32) * 0.8) * (0.88 + 0.24 * r)[:, None] + 0.05 * h.grain[:, None]
    return np.where(joint[:, None], col * 0.6, col)


def _facade(h: _Hits) -> np.ndarray:
    """Building walls (plain, brick or panels by prm[3]) with framed windows (floor height prm[0], spacing
    prm[1], width share prm[2]), shop fronts, a door, and a flat roof on top."""
    z, pl, nl, c1, c2, prm, grain, up = h.z, h.pl, h.nl, h.c1, h.c2, h.prm, h.grain, h.up
    floor_h, spacing, win_frac, style = prm[:, 0], prm[:, 1], prm[:, 2], prm[:, 3]
    u = np.where(np.abs(nl[:, 1]) > np.abs(nl[:, 0]), h.x, h.y)
    fl = z / floor_h
    wall = c1 * (0.85 + 0.3 * fbm(pl, 0.8, 2, 2))[:, None] + 0.04 * grain[:, None]
    brick = style == 1
    bu, bv = u / 0.25 + 0.5 * (np.floor(z / 0.08) % 2), z / 0.08
    mortar = brick & ((_frac(bu) < 0.08) | (_frac(bv) < 0.15))
    br = cell_random(np.floor(bu).astype(np.int64), np.floor(bv).astype(np.int64), 13)
    wall = np.where(brick[:, None], wall * (0.85 + 0.3 * br)[:, None], wall)
    wall = np.where(mortar[:, None], wall * 0.7 + 0.2, wall)
    panel = style == 2
    wall = np.where((panel & ((_frac(u / 1.5) < 0.03) | (_frac(fl) < 0.04)))[:, None], wall * 0.6, wall)
    fu, fv = _frac(u / spacing), _frac(fl)
    half = win_frac / 2
    in_win = (np.abs(fu - 0.5) < half) & (fv > 0.3) & (fv < 0.82) & (fl > 1.0)
    frame = (np.abs(fu - 0.5) < half + 0.04) & (fv > 0.26) & (fv < 0.86) & (fl > 1.0) & ~in_win
    shop = (style == 2) & (fl < 0.8) & (fl > 0.08) & (np.abs(fu - 0.5) < 0.42)
    door = (fl < 0.72) & (np.abs(u - prm[:, 1] * 0.5) < 0.6) & (style != 2)
    wr = cell_random(np.floor(u / spacing).astype(np.int64) + 7919 * h.seed, np.floor(fl).astype(np.int64), 17)
    glass = c2 * (0.5 + 0.9 * wr)[:, None] + 0.15 * (1 - fv)[:, None]
    vert = ~up & (nl[:, 2] > -0.5)
    col = wall
    col = np.where((vert & frame)[:, None], np.array([0.85, 0.85, 0.82]), col)
    col = np.where((vert & (in_win | shop))[:, None], glass, col)
    col = np.where((vert & door)[:, None], np.array([0.35, 0.22, 0.12]) * (0.8 + 0.4 * grain[:, None] + 0.3), col)
    roof = c1 * 0.45 + 0.15 + 0.1 * (fbm(pl, 0.6, 2, 9) - 0.5)[:, None]
    return np.where(up[:, None], roof, col)


def _roof(h: _Hits) -> np.ndarray:
    """Tiles in rows 0.25 m apart."""
    rows = _frac(h.z / 0.25) < 0.15
    col = h.c1 * (0.85 + 0.3 * fbm(h.pl, 1.0, 2, 4))[:, None] + 0.05 * h.grain[:, None]
    return np.where(rows[:, None], col * 0.7, col)


def _bark(h: _Hits) -> np.ndarray:
    """Vertical streaks."""
    streak = value_noise(h.pl * np.array([6.0, 6.0, 0.7]), 3.0, 21)
    return h.c1 * (0.7 + 0.6 * streak)[:, None]


def _foliage(h: _Hits) -> np.ndarray:
    """Clumps mixing c1 and c2 (per object), with fine leaf noise."""
    clump = fbm(h.pl + 17.3 * h.seed[:, None], 1.6, 3, 19)
    leaf = value_noise(h.pl, 14.0, 23)
    return _mix(h.c1, h.c2, np.clip(clump * 1.6 - 0.4, 0, 1)) * (0.65 + 0.6 * leaf)[:, None]


def _grass(h: _Hits) -> np.ndarray:
    """Patches mixing c1 and c2, with fine blade noise."""
    t = fbm(h.pl, 0.5, 3, 31)
    return _mix(h.c1, h.c2, t) * (0.75 + 0.5 * value_noise(h.pl, 12.0, 33))[:, None]


def _sign(h: _Hits) -> np.ndarray:
    """A round sign (radius prm[0]) facing +y: a c2 border (and bar if prm[1] > 0.5) on c1; grey back."""
    x, z, prm, grain = h.x, h.z, h.prm, h.grain
    r = np.sqrt(x * x + z * z)
    front = h.nl[:, 1] > 0.5
    border = r > prm[:, 0] * 0.78
    bar = (prm[:, 1] > 0.5) & (np.abs(z) < prm[:, 0] * 0.15) & (np.abs(x) < prm[:, 0] * 0.55)
    col = np.where((border | bar)[:, None], h.c2, h.c1) * (0.92 + 0.16 * grain[:, None])
    return np.where(front[:, None], col, np.array([0.55, 0.56, 0.58]) + 0.1 * grain[:, None])


def _signal(h: _Hits) -> np.ndarray:
    """A traffic light facing +y: red, amber and green lamps, the one numbered prm[0] lit."""
    x, z = h.x, h.z
    front = h.nl[:, 1] > 0.5
    lit = h.prm[:, 0]
    col = h.c1 + 0.04 * h.grain[:, None]
    for k, (lamp, colour) in enumerate(((1, (1.0, 0.1, 0.05)), (0, (1.0, 0.7, 0.0)), (-1, (0.1, 1.0, 0.3)))):
        d = np.sqrt(x * x + (z - lamp * 0.28) ** 2)
        on = lit == k
        lamp_col = np.where(on[:, None], np.array(colour), np.array(colour) * 0.25)
        col = np.where((front & (d < 0.1))[:, None], lamp_col, col)
    return col


def _car(h: _Hits) -> np.ndarray:
    """Body paint, dark windows on the sides above height prm[0]."""
    glass = (h.z > h.prm[:, 0]) & ~h.up
    col = h.c1 * (0.9 + 0.2 * value_noise(h.pl, 2.0, 41))[:, None]
    return np.where(glass[:, None], np.array([0.12, 0.14, 0.18]) + 0.1 * h.grain[:, None], col)


def _lamp(h: _Hits) -> np.ndarray:
    """A street lamp: c2 on its downward faces (the light), c1 elsewhere."""
    down = h.nl[:, 2] < -0.5
    return np.where(down[:, None], h.c2, h.c1 + 0.05 * h.grain[:, None])


def _plain(h: _Hits, amount: float) -> np.ndarray:
    """Colour c1 with mild noise of relative ``amount``."""
    return h.c1 * (1 - amount / 2 + amount * fbm(h.pl, 1.5, 2, 51))[:, None] + 0.04 * h.grain[:, None]


# the albedo of each material kind
_ALBEDO: dict[int, Callable[[_Hits], np.ndarray]] = {
    ASPHALT: _asphalt,
    CROSSWALK: _crosswalk,
    PAVING: _paving,
    FACADE: _facade,
    ROOF: _roof,
    BARK: _bark,
    FOLIAGE: _foliage,
    GRASS: _grass,
    SIGN: _sign,
    SIGNAL: _signal,
    CAR: _car,
    LAMP: _lamp,
    METAL: partial(_plain, amount=0.12),
    CURB: partial(_plain, amount=0.25),
    PLAIN: partial(_plain, amount=0.3),
}


def albedo(
    kind: int, pl: np.ndarray, nl: np.ndarray, c1: np.ndarray, c2: np.ndarray, prm: np.ndarray, seed: np.ndarray
) -> np.ndarray:
    """Albedo (N, 3) in [0, 1] of N hits on objects of one material ``kind``.

    pl, nl: hit points and normals (N, 3) in the object's local frame; c1, c2 (N, 3) colours;
    prm (N, 4) parameters; seed (N,) int object index (decorrelates objects).
    """
    return _ALBEDO[kind](_Hits(pl, nl, c1, c2, prm, seed))


def shade_albedo(points: np.ndarray, normals: np.ndarray, obj: np.ndarray, mesh) -> np.ndarray:
    """Albedo (N, 3) of hits: street-frame points/normals (N, 3) on objects ``obj`` (N,) of ``mesh``."""
    out = np.zeros((len(points), 3), np.float32)
    kinds = mesh.obj_kind[obj]
    fr = mesh.obj_frame[obj]
    c, s = np.cos(fr[:, 0]), np.sin(fr[:, 0])
    d = points - fr[:, 1:4]
    pl = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    nl = np.stack([c * normals[:, 0] + s * normals[:, 1], -s * normals[:, 0] + c * normals[:, 1], normals[:, 2]], 1)
    for k in np.unique(kinds):
        m = kinds == k
        o = obj[m]
        out[m] = albedo(int(k), pl[m], nl[m], mesh.obj_c1[o], mesh.obj_c2[o], mesh.obj_params[o], o)
    return np.clip(out, 0.0, 1.0)
