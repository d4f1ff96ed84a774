"""The snapseg dataset folder: typed records, a validating reader and an atomic writer.

Layout (all paths inside records are relative to the dataset root and may not leave it, except a point
file and its class map, which may be absolute: ``snapseg import points`` leaves files outside the dataset)::

    DATASET/
      dataset.json                 {"format": "snapseg.dataset", "version": 1, "name", "splits": {...}}
      segments/<segment>/segment.json   one mapping segment: views, tiles, aerial, points
      queries.jsonl                one query record per line (image + GT pose + its segment/tile)
      rasters/<segment>/<tile>.npz ground-truth rasters (written by `snapseg rasterize --data`)

See docs/format.md for every field. Errors raise :class:`InputError` naming the file and field.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from snapseg.geo.cameras import MODELS, Camera
from snapseg.geo.geometry import Pose3, is_rotation
from snapseg.geo.georef import Georef, parse_georef
from snapseg.geo.tiles import Tile
from snapseg.infra.atomic import read_json, write_json, write_jsonl
from snapseg.infra.errors import InputError

from .classes import class_map_names

FORMAT = "snapseg.dataset"
VERSION = 1
PLATFORMS = ("car", "backpack")
SPLITS = ("train", "val", "test")
POINT_KINDS = ("lidar", "sfm")


# --------------------------------------------------------------------------------------------
# records
# --------------------------------------------------------------------------------------------
@dataclass
class CameraSpec:
    """Intrinsics in the corner pixel convention (see snapseg.geo.cameras)."""

    model: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: list[float] = field(default_factory=list)
    max_fov_deg: float | None = None

    def to_camera(self, dtype: torch.dtype = torch.float32) -> Camera:
        return Camera.create(
            self.model,
            self.width,
            self.height,
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.dist or None,
            self.max_fov_deg,
            dtype=dtype,
        )

    def to_dict(self) -> dict:
        d = {
            "model": self.model,
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "dist": list(self.dist),
        }
        if self.max_fov_deg is not None:
            d["max_fov_deg"] = self.max_fov_deg
        return d


@dataclass
class View:
    """One posed image. ``world_T_cam`` is a 4x4 float64 array (OpenCV camera axes)."""

    id: str
    image: str
    camera: CameraSpec
    world_T_cam: np.ndarray
    time: float  # capture time, seconds since the Unix epoch
    platform: str  # "car" or "backpack"
    sequence: str
    capture: str = ""
    class_image: str | None = None
    depth_image: str | None = None

    def pose(self, dtype: torch.dtype = torch.float32) -> Pose3:
        return Pose3.from_matrix(torch.as_tensor(self.world_T_cam, dtype=dtype))

    def to_dict(self) -> dict:
        d = {
            "id": self.id,
            "image": self.image,
            "camera": self.camera.to_dict(),
            "world_T_cam": np.asarray(self.world_T_cam, np.float64).tolist(),
            "time": self.time,
            "platform": self.platform,
            "sequence": self.sequence,
            "capture": self.capture,
        }
        if self.class_image:
            d["class_image"] = self.class_image
        if self.depth_image:
            d["depth_image"] = self.depth_image
        return d


@dataclass
class TileRecord:
    id: str
    tile: Tile

    def to_dict(self) -> dict:
        t = self.tile
        d = {"id": self.id, "center": [t.cx, t.cy], "yaw": t.yaw, "length": t.length, "width": t.width, "cell": t.cell}
        if t.z_min is not None or t.z_max is not None:
            d["z_range"] = [t.z_min, t.z_max]
        return d


@dataclass
class Aerial:
    """A north-up orthophoto: pixel (col, row) covers world x in [x0 + col*gsd, x0 + (col+1)*gsd) and
    y in (y0 - (row+1)*gsd, y0 - row*gsd]; ``origin`` = (x0, y0) is the top-left corner."""

    id: str
    image: str
    origin: tuple[float, float]
    gsd: float
    time: float = 0.0

    def to_dict(self) -> dict:
        return {"id": self.id, "image": self.image, "origin": list(self.origin), "gsd": self.gsd, "time": self.time}


@dataclass
class PointCloud:
    """Labelled points: PLY with an integer attribute ``label_attribute`` or NPZ with xyz + labels.
    ``class_map``: a registered class-map name (snapseg.data.classes) or a .json path. ``file`` and a .json
    ``class_map`` are relative to the dataset root, or absolute for files outside the dataset."""

    id: str
    file: str
    kind: str = "lidar"
    class_map: str = "snapseg"
    label_attribute: str = "labels"

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "file": self.file,
            "kind": self.kind,
            "class_map": self.class_map,
            "label_attribute": self.label_attribute,
        }


@dataclass
class Segment:
    id: str
    split: str
    views: list[View]
    tiles: list[TileRecord]
    aerial: list[Aerial] = field(default_factory=list)
    points: list[PointCloud] = field(default_factory=list)
    meta: dict = field(default_factory=dict)

    def tile(self, tile_id: str) -> TileRecord:
        for t in self.tiles:
            if t.id == tile_id:
                return t
        raise KeyError(tile_id)

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "split": self.split,
            "views": [v.to_dict() for v in self.views],
            "tiles": [t.to_dict() for t in self.tiles],
            "aerial": [a.to_dict() for a in self.aerial],
            "points": [p.to_dict() for p in self.points],
            "meta": self.meta,
        }


@dataclass
class Query:
    """A query image with its ground-truth pose, paired with a segment and one of its tiles."""

    id: str
    segment: str
    tile: str
    view: View

    def to_dict(self) -> dict:
        return {"id": self.id, "segment": self.segment, "tile": self.tile, "view": self.view.to_dict()}


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------
class RecordContext:
    """Field access with errors that name the file and the field path."""

    def __init__(self, file: Path, root: Path, check_files: bool):
        self.file, self.root, self.check_files = file, root, check_files

    def fail(self, where: str, problem: str):
        raise InputError(self.file, f"{where}: {problem}")

    def get(self, d: Any, key: str, where: str, typ, optional: bool = False, default=None):
        if not isinstance(d, dict):
            self.fail(where, "expected an object")
        if key not in d or d[key] is None:
            if optional:
                return default
            self.fail(f"{where}.{key}", "missing field")
        v = d[key]
        types = typ if isinstance(typ, tuple) else (typ,)
        if float in types and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if isinstance(v, bool) and bool not in types or not isinstance(v, types):
            names = "/".join(t.__name__ for t in types)
            self.fail(f"{where}.{key}", f"expected {names}, got {type(v).__name__}")
        if isinstance(v, float) and not math.isfinite(v):
            self.fail(f"{where}.{key}", f"must be finite, got {v}")
        return v

    def numbers(self, d: dict, key: str, where: str, n: int | None = None, optional=False) -> list[float] | None:
        v = self.get(d, key, where, list, optional=optional)
        if v is None:
            return None
        if n is not None and len(v) != n:
            self.fail(f"{where}.{key}", f"expected {n} numbers, got {len(v)}")
        out = []
        for x in v:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                self.fail(f"{where}.{key}", f"expected numbers, got {type(x).__name__}")
            if not math.isfinite(x):
                self.fail(f"{where}.{key}", f"must be finite, got {x}")
            out.append(float(x))
        return out

    def path(self, d: dict, key: str, where: str, optional: bool = False, absolute: bool = False) -> str | None:
        """A dataset-relative file path; ``absolute``: an absolute path (a file outside the dataset) is kept."""
        rel = self.get(d, key, where, str, optional=optional)
        if rel is None:
            return None
        p = Path(rel)
        if absolute and p.is_absolute():
            if self.check_files and not p.is_file():
                self.fail(f"{where}.{key}", f"file {rel!r} does not exist")
            return rel
        if p.is_absolute() or ".." in p.parts:
            self.fail(f"{where}.{key}", f"path {rel!r} escapes the dataset folder")
        full = (self.root / p).resolve()
        if not full.is_relative_to(self.root.resolve()):
            self.fail(f"{where}.{key}", f"path {rel!r} escapes the dataset folder")
        if self.check_files and not full.is_file():
            self.fail(f"{where}.{key}", f"file {rel!r} does not exist")
        return rel


def _parse_camera(ctx: RecordContext, d: dict, where: str) -> CameraSpec:
    model = ctx.get(d, "model", where, str)
    if model not in MODELS:
        ctx.fail(f"{where}.model", f"unknown camera model {model!r}; expected one of {sorted(MODELS)}")
    w = ctx.get(d, "width", where, int)
    h = ctx.get(d, "height", where, int)
    if w <= 0 or h <= 0:
        ctx.fail(where, f"image size must be positive, got {w}x{h}")
    vals = {k: ctx.get(d, k, where, float) for k in ("fx", "fy", "cx", "cy")}
    if vals["fx"] <= 0 or vals["fy"] <= 0:
        ctx.fail(where, "focal lengths fx, fy must be positive")
    dist = ctx.numbers(d, "dist", where, optional=True) or [0.0] * MODELS[model]
    if len(dist) != MODELS[model]:
        ctx.fail(f"{where}.dist", f"{model} needs {MODELS[model]} coefficients, got {len(dist)}")
    fov = ctx.get(d, "max_fov_deg", where, float, optional=True)
    if fov is not None and not 0 < fov < 180:
        ctx.fail(f"{where}.max_fov_deg", f"must be in (0, 180), got {fov}")
    return CameraSpec(model, w, h, **vals, dist=dist, max_fov_deg=fov)


def _parse_pose(ctx: RecordContext, d: dict, key: str, where: str) -> np.ndarray:
    rows = ctx.get(d, key, where, list)
    if len(rows) not in (3, 4) or not all(isinstance(r, list) and len(r) == 4 for r in rows):
        ctx.fail(f"{where}.{key}", "expected a 4x4 (or 3x4) matrix as nested lists")
    m = np.eye(4)
    for i, r in enumerate(rows):
        m[i] = ctx.numbers({f"{key}[{i}]": r}, f"{key}[{i}]", where, 4)
    if not np.allclose(m[3], [0, 0, 0, 1]):
        ctx.fail(f"{where}.{key}", "last row must be [0, 0, 0, 1]")
    if not is_rotation(m[:3, :3], tol=1e-3):
        ctx.fail(f"{where}.{key}", "rotation part is not orthonormal with determinant +1")
    return m


def parse_view(ctx: RecordContext, d: dict, where: str) -> View:
    vid = ctx.get(d, "id", where, str)
    where = f"{where}[{vid}]"
    platform = ctx.get(d, "platform", where, str)
    if platform not in PLATFORMS:
        ctx.fail(f"{where}.platform", f"must be one of {PLATFORMS}, got {platform!r}")
    return View(
        id=vid,
        image=ctx.path(d, "image", where),
        camera=_parse_camera(ctx, ctx.get(d, "camera", where, dict), f"{where}.camera"),
        world_T_cam=_parse_pose(ctx, d, "world_T_cam", where),
        time=ctx.get(d, "time", where, float),
        platform=platform,
        sequence=ctx.get(d, "sequence", where, str),
        capture=ctx.get(d, "capture", where, str, optional=True, default=""),
        class_image=ctx.path(d, "class_image", where, optional=True),
        depth_image=ctx.path(d, "depth_image", where, optional=True),
    )


def _parse_tile(ctx: RecordContext, d: dict, where: str) -> TileRecord:
    tid = ctx.get(d, "id", where, str)
    where = f"{where}[{tid}]"
    _check_name(ctx, tid, f"{where}.id")
    cx, cy = ctx.numbers(d, "center", where, 2)
    z = ctx.get(d, "z_range", where, list, optional=True) or [None, None]
    if len(z) != 2:
        ctx.fail(f"{where}.z_range", f"expected [z_min, z_max] (numbers or null), got {len(z)} entries")
    z = [None if v is None else ctx.get({"z_range": v}, "z_range", where, float) for v in z]
    try:
        tile = Tile(
            cx,
            cy,
            ctx.get(d, "yaw", where, float),
            ctx.get(d, "length", where, float),
            ctx.get(d, "width", where, float),
            ctx.get(d, "cell", where, float),
            z[0],
            z[1],
        )
    except ValueError as e:
        ctx.fail(where, str(e))
    return TileRecord(tid, tile)


def _parse_aerial(ctx: RecordContext, d: dict, where: str) -> Aerial:
    aid = ctx.get(d, "id", where, str)
    where = f"{where}[{aid}]"
    gsd = ctx.get(d, "gsd", where, float)
    if gsd <= 0:
        ctx.fail(f"{where}.gsd", f"must be positive, got {gsd}")
    return Aerial(
        aid,
        ctx.path(d, "image", where),
        tuple(ctx.numbers(d, "origin", where, 2)),
        gsd,
        ctx.get(d, "time", where, float, optional=True, default=0.0),
    )


def parse_points(ctx: RecordContext, d: dict, where: str) -> PointCloud:
    pid = ctx.get(d, "id", where, str)
    where = f"{where}[{pid}]"
    kind = ctx.get(d, "kind", where, str, optional=True, default="lidar")
    if kind not in POINT_KINDS:
        ctx.fail(f"{where}.kind", f"must be one of {POINT_KINDS}, got {kind!r}")
    cmap = ctx.get(d, "class_map", where, str, optional=True, default="snapseg")
    if cmap not in class_map_names():
        if not cmap.endswith(".json"):
            ctx.fail(
                f"{where}.class_map",
                f"unknown class map {cmap!r}; expected one of "
                f"{', '.join(class_map_names())} or a .json file in the dataset folder",
            )
        ctx.path(d, "class_map", where, absolute=True)
    return PointCloud(
        pid,
        ctx.path(d, "file", where, absolute=True),
        kind,
        cmap,
        ctx.get(d, "label_attribute", where, str, optional=True, default="labels"),
    )


def _check_name(ctx: RecordContext, name: str, where: str) -> None:
    """Segment and tile ids name folders and files (segments/<id>/, rasters/<seg>/<tile>.npz)."""
    if name in ("", ".", "..") or "/" in name or "\\" in name:
        ctx.fail(where, f"id {name!r} must be a plain file name (no path separators, not '.' or '..')")


def check_unique(ctx: RecordContext, ids: Iterable[str], what: str):
    seen = set()
    for i in ids:
        if i in seen:
            ctx.fail(what, f"duplicate id {i!r}")
        seen.add(i)


# --------------------------------------------------------------------------------------------
# reader
# --------------------------------------------------------------------------------------------
class DatasetReader:
    """Validating reader of a dataset folder. Segments are parsed lazily and cached.

    ``check_files``: also check that every referenced file exists (default True).
    """

    def __init__(self, root: str | Path, check_files: bool = True):
        self.root = Path(root)
        self.check_files = check_files
        meta_path = self.root / "dataset.json"
        if not self.root.is_dir():
            raise InputError(self.root, "dataset folder does not exist")
        meta = read_json(meta_path)
        ctx = RecordContext(meta_path, self.root, check_files)
        fmt = ctx.get(meta, "format", "dataset", str)
        if fmt != FORMAT:
            ctx.fail("dataset.format", f"expected {FORMAT!r}, got {fmt!r}")
        version = ctx.get(meta, "version", "dataset", int)
        if version != VERSION:
            ctx.fail("dataset.version", f"unknown version {version}; this snapseg reads version {VERSION}")
        self.name = ctx.get(meta, "name", "dataset", str, optional=True, default=self.root.name)
        splits = ctx.get(meta, "splits", "dataset", dict)
        self.splits: dict[str, list[str]] = {}
        for s, ids in splits.items():
            if s not in SPLITS:
                ctx.fail("dataset.splits", f"unknown split {s!r}; expected {SPLITS}")
            if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
                ctx.fail(f"dataset.splits.{s}", "expected a list of segment ids")
            for i in ids:
                _check_name(ctx, i, f"dataset.splits.{s}")
            self.splits[s] = list(ids)
        check_unique(ctx, [i for ids in self.splits.values() for i in ids], "dataset.splits")
        self.georef: Georef = parse_georef(meta, meta_path)
        self.meta = meta
        self._segments: dict[str, Segment] = {}
        self._queries: list[Query] | None = None

    @property
    def segment_ids(self) -> list[str]:
        return [i for s in SPLITS for i in self.splits.get(s, [])]

    def split_of(self, segment_id: str) -> str:
        for s, ids in self.splits.items():
            if segment_id in ids:
                return s
        raise KeyError(segment_id)

    def path(self, rel: str) -> Path:
        return self.root / rel

    def segment(self, segment_id: str) -> Segment:
        if segment_id not in self._segments:
            self._segments[segment_id] = self._parse_segment(segment_id)
        return self._segments[segment_id]

    def segments(self, split: str | None = None) -> list[Segment]:
        ids = self.segment_ids if split is None else self.splits.get(split, [])
        return [self.segment(i) for i in ids]

    def _parse_segment(self, sid: str) -> Segment:
        path = self.root / "segments" / sid / "segment.json"
        d = read_json(path)
        ctx = RecordContext(path, self.root, self.check_files)
        if ctx.get(d, "id", "segment", str) != sid:
            ctx.fail("segment.id", f"does not match its folder name {sid!r}")
        views = [parse_view(ctx, v, f"views[{i}]") for i, v in enumerate(ctx.get(d, "views", "segment", list))]
        tiles = [_parse_tile(ctx, t, f"tiles[{i}]") for i, t in enumerate(ctx.get(d, "tiles", "segment", list))]
        aerial = [
            _parse_aerial(ctx, a, f"aerial[{i}]")
            for i, a in enumerate(ctx.get(d, "aerial", "segment", list, optional=True, default=[]))
        ]
        points = [
            parse_points(ctx, p, f"points[{i}]")
            for i, p in enumerate(ctx.get(d, "points", "segment", list, optional=True, default=[]))
        ]
        for what, items in (("views", views), ("tiles", tiles), ("aerial", aerial), ("points", points)):
            check_unique(ctx, [x.id for x in items], what)
        if not tiles:
            ctx.fail("tiles", "a segment needs at least one tile")
        split = ctx.get(d, "split", "segment", str, optional=True, default=self.split_of(sid))
        if split != self.split_of(sid):
            ctx.fail("segment.split", f"{split!r} differs from dataset.json, which lists it in {self.split_of(sid)!r}")
        return Segment(
            sid, split, views, tiles, aerial, points, ctx.get(d, "meta", "segment", dict, optional=True, default={})
        )

    def queries(self) -> list[Query]:
        if self._queries is None:
            self._queries = self._parse_queries()
        return self._queries

    def _parse_queries(self) -> list[Query]:
        path = self.root / "queries.jsonl"
        if not path.exists():
            return []
        ctx = RecordContext(path, self.root, self.check_files)
        out = []
        try:
            lines = path.read_text().splitlines()
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(path, f"cannot read: {e}") from None
        for n, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                d = json.loads(line)
            except json.JSONDecodeError as e:
                raise InputError(path, f"line {n}: not valid JSON: {e.msg}") from None
            where = f"line {n}"
            q = Query(
                ctx.get(d, "id", where, str),
                ctx.get(d, "segment", where, str),
                ctx.get(d, "tile", where, str),
                parse_view(ctx, ctx.get(d, "view", where, dict), f"{where}.view"),
            )
            if q.segment not in self.segment_ids:
                ctx.fail(f"{where}.segment", f"unknown segment {q.segment!r}")
            out.append(q)
        check_unique(ctx, [q.id for q in out], "queries")
        return out

    def validate(self) -> None:
        """Parse every segment and query (raises InputError at the first problem)."""
        for sid in self.segment_ids:
            seg = self.segment(sid)
        for q in self.queries():
            seg = self.segment(q.segment)
            if q.tile not in {t.id for t in seg.tiles}:
                raise InputError(self.root / "queries.jsonl", f"query {q.id}: unknown tile {q.tile!r} of {q.segment}")

    def raster_path(self, segment_id: str, tile_id: str) -> Path:
        return self.root / "rasters" / segment_id / f"{tile_id}.npz"


# --------------------------------------------------------------------------------------------
# writer
# --------------------------------------------------------------------------------------------
class DatasetWriter:
    """Writes dataset metadata atomically. Images and point files are written by the caller
    (atomically, see snapseg.infra.atomic) under ``root`` before the records that reference them."""

    def __init__(self, root: str | Path, name: str | None = None):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.name = name or self.root.name

    def segment_dir(self, segment_id: str) -> Path:
        return self.root / "segments" / segment_id

    def write_segment(self, seg: Segment) -> Path:
        path = self.segment_dir(seg.id) / "segment.json"
        write_json(path, seg.to_dict())
        return path

    def write_queries(self, queries: list[Query]) -> None:
        write_jsonl(self.root / "queries.jsonl", [q.to_dict() for q in queries])

    def write_index(
        self, splits: dict[str, list[str]], extra: dict | None = None, georef: Georef | None = None
    ) -> None:
        meta = {"format": FORMAT, "version": VERSION, "name": self.name, "splits": splits}
        if georef is not None and (georef.crs is not None or any(georef.origin)):
            meta.update(georef.to_dict())
        meta.update(extra or {})
        write_json(self.root / "dataset.json", meta)
