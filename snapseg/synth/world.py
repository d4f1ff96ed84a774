"""The procedural street: one stretch of road with everything along it, in the street frame.

Street frame: x along the street (the stretch spans x in [-HALF_LENGTH, HALF_LENGTH]), y to the left,
z up, road surface at z = 0. Across the street (per side s = +1 left, -1 right): road |y| < hw,
curb, raised sidewalk (optionally with a grass strip), then lots with buildings, yards, fences and
trees. A cross street (intersection) or a mid-block crossing gives zebra crosswalks and traffic lights.
The static layout is drawn once per segment; :func:`capture_mesh` adds what changes between captures
(parked cars, clutter, some signs, seasonal foliage).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from snapseg.data.classes import CLASS_IDS

from . import textures as T
from .meshes import Material, Mesh, MeshBuilder

HALF_LENGTH = 60.0  # the stretch spans x in [-60, 60] m
DEPTH = 45.0  # lots reach |y| = 45 m

# class ids (snapseg 0-9 and the synthetic extras, see classes.SYNTH_EXTRA_IDS)
ROAD, SIDEWALK, CROSSWALK, BUILDING, TREE = (
    CLASS_IDS[c] for c in ("road", "sidewalk", "crosswalk", "building", "tree")
)
FENCE, POLE, STREET_LIGHT, TRAFFIC_SIGN, TRAFFIC_LIGHT = (
    CLASS_IDS[c] for c in ("fence", "pole", "street_light", "traffic_sign", "traffic_light")
)
CAR, TERRAIN, CURB, CLUTTER, OTHER = 10, 11, 12, 13, 14

WALLS = [
    (0.85, 0.8, 0.7),
    (0.75, 0.72, 0.68),
    (0.6, 0.35, 0.28),
    (0.9, 0.88, 0.82),
    (0.55, 0.6, 0.65),
    (0.8, 0.65, 0.45),
    (0.45, 0.45, 0.48),
    (0.7, 0.55, 0.5),
    (0.88, 0.78, 0.6),
    (0.5, 0.55, 0.45),
]
GLASS = [(0.2, 0.28, 0.35), (0.25, 0.3, 0.3), (0.3, 0.33, 0.4), (0.15, 0.2, 0.25)]
ROOFS = [(0.55, 0.25, 0.2), (0.35, 0.35, 0.38), (0.45, 0.3, 0.25), (0.25, 0.28, 0.3)]
CAR_PAINT = [
    (0.7, 0.05, 0.05),
    (0.05, 0.1, 0.4),
    (0.9, 0.9, 0.9),
    (0.1, 0.1, 0.1),
    (0.5, 0.5, 0.55),
    (0.2, 0.4, 0.2),
    (0.8, 0.6, 0.1),
    (0.3, 0.5, 0.7),
]
SIGN_STYLES = [  # (face colour, border colour, shape resolution 3/4/8/32)
    ((0.95, 0.95, 0.95), (0.8, 0.05, 0.05), 3),
    ((0.8, 0.05, 0.05), (0.95, 0.95, 0.95), 8),
    ((0.1, 0.25, 0.7), (0.95, 0.95, 0.95), 32),
    ((0.95, 0.8, 0.1), (0.1, 0.1, 0.1), 4),
    ((0.9, 0.9, 0.9), (0.8, 0.05, 0.05), 32),
    ((0.1, 0.5, 0.25), (0.95, 0.95, 0.95), 4),
]
SPECIES = {  # name: (summer crown, second crown colour)
    "round": ((0.2, 0.42, 0.12), (0.1, 0.28, 0.06)),
    "conifer": ((0.08, 0.25, 0.1), (0.05, 0.15, 0.06)),
    "column": ((0.28, 0.45, 0.15), (0.15, 0.3, 0.08)),
    "cluster": ((0.25, 0.38, 0.1), (0.12, 0.25, 0.05)),
}
AUTUMN = [(0.8, 0.45, 0.1), (0.85, 0.7, 0.15), (0.7, 0.2, 0.08)]


def _col(rng: np.random.Generator, base, jitter: float = 0.06) -> tuple[float, float, float]:
    """``base`` with an independent random offset per channel."""
    return tuple(float(np.clip(c + rng.uniform(-jitter, jitter), 0, 1)) for c in base)


def _grey(rng: np.random.Generator, base, jitter: float = 0.06) -> tuple[float, float, float]:
    """``base`` brighter or darker (one offset for all channels) with a faint tint."""
    d = rng.uniform(-jitter, jitter)
    return tuple(float(np.clip(c + d + rng.uniform(-0.012, 0.012), 0, 1)) for c in base)


@dataclass
class Tree:
    species: str
    x: float
    y: float
    z: float  # ground height
    trunk_h: float
    crown_r: float
    autumn: tuple[float, float, float]  # this tree's autumn colour


@dataclass
class Street:
    """Static layout of one street stretch (street frame) plus the slots that change per capture."""

    half_width: float  # road half width hw, m
    lane_width: float
    curb_height: float
    sidewalk_width: float  # curb to lot edge, m
    crossing_x: float  # x of the intersection / mid-block crossing
    cross_half_width: float  # half width of the cross street (0: mid-block crossing)
    parking_lane: bool  # a 2.2 m parking lane along each curb
    static: MeshBuilder = field(default_factory=MeshBuilder)
    trees: list[Tree] = field(default_factory=list)
    grass: list[tuple] = field(default_factory=list)  # (x0, x1, y0, y1, z_top)
    parking: list[tuple[float, float, float]] = field(default_factory=list)  # (x, y, yaw)
    clutter: list[tuple[float, float]] = field(default_factory=list)  # (x, y) on the sidewalk
    signs: list[tuple] = field(default_factory=list)  # changeable signs, see _sign

    def sidewalk_band(self) -> tuple[float, float]:
        """(|y| min, |y| max) of the walkable sidewalk (both sides)."""
        return self.half_width + 0.4, self.half_width + self.sidewalk_width - 0.4


def _x_free(x: float, blocked: list[tuple[float, float]], margin: float) -> bool:
    return all(not (a - margin <= x <= b + margin) for a, b in blocked)


def generate_street(rng: np.random.Generator) -> Street:
    """Draw the static layout of a street stretch."""
    lanes = int(rng.integers(1, 3))
    lane_w = float(rng.uniform(3.0, 3.5))
    parking_lane = bool(rng.random() < 0.8)
    hw = lanes * lane_w + (2.2 if parking_lane else 0.0)
    curb_h = float(rng.uniform(0.12, 0.18))
    sw = float(rng.uniform(3.0, 5.0))
    intersection = rng.random() < 0.7
    xi = float(rng.uniform(-20, 20))
    chw = float(rng.uniform(4.0, 6.0)) if intersection else 0.0
    st = Street(hw, lane_w, curb_h, sw, xi, chw, parking_lane)
    b = st.static
    asphalt = _grey(rng, (0.3, 0.3, 0.31), 0.07)
    road_mat = Material(T.ASPHALT, asphalt, params=(hw, lane_w, lanes, float(rng.random() < 0.4)))
    zebra = Material(T.CROSSWALK, asphalt, (0.9, 0.9, 0.88), (0.45, 0, 0, 0))

    # --- road surface and crosswalks on the main road --------------------------------------------
    if intersection:
        cws = [(xi - chw - 3.5, xi - chw - 0.5), (xi + chw + 0.5, xi + chw + 3.5)]
    else:
        cws = [(xi - 1.6, xi + 1.6)]
    road = b.new_object(ROAD, road_mat)
    xs = [-HALF_LENGTH] + [v for cw in cws for v in cw] + [HALF_LENGTH]
    for x0, x1 in zip(xs[0::2], xs[1::2]):
        b.slab(road, x0, x1, -hw, hw, -0.3, 0.0)
    for x0, x1 in cws:
        b.slab(b.new_object(CROSSWALK, zebra), x0, x1, -hw, hw, -0.3, 0.0)
    opening = (xi - chw, xi + chw) if intersection else None

    # --- per side: curb, sidewalk, grass strip, cross street -------------------------------------
    pave_mat = Material(
        T.PAVING,
        _grey(rng, (0.62, 0.6, 0.57), 0.1),
        _col(rng, (0.55, 0.42, 0.38), 0.08),
        (float(rng.uniform(0.3, 0.8)), float(rng.random() < 0.5), 0, 0),
    )
    curb_mat = Material(T.CURB, _grey(rng, (0.7, 0.7, 0.68), 0.05))
    strip = float(rng.uniform(1.0, 1.6)) if rng.random() < 0.5 else 0.0
    for s in (1, -1):
        spans = [(-HALF_LENGTH, opening[0]), (opening[1], HALF_LENGTH)] if opening else [(-HALF_LENGTH, HALF_LENGTH)]
        curb = b.new_object(CURB, curb_mat)
        walk = b.new_object(SIDEWALK, pave_mat)
        for x0, x1 in spans:
            ya, yb = sorted((s * hw, s * (hw + 0.15)))
            b.slab(curb, x0, x1, ya, yb, -0.3, curb_h)
            y0 = hw + 0.15
            if strip:
                ya, yb = sorted((s * y0, s * (y0 + strip)))
                st.grass.append((x0, x1, ya, yb, curb_h + 0.01))
                y0 += strip
            ya, yb = sorted((s * y0, s * (hw + sw)))
            b.slab(walk, x0, x1, ya, yb, -0.3, curb_h)
        if opening:  # the cross street continues away from the main road, with a zebra and sidewalks
            _cross_street(st, s, asphalt, zebra, curb_mat, pave_mat)
        _lots(st, rng, s)
    _furniture(st, rng, cws)
    return st


def _cross_street(st: Street, s: int, asphalt, zebra: Material, curb_mat: Material, pave_mat: Material) -> None:
    """The cross street of an intersection on side ``s`` (+1 left, -1 right): road, zebra, curbs, sidewalks."""
    b, hw, lane_w, curb_h, sw = st.static, st.half_width, st.lane_width, st.curb_height, st.sidewalk_width
    xi, chw = st.crossing_x, st.cross_half_width
    croad = b.new_object(
        ROAD, Material(T.ASPHALT, asphalt, params=(chw, lane_w, 1, 0.0)), yaw=math.pi / 2, origin=(xi, 0.0, 0.0)
    )
    z0, z1 = hw + 0.6, hw + 3.6
    for ya, yb in ((hw, z0), (z1, DEPTH)):
        ya, yb = sorted((s * ya, s * yb))
        b.slab(croad, xi - chw, xi + chw, ya, yb, -0.3, 0.0)
    ya, yb = sorted((s * z0, s * z1))
    b.slab(
        b.new_object(CROSSWALK, zebra, yaw=math.pi / 2, origin=(xi, 0.0, 0.0)),
        xi - chw,
        xi + chw,
        ya,
        yb,
        -0.3,
        0.0,
    )
    for sx in (-1, 1):
        xa, xb = sorted((xi + sx * chw, xi + sx * (chw + 0.15)))
        xc, xd = sorted((xi + sx * (chw + 0.15), xi + sx * (chw + sw)))
        c2 = b.new_object(CURB, curb_mat)
        ya2, yb2 = sorted((s * hw, s * DEPTH))
        b.slab(c2, xa, xb, ya2, yb2, -0.3, curb_h)
        ya3, yb3 = sorted((s * (hw + 0.15), s * DEPTH))
        b.slab(b.new_object(SIDEWALK, pave_mat), xc, xd, ya3, yb3, -0.3, curb_h)


def _lots(st: Street, rng: np.random.Generator, s: int) -> None:
    """Buildings, yards and fences along side ``s``."""
    b, hw, sw, xi, chw = st.static, st.half_width, st.sidewalk_width, st.crossing_x, st.cross_half_width
    y_lot = hw + sw
    if chw:
        ranges = [(-HALF_LENGTH, xi - chw - sw), (xi + chw + sw, HALF_LENGTH)]
    else:
        ranges = [(-HALF_LENGTH, HALF_LENGTH)]
    fence_done = False
    for x0, x1 in ranges:
        ya, yb = sorted((s * y_lot, s * DEPTH))
        st.grass.append((x0, x1, ya, yb, st.curb_height + 0.02))
        x = x0
        while x < x1 - 3:
            w = min(float(rng.uniform(8, 20)), x1 - x)
            gap = float(rng.uniform(0, 3)) if rng.random() < 0.5 else 0.0
            setback = float(rng.choice([0.0, 0.0, rng.uniform(1.5, 5.0)]))
            empty = rng.random() < 0.15 or w < 5
            if not empty:
                _building(b, rng, x + gap / 2, x + w - gap / 2, s, y_lot + setback)
            if (setback > 1.0 or empty) and w > 4 and (rng.random() < 0.7 or not fence_done):
                _fence(b, rng, x + 0.3, x + w - 0.3, s * (y_lot + 0.15), st.curb_height)
                fence_done = True
            if setback > 2.5 or empty:
                for _ in range(int(rng.integers(1, 3))):
                    tx = float(rng.uniform(x + 1.5, x + w - 1.5)) if w > 3 else x + w / 2
                    ty = s * (y_lot + float(rng.uniform(1.0, max(1.2, setback - 1.0) if not empty else 8.0)))
                    _add_tree(st, rng, tx, ty, st.curb_height)
            x += w


def _building(b: MeshBuilder, rng: np.random.Generator, x0: float, x1: float, s: int, y_front: float) -> None:
    floors = int(rng.integers(1, 8))
    floor_h = float(rng.uniform(3.0, 3.6))
    height = floors * floor_h + float(rng.uniform(0.3, 1.2))
    depth = float(rng.uniform(8, 16))
    style = int(rng.integers(0, 3))
    spacing = float(rng.uniform(2.0, 3.5))
    mat = Material(
        T.FACADE,
        _col(rng, WALLS[int(rng.integers(len(WALLS)))]),
        _col(rng, GLASS[int(rng.integers(len(GLASS)))]),
        (floor_h, spacing, float(rng.uniform(0.35, 0.6)), float(style)),
    )
    # texture frame: origin at the facade's foot, local x along the facade
    obj = b.new_object(BUILDING, mat, yaw=0.0 if s > 0 else math.pi, origin=((x0 + x1) / 2, s * y_front, 0.0))
    ya, yb = sorted((s * y_front, s * (y_front + depth)))
    b.slab(obj, x0, x1, ya, yb, 0.0, height)
    if rng.random() < 0.35 and floors >= 3:  # a setback upper storey
        inset = float(rng.uniform(1.5, 3.0))
        ya, yb = sorted((s * (y_front + inset), s * (y_front + depth)))
        b.slab(obj, x0 + 0.5, x1 - 0.5, ya, yb, height - 0.05, height + floor_h)
    elif floors <= 2 and rng.random() < 0.6:  # gable roof
        roof = b.new_object(BUILDING, Material(T.ROOF, _col(rng, ROOFS[int(rng.integers(len(ROOFS)))])))
        rise = float(rng.uniform(2.0, 4.0))
        b.prism(
            roof,
            (x1 - x0 + 0.4, depth + 0.4, rise),
            ((x0 + x1) / 2, s * (y_front + depth / 2), height + rise / 2 - 0.05),
        )
    if style != 2 and rng.random() < 0.5:  # a porch / canopy over the door
        cx = (x0 + x1) / 2
        b.slab(
            b.new_object(BUILDING, Material(T.METAL, _col(rng, (0.3, 0.3, 0.32)))),
            cx - 1.2,
            cx + 1.2,
            *sorted((s * (y_front - 0.8), s * y_front)),
            2.6,
            2.75,
        )


def _fence(b: MeshBuilder, rng: np.random.Generator, x0: float, x1: float, y: float, z: float) -> None:
    h = float(rng.uniform(1.0, 1.8))
    style = int(rng.integers(0, 3))
    colour = _col(
        rng, [(0.45, 0.3, 0.18), (0.15, 0.15, 0.15), (0.2, 0.35, 0.2), (0.75, 0.75, 0.72)][int(rng.integers(4))]
    )
    obj = b.new_object(FENCE, Material(T.METAL if style else T.PLAIN, colour))
    n_posts = max(2, int((x1 - x0) / 2.0) + 1)
    for px in np.linspace(x0, x1, n_posts):
        b.box(obj, (0.1, 0.1, h + 0.1), (px, y, z + (h + 0.1) / 2))
    if style == 0:  # solid boards
        b.box(obj, (x1 - x0, 0.04, h * 0.9), ((x0 + x1) / 2, y, z + 0.05 + h * 0.45))
    else:
        for rz in (0.2, h - 0.1):
            b.box(obj, (x1 - x0, 0.05, 0.06), ((x0 + x1) / 2, y, z + rz))
        step = 0.2 if style == 1 else 0.35
        for px in np.arange(x0 + step, x1 - step / 2, step):
            b.box(obj, (0.04 if style == 1 else 0.08, 0.04, h - 0.15), (px, y, z + 0.1 + (h - 0.15) / 2))


def _add_tree(st: Street, rng: np.random.Generator, x: float, y: float, z: float) -> None:
    species = str(rng.choice(list(SPECIES)))
    size = float(rng.uniform(0.7, 1.4))
    st.trees.append(
        Tree(
            species,
            x,
            y,
            z,
            float(rng.uniform(1.8, 3.0)) * size,
            float(rng.uniform(1.4, 2.6)) * size,
            AUTUMN[int(rng.integers(len(AUTUMN)))],
        )
    )


def _furniture(st: Street, rng: np.random.Generator, cws: list[tuple[float, float]]) -> None:
    """Street lights, poles, signs, traffic lights, sidewalk trees, parking and clutter slots, placed in this
    order (each kind keeps clear of the x ranges the earlier ones took, listed in ``blocked``)."""
    hw = st.half_width
    crossings = list(cws)
    if st.cross_half_width:
        crossings.append(
            (
                st.crossing_x - st.cross_half_width - st.sidewalk_width,
                st.crossing_x + st.cross_half_width + st.sidewalk_width,
            )
        )
    blocked = list(crossings)
    y_furn = hw + 0.5
    _traffic_lights(st, rng, cws, y_furn, blocked)
    _street_lights(st, rng, y_furn, blocked)
    _signs(st, rng, y_furn, blocked)
    _poles(st, rng, y_furn, blocked)
    _sidewalk_trees(st, rng, blocked)
    _parking_and_clutter(st, rng, crossings, blocked)


def _metal(rng: np.random.Generator, c=(0.45, 0.46, 0.48)) -> Material:
    return Material(T.METAL, _grey(rng, c, 0.08))


def _traffic_lights(
    st: Street, rng: np.random.Generator, cws: list[tuple[float, float]], y_furn: float, blocked: list
) -> None:
    """Traffic lights at every crosswalk, both sides, facing the approaching traffic."""
    b, z = st.static, st.curb_height
    for x0, x1 in cws:
        for s in (1, -1):
            xl = x0 - 0.6 if s < 0 else x1 + 0.6
            pole = b.new_object(POLE, _metal(rng, (0.3, 0.32, 0.3)))
            hl = float(rng.uniform(3.2, 4.2))
            b.cylinder(pole, 0.08, z, z + hl, xl, s * y_furn, 8)
            facing = math.pi if s < 0 else 0.0
            box = b.new_object(
                TRAFFIC_LIGHT,
                Material(T.SIGNAL, _col(rng, (0.12, 0.12, 0.1), 0.03), params=(float(rng.integers(0, 3)), 0, 0, 0)),
                yaw=facing - math.pi / 2,
                origin=(xl, s * y_furn, z + hl - 0.55),
            )
            b.box(box, (0.36, 0.3, 1.0), (xl, s * y_furn, z + hl - 0.55), yaw=facing - math.pi / 2)
            # a second head turned towards the road, visible to the side cameras
            box2 = b.new_object(
                TRAFFIC_LIGHT,
                Material(T.SIGNAL, _col(rng, (0.12, 0.12, 0.1), 0.03), params=(float(rng.integers(0, 3)), 0, 0, 0)),
                yaw=(-s * math.pi / 2) - math.pi / 2,
                origin=(xl, s * (y_furn - 0.35), z + hl - 1.8),
            )
            b.box(box2, (0.36, 0.3, 1.0), (xl, s * (y_furn - 0.35), z + hl - 1.8), yaw=(-s * math.pi / 2) - math.pi / 2)
        blocked.append((x0 - 1.5, x1 + 1.5))


def _street_lights(st: Street, rng: np.random.Generator, y_furn: float, blocked: list) -> None:
    """Street lights with arms over the road."""
    b, z = st.static, st.curb_height
    light_step = float(rng.uniform(18, 28))
    offset = float(rng.uniform(0, light_step))
    for k, xl in enumerate(np.arange(-HALF_LENGTH + offset, HALF_LENGTH, light_step)):
        if not _x_free(xl, blocked, 1.0):
            continue
        for s in (1, -1) if rng.random() < 0.4 else ((1,) if k % 2 else (-1,)):
            h = float(rng.uniform(6.5, 9.0))
            arm = float(rng.uniform(1.5, 3.0))
            pole = b.new_object(STREET_LIGHT, _metal(rng, (0.35, 0.37, 0.38)))
            b.cylinder(pole, 0.12, z, z + h, xl, s * y_furn, 10)
            b.slab(pole, xl - 0.06, xl + 0.06, *sorted((s * y_furn, s * (y_furn - arm))), z + h - 0.12, z + h)
            head = b.new_object(STREET_LIGHT, Material(T.LAMP, _col(rng, (0.4, 0.4, 0.42), 0.05), (0.95, 0.93, 0.8)))
            b.slab(
                head,
                xl - 0.35,
                xl + 0.35,
                *sorted((s * (y_furn - arm + 0.05), s * (y_furn - arm - 0.55))),
                z + h - 0.3,
                z + h - 0.05,
            )
        blocked.append((xl - 1.0, xl + 1.0))


def _signs(st: Street, rng: np.random.Generator, y_furn: float, blocked: list) -> None:
    """Traffic signs along both sidewalks, into ``st.signs`` (each capture draws which ones it shows)."""
    z = st.curb_height
    n_signs = int(rng.integers(3, 7))
    for i in range(n_signs):
        for _ in range(20):
            xs = float(rng.uniform(-HALF_LENGTH + 5, HALF_LENGTH - 5))
            if _x_free(xs, blocked, 1.0):
                break
        s = 1 if i % 2 else -1
        traffic = math.pi if s < 0 else 0.0  # facing the approaching traffic
        facing = float(rng.choice([traffic, -s * math.pi / 2, traffic - math.pi / 4]))
        st.signs.append(
            (
                xs,
                s * y_furn,
                z,
                facing,
                int(rng.integers(len(SIGN_STYLES))),
                float(rng.uniform(0.3, 0.45)),
                bool(rng.random() < 0.4),
                _col(rng, (0.55, 0.56, 0.58), 0.05),
            )
        )
        blocked.append((xs - 0.8, xs + 0.8))


def _poles(st: Street, rng: np.random.Generator, y_furn: float, blocked: list) -> None:
    """Plain poles: bollards in a row and utility poles."""
    b, hw, z = st.static, st.half_width, st.curb_height
    for i in range(int(rng.integers(3, 8))):
        xs = float(rng.uniform(-HALF_LENGTH + 3, HALF_LENGTH - 3))
        if not _x_free(xs, blocked, 0.5):
            continue
        s = 1 if rng.random() < 0.5 else -1
        pole = b.new_object(POLE, _metal(rng, [(0.45, 0.46, 0.48), (0.4, 0.28, 0.18), (0.15, 0.15, 0.15)][i % 3]))
        if i % 3 == 1:  # utility pole
            b.cylinder(pole, 0.15, z, z + float(rng.uniform(6, 9)), xs, s * y_furn, 10)
        else:  # bollards in a row
            for k in range(int(rng.integers(1, 4))):
                b.cylinder(pole, 0.09, z, z + float(rng.uniform(0.9, 1.2)), xs + 1.2 * k, s * (hw + 0.35), 8)
        blocked.append((xs - 0.5, xs + 3.0))


def _sidewalk_trees(st: Street, rng: np.random.Generator, blocked: list) -> None:
    """Trees along both sidewalks."""
    hw, z = st.half_width, st.curb_height
    for s in (1, -1):
        x = -HALF_LENGTH + float(rng.uniform(2, 8))
        while x < HALF_LENGTH - 2:
            if _x_free(x, blocked, 1.5) and rng.random() < 0.8:
                _add_tree(st, rng, x, s * (hw + 1.1), z)
            x += float(rng.uniform(7, 14))


def _parking_and_clutter(st: Street, rng: np.random.Generator, crossings: list, blocked: list) -> None:
    """Parking slots along both curbs, clutter spots near the lot edge."""
    hw = st.half_width
    if st.parking_lane:
        for s in (1, -1):
            for x in np.arange(-HALF_LENGTH + 3, HALF_LENGTH - 3, 6.0):
                if _x_free(float(x), crossings, 3.0):
                    st.parking.append((float(x), s * (hw - 1.1), 0.0 if s < 0 else math.pi))
    for s in (1, -1):
        for x in np.arange(-HALF_LENGTH + 4, HALF_LENGTH - 4, float(rng.uniform(7, 12))):
            if _x_free(float(x), blocked, 1.0):
                st.clutter.append((float(x), s * (hw + st.sidewalk_width - 0.6)))


# ---------------------------------------------------------------------------------------------
# what changes between captures
# ---------------------------------------------------------------------------------------------
SEASONS = ("winter", "spring", "summer", "autumn")


def season_of(day_of_year: int) -> str:
    return SEASONS[((day_of_year + 31) // 91) % 4]


def capture_mesh(st: Street, rng: np.random.Generator, season: str, is_map: bool) -> Mesh:
    """The street as seen in one capture: static layout + trees/grass in ``season`` + parked cars,
    clutter and signs drawn with ``rng`` (the map capture keeps every sign)."""
    b = MeshBuilder()
    gc = {
        "winter": ((0.42, 0.4, 0.3), (0.35, 0.32, 0.25)),
        "spring": ((0.35, 0.55, 0.18), (0.3, 0.45, 0.15)),
        "summer": ((0.28, 0.45, 0.14), (0.38, 0.4, 0.18)),
        "autumn": ((0.4, 0.42, 0.18), (0.5, 0.4, 0.2)),
    }[season]
    for x0, x1, y0, y1, zt in st.grass:
        b.slab(
            b.new_object(TERRAIN, Material(T.GRASS, _col(rng, gc[0], 0.03), _col(rng, gc[1], 0.03))),
            x0,
            x1,
            y0,
            y1,
            -0.3,
            zt,
        )
    for tr in st.trees:
        _tree(b, rng, tr, season)
    for x, y, yaw in st.parking:
        if rng.random() < 0.55:
            _car(b, rng, x + float(rng.uniform(-0.8, 0.8)), y, yaw)
    for x, y in st.clutter:
        if rng.random() < 0.6:
            _clutter(b, rng, x + float(rng.uniform(-1, 1)), y, st.curb_height)
    for sign in st.signs:
        if is_map or rng.random() < 0.8:
            _sign(b, *sign)
    return st.static.extend(b).finish()


def _tree(b: MeshBuilder, rng: np.random.Generator, tr: Tree, season: str) -> None:
    """One tree in ``season``: its trunk and its crown (deciduous crowns change colour)."""
    c1, c2 = SPECIES[tr.species]
    if tr.species != "conifer":
        if season == "autumn":
            c1 = tuple(0.5 * a + 0.5 * bb for a, bb in zip(c1, tr.autumn))
            c2 = tr.autumn
        elif season == "winter":
            c1, c2 = (0.33, 0.3, 0.22), (0.25, 0.22, 0.16)
        elif season == "spring":
            c1 = tuple(min(1.0, v * 1.3) for v in c1)
    trunk = b.new_object(TREE, Material(T.BARK, _col(rng, (0.3, 0.22, 0.15), 0.03)))
    r = tr.crown_r
    top = tr.z + tr.trunk_h
    b.cylinder(trunk, 0.12 + 0.04 * r, tr.z - 0.05, top + r * 0.5, tr.x, tr.y, 8)
    crown = b.new_object(TREE, Material(T.FOLIAGE, _col(rng, c1, 0.03), _col(rng, c2, 0.03)), origin=(tr.x, tr.y, top))
    if tr.species == "round":
        b.sphere(crown, (r, r, r * 0.9), (tr.x, tr.y, top + r * 0.8))
    elif tr.species == "conifer":
        b.cone(crown, r * 0.8, r * 3.0, (tr.x, tr.y, top - 0.8 + r * 1.5))
    elif tr.species == "column":
        b.sphere(crown, (r * 0.6, r * 0.6, r * 1.8), (tr.x, tr.y, top + r * 1.5))
    else:
        for dx, dy, dz, k in ((0.4, 0.0, 0.7, 0.75), (-0.35, 0.3, 0.9, 0.7), (0.0, -0.35, 1.4, 0.65)):
            b.sphere(crown, (r * k,) * 3, (tr.x + dx * r, tr.y + dy * r, top + dz * r))


def _sign(
    b: MeshBuilder, x: float, y: float, z: float, facing: float, style: int, size: float, bar: bool, pole_c
) -> None:
    """One traffic sign on its pole (an entry of ``Street.signs``)."""
    face, border, res = SIGN_STYLES[style]
    pole = b.new_object(POLE, Material(T.METAL, pole_c))
    h = 2.2 + size
    b.cylinder(pole, 0.05, z, z + h + size, x, y, 8)
    plate_obj = b.new_object(
        TRAFFIC_SIGN,
        Material(T.SIGN, face, border, (size, float(bar), 0, 0)),
        yaw=facing - math.pi / 2,
        origin=(x + 0.08 * math.cos(facing), y + 0.08 * math.sin(facing), z + h),
    )
    centre = (x + 0.08 * math.cos(facing), y + 0.08 * math.sin(facing), z + h)
    if res == 4 and style == 5:  # rectangular information sign
        b.box(plate_obj, (size * 1.8, 0.04, size * 1.2), centre, yaw=facing - math.pi / 2)
    else:
        b.plate(plate_obj, size, 0.04, centre, facing, res)


def _car(b: MeshBuilder, rng: np.random.Generator, x: float, y: float, yaw: float) -> None:
    paint = _col(rng, CAR_PAINT[int(rng.integers(len(CAR_PAINT)))], 0.05)
    length, width = float(rng.uniform(3.8, 4.8)), float(rng.uniform(1.7, 1.9))
    body = b.new_object(CAR, Material(T.CAR, paint, params=(1.05, 0, 0, 0)), yaw=yaw, origin=(x, y, 0.0))
    b.box(body, (length, width, 0.75), (x, y, 0.675), yaw=yaw)
    b.box(
        body,
        (length * 0.55, width * 0.9, 0.55),
        (x - 0.1 * length * math.cos(yaw), y - 0.1 * length * math.sin(yaw), 1.32),
        yaw=yaw,
    )
    wheels = b.new_object(CAR, Material(T.PLAIN, (0.08, 0.08, 0.08)))
    c, s = math.cos(yaw), math.sin(yaw)
    for lx in (-0.33 * length, 0.33 * length):
        for ly in (-width / 2, width / 2):
            b.plate(wheels, 0.33, 0.22, (x + c * lx - s * ly, y + s * lx + c * ly, 0.33), yaw + math.pi / 2, 12)


def _clutter(b: MeshBuilder, rng: np.random.Generator, x: float, y: float, z: float) -> None:
    kind = int(rng.integers(3))
    colour = _col(rng, [(0.2, 0.4, 0.25), (0.3, 0.3, 0.35), (0.2, 0.3, 0.6), (0.5, 0.35, 0.2)][int(rng.integers(4))])
    obj = b.new_object(CLUTTER, Material(T.PLAIN, colour))
    if kind == 0:  # bin
        b.box(obj, (0.6, 0.6, 1.1), (x, y, z + 0.55))
    elif kind == 1:  # bench
        b.box(obj, (1.8, 0.5, 0.08), (x, y, z + 0.45))
        b.box(obj, (1.8, 0.06, 0.45), (x, y + 0.22 * np.sign(y), z + 0.72))
        for dx in (-0.8, 0.8):
            b.box(obj, (0.08, 0.45, 0.45), (x + dx, y, z + 0.22))
    else:  # planter
        b.cylinder(obj, 0.45, z, z + 0.7, x, y, 12)
