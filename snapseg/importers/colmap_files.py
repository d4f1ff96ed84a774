"""Checks of a COLMAP model's files before pycolmap reads them.

pycolmap trusts the files: a truncated binary file or an absurd element count ends in ``IndexError:
unordered_map::at``, ``MemoryError: std::bad_alloc``, a read past the end that never stops, or a silently
wrong model. :func:`check_model` walks the files as COLMAP reads them (src/colmap/scene/reconstruction_io_binary.cc
and reconstruction_io_text.cc) and raises one InputError naming the file and the problem:

- binary (little-endian): ``cameras.bin`` u64 count, then per camera u32 id, i32 model id, u64 width, u64
  height, f64 params[the model's count]; ``rigs.bin`` (optional) u64 count, then per rig u32 id, u32 number
  of sensors, the reference sensor (i32 type, u32 id), and per other sensor i32 type, u32 id, u8 has_pose
  [f64 qw qx qy qz tx ty tz]; ``frames.bin`` (optional) u64 count, then per frame u32 id, u32 rig id, f64 qw
  qx qy qz tx ty tz, u32 number of data ids, each i32 sensor type, u32 sensor id, u64 data id; ``images.bin``
  u64 count, then per image u32 id, f64 qw qx qy qz tx ty tz, u32 camera id, a NUL-terminated name, u64
  number of 2D points, each f64 x, f64 y, u64 point3D id (2^64 - 1: none); ``points3D.bin`` u64 count, then
  per point u64 id, f64 x y z, u8 r g b, f64 error, u64 track length, each u32 image id, u32 point2D index.
  Every count is checked against the bytes left before it is used, and each file must end with its last
  record.
- text: the same records, one per line (two per image: the pose line and its 2D points line).

Both check what pycolmap would otherwise fail on later: a camera id of an image, the frame of an image, the
(image, point2D index) pairs of each track and the point3D ids the images name.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from snapseg.infra.errors import InputError

NO_POINT = 2**64 - 1  # COLMAP's kInvalidPoint3DId
SENSOR_TYPES = (0, 1)  # CAMERA, IMU (INVALID = -1 is not stored)


def model_format(path: Path) -> str:
    """ "bin" or "txt", the files COLMAP reads at ``path`` (binary when all three .bin files exist)."""
    for ext in ("bin", "txt"):
        if all((path / f"{n}.{ext}").is_file() for n in ("cameras", "images", "points3D")):
            return ext
    have = sorted(p.name for p in path.iterdir() if p.suffix in (".bin", ".txt"))
    raise InputError(
        path,
        f"incomplete COLMAP model: needs cameras, images and points3D (.bin or .txt), has {', '.join(have) or 'none'}",
    )


def _num_params() -> dict[int, tuple[str, int]]:
    """COLMAP camera model id -> (name, number of parameters), from the installed pycolmap."""
    import pycolmap  # lazy: pycolmap (0.5 s), kept off `snapseg import --help`

    out = {}
    for name, v in pycolmap.CameraModelId.__members__.items():
        if int(v) >= 0:
            out[int(v)] = (name, len(pycolmap.Camera.create_from_model_name(1, name, 1.0, 1, 1).params))
    return out


def check_model(path: Path) -> None:
    """InputError (one line, naming the file) when the model's files at ``path`` are damaged (module doc)."""
    if model_format(path) == "bin":
        _check_binary(path)
    else:
        _check_text(path)


# --------------------------------------------------------------------------------------------
# binary
# --------------------------------------------------------------------------------------------
class _Reader:
    def __init__(self, file: Path):
        self.file = file
        try:
            self.data = file.read_bytes()
        except OSError as e:
            raise InputError(file, f"cannot read: {e.strerror or e}") from None
        self.pos = 0

    def left(self) -> int:
        return len(self.data) - self.pos

    def take(self, fmt: str, what: str) -> tuple:
        n = struct.calcsize(fmt)
        if n > self.left():
            raise InputError(
                self.file, f"truncated: {what} needs {n} bytes at byte {self.pos}, the file has {len(self.data)}"
            )
        v = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += n
        return v

    def count(self, what: str, min_size: int, fmt: str = "<Q") -> int:
        """A count of records of at least ``min_size`` bytes each, checked against the bytes left."""
        (n,) = self.take(fmt, f"the number of {what}")
        if n * min_size > self.left():
            raise InputError(
                self.file,
                f"says {n} {what} at byte {self.pos - struct.calcsize(fmt)}, but the {self.left()} bytes left hold "
                f"at most {self.left() // min_size}: damaged or truncated file",
            )
        return n

    def name(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise InputError(self.file, f"truncated: {what} has no end (NUL) before the end of the file")
        raw, self.pos = self.data[self.pos : end], end + 1
        return raw.decode("utf-8", "replace")

    def end(self) -> None:
        if self.left():
            raise InputError(
                self.file, f"{self.left()} bytes after the last record at byte {self.pos}: damaged file (wrong count?)"
            )


def _check_binary(path: Path) -> None:
    cameras = _check_cameras_bin(path)
    rigs = _check_rigs_bin(path, cameras)
    image_frame = _check_frames_bin(path, rigs)
    legacy = not (path / "rigs.bin").is_file() and not (path / "frames.bin").is_file()
    images = _check_images_bin(path, cameras, image_frame, legacy)
    _check_points_bin(path, images)


def _check_cameras_bin(path: Path) -> set[int]:
    """The camera ids of cameras.bin (models known, parameters present, no id twice)."""
    params = _num_params()
    r = _Reader(path / "cameras.bin")
    cameras: set[int] = set()
    for _ in range(r.count("cameras", 24)):
        cid, model, _w, _h = r.take("<IiQQ", "a camera")
        if model not in params:
            raise InputError(r.file, f"camera {cid}: unknown camera model id {model}")
        r.take(f"<{params[model][1]}d", f"camera {cid}'s {params[model][0]} parameters")
        if cid in cameras:
            raise InputError(r.file, f"camera {cid} appears twice")
        cameras.add(cid)
    r.end()
    return cameras


def _check_rigs_bin(path: Path, cameras: set[int]) -> set[int]:
    """The rig ids of rigs.bin (COLMAP 3.12+; empty without the file)."""
    rigs: set[int] = set()
    if (path / "rigs.bin").is_file():
        r = _Reader(path / "rigs.bin")
        for _ in range(r.count("rigs", 8)):
            rid, ns = r.take("<II", "a rig")
            for k in range(ns):
                st, sid = r.take("<iI", f"sensor {k} of rig {rid}")
                if st not in SENSOR_TYPES:
                    raise InputError(r.file, f"rig {rid}: unknown sensor type {st}")
                if st == 0 and sid not in cameras:
                    raise InputError(r.file, f"rig {rid}: camera {sid} is not in cameras.bin")
                if k and r.take("<B", f"sensor {k} of rig {rid}")[0]:
                    r.take("<7d", f"the pose of sensor {k} of rig {rid}")
            rigs.add(rid)
        r.end()
    return rigs


def _check_frames_bin(path: Path, rigs: set[int]) -> dict[int, int]:
    """Image id -> frame id from frames.bin (COLMAP 3.12+; empty without the file)."""
    image_frame: dict[int, int] = {}
    if (path / "frames.bin").is_file():
        r = _Reader(path / "frames.bin")
        for _ in range(r.count("frames", 68)):
            fid, rid, *_pose, nd = r.take("<II7dI", "a frame")
            if rigs and rid not in rigs:
                raise InputError(r.file, f"frame {fid}: rig {rid} is not in rigs.bin")
            if nd * 16 > r.left():
                raise InputError(r.file, f"frame {fid}: says {nd} data ids, more than the file holds: damaged file")
            for _ in range(nd):
                st, _sid, did = r.take("<iIQ", f"a data id of frame {fid}")
                if st == 0:
                    image_frame[did] = fid
        r.end()
    return image_frame


def _check_images_bin(path: Path, cameras: set[int], image_frame: dict[int, int], legacy: bool) -> dict:
    """Image id -> the point3D ids of its 2D points, from images.bin."""
    r = _Reader(path / "images.bin")
    p2d = np.dtype([("x", "<f8"), ("y", "<f8"), ("p", "<u8")])
    images: dict[int, np.ndarray] = {}  # image id -> point3D ids of its 2D points
    for _ in range(r.count("images", 73)):
        iid, *_pose, cid = r.take("<I7dI", "an image")
        name = r.name(f"the name of image {iid}")
        what = f"image {iid} {name!r}"
        if cid not in cameras:
            raise InputError(r.file, f"{what}: camera {cid} is not in cameras.bin")
        if not legacy and iid not in image_frame:
            raise InputError(r.file, f"{what}: in no frame of frames.bin")
        if iid in images:
            raise InputError(r.file, f"image {iid} appears twice")
        n = r.count(f"2D points of {what}", 24)
        images[iid] = np.frombuffer(r.data, p2d, n, r.pos)["p"]
        r.pos += 24 * n
    r.end()
    return images


def _check_points_bin(path: Path, images: dict) -> None:
    """points3D.bin: every record within the file, and every track element naming a real 2D point."""
    r = _Reader(path / "points3D.bin")
    ids, starts, lens = [], [], []
    for _ in range(r.count("points", 51)):
        (pid, *_xyz, n) = r.take("<Q3d3BdQ", "a point")
        if n * 8 > r.left():
            raise InputError(r.file, f"point {pid}: says a track of {n} elements, more than the file holds")
        ids.append(pid)
        starts.append(r.pos)
        lens.append(n)
        r.pos += 8 * n
    r.end()
    _check_tracks(r.file, np.array(ids, np.uint64), np.array(starts, np.int64), np.array(lens, np.int64), r, images)


def _check_tracks(file: Path, pids: np.ndarray, starts: np.ndarray, lens: np.ndarray, r: _Reader, images) -> None:
    """Every track element names an image and one of its 2D points that names this point back; every point3D
    id an image names exists."""
    if len(np.unique(pids)) != len(pids):
        raise InputError(file, "a point id appears twice")
    total = int(lens.sum())
    el = np.repeat(starts, lens) + 8 * (np.arange(total) - np.repeat(np.cumsum(lens) - lens, lens))
    raw = np.frombuffer(r.data, np.uint8)
    pairs = raw[el[:, None] + np.arange(8)].copy().view("<u4").reshape(-1, 2) if total else np.zeros((0, 2), "<u4")
    owner = np.repeat(pids, lens)
    _check_pairs(file, pids, owner, pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64), images)


def _check_pairs(file: Path, pids, owner: np.ndarray, img: np.ndarray, idx: np.ndarray, images: dict) -> None:
    ids = np.array(sorted(images), np.int64)
    sizes = np.array([len(images[i]) for i in ids], np.int64)
    offsets = np.cumsum(sizes) - sizes
    flat = np.concatenate([images[i] for i in ids]) if len(ids) else np.zeros(0, np.uint64)
    k = np.clip(np.searchsorted(ids, img), 0, max(len(ids) - 1, 0))
    known = (ids[k] == img) if len(ids) else np.zeros(len(img), bool)
    bad = np.nonzero(~known)[0]
    if len(bad):
        raise InputError(file, f"point {owner[bad[0]]}: its track names image {img[bad[0]]}, which is not in the model")
    bad = np.nonzero(idx >= sizes[k])[0]
    if len(bad):
        j = bad[0]
        raise InputError(
            file, f"point {owner[j]}: its track names 2D point {idx[j]} of image {img[j]}, which has {sizes[k[j]]}"
        )
    back = flat[offsets[k] + idx] if len(idx) else flat[:0]
    bad = np.nonzero(back != owner.astype(np.uint64))[0]
    if len(bad):
        j = bad[0]
        raise InputError(
            file, f"point {owner[j]}: 2D point {idx[j]} of image {img[j]} names point {back[j]}, not this one"
        )
    named = np.unique(flat[flat != NO_POINT])
    missing = np.setdiff1d(named, pids.astype(np.uint64))
    if len(missing):
        raise InputError(file, f"point {missing[0]} is named by an image but is not in the file")


# --------------------------------------------------------------------------------------------
# text
# --------------------------------------------------------------------------------------------
def _lines(file: Path) -> list[str]:
    try:
        return file.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as e:
        raise InputError(file, f"cannot read: {e.strerror or e}") from None


def _data(lines: list[str]):
    for n, line in enumerate(lines, 1):
        s = line.strip()
        if s and not s.startswith("#"):
            yield n, s.split()


def _nums(file: Path, n: int, fields: list[str], kinds: str, what: str) -> list:
    try:
        return [int(f) if k == "i" else float(f) for f, k in zip(fields, kinds, strict=True)]
    except ValueError:
        raise InputError(file, f"line {n}: {what}: expected numbers, got {' '.join(fields)!r}") from None


def _check_pose(file: Path, n: int, pose: list[float], what: str) -> None:
    """A pose QW QX QY QZ TX TY TZ that cannot be one (zero or non-finite quaternion, non-finite translation)."""
    q = np.array(pose[:4])
    if not np.isfinite(pose).all() or not np.linalg.norm(q) > 1e-9:
        raise InputError(
            file,
            f"line {n}: {what}: its pose ({' '.join(f'{v:g}' for v in pose)}) cannot be a pose (zero or non-finite)",
        )


def _check_text(path: Path) -> None:
    cameras = _check_cameras_txt(path)
    image_frame = _check_frames_txt(path)
    legacy = not (path / "rigs.txt").is_file() and not (path / "frames.txt").is_file()
    images = _check_images_txt(path, cameras, image_frame, legacy)
    _check_points_txt(path, images)


def _check_cameras_txt(path: Path) -> set[int]:
    """The camera ids of cameras.txt (models known, parameter counts right)."""
    params = {name: k for name, k in _num_params().values()}
    f = path / "cameras.txt"
    cameras: set[int] = set()
    for n, x in _data(_lines(f)):
        if len(x) < 4:
            raise InputError(f, f"line {n}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {' '.join(x)!r}")
        cid = _nums(f, n, [x[0], x[2], x[3]], "iii", "camera id, width, height")[0]
        if x[1] not in params:
            raise InputError(f, f"line {n}: camera {cid}: unknown camera model {x[1]!r}")
        if len(x) - 4 != params[x[1]]:
            raise InputError(f, f"line {n}: camera {cid}: {x[1]} needs {params[x[1]]} parameters, got {len(x) - 4}")
        _nums(f, n, x[4:], "f" * (len(x) - 4), f"camera {cid}'s parameters")
        cameras.add(cid)
    return cameras


def _check_frames_txt(path: Path) -> set[int]:
    """The image ids that frames.txt puts in a frame (COLMAP 3.12+; empty without the file)."""
    image_frame: set[int] = set()
    if (path / "frames.txt").is_file():
        f = path / "frames.txt"
        for n, x in _data(_lines(f)):
            head = (
                _nums(f, n, x[:10], "ii" + "f" * 7 + "i", "FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS")
                if len(x) >= 10
                else []
            )
            if not head or len(x) != 10 + 3 * head[-1]:
                raise InputError(
                    f, f"line {n}: expected FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS (TYPE ID DATA)..."
                )
            ids = [int(x[12 + 3 * j]) for j in range(head[-1]) if x[10 + 3 * j] == "CAMERA" and x[12 + 3 * j].isdigit()]
            _check_pose(f, n, head[2:9], f"frame {head[0]} (image id {', '.join(map(str, ids)) or 'none'})")
            image_frame.update(ids)
    return image_frame


def _check_images_txt(path: Path, cameras: set[int], image_frame: set[int], legacy: bool) -> dict:
    """Image id -> the point3D ids of its 2D points, from images.txt (two lines per image)."""
    f = path / "images.txt"
    lines = _lines(f)
    images: dict[int, np.ndarray] = {}
    n = 0
    while n < len(lines):
        s = lines[n].strip()
        n += 1
        if not s or s.startswith("#"):
            continue
        x = s.split()
        if len(x) != 10:
            raise InputError(f, f"line {n}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {s[:80]!r}")
        iid, *pose, cid = _nums(f, n, x[:9], "i" + "f" * 7 + "i", "image id, pose, camera id")
        what = f"line {n}: image {iid} {x[9]!r}"
        if legacy:  # with frames.txt the image's pose is its frame's
            _check_pose(f, n, pose, f"image {iid} {x[9]!r}")
        if cid not in cameras:
            raise InputError(f, f"{what}: camera {cid} is not in cameras.txt")
        if not legacy and iid not in image_frame:
            raise InputError(f, f"{what}: in no frame of frames.txt")
        if n >= len(lines):
            raise InputError(f, f"{what}: its line of 2D points is missing (truncated file?)")
        pts = lines[n].split()
        n += 1
        if len(pts) % 3:
            raise InputError(f, f"line {n}: the 2D points of image {iid} are not (X Y POINT3D_ID) triples")
        v = _nums(f, n, pts, "ffi" * (len(pts) // 3), f"the 2D points of image {iid}")
        p = np.array(v[2::3], np.int64)
        images[iid] = np.where(p < 0, NO_POINT, p).astype(np.uint64)
    return images


def _check_points_txt(path: Path, images: dict) -> None:
    """points3D.txt: every line well formed, ids unique, every track element naming a real 2D point."""
    f = path / "points3D.txt"
    all_ids, owner, img, idx = [], [], [], []
    for n, x in _data(_lines(f)):
        if len(x) < 8 or (len(x) - 8) % 2:
            raise InputError(f, f"line {n}: expected POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...")
        v = _nums(f, n, x, "ifffiiif" + "i" * (len(x) - 8), "point")
        all_ids.append(v[0])
        owner += [v[0]] * ((len(x) - 8) // 2)
        img += v[8::2]
        idx += v[9::2]
    all_ids = np.array(all_ids, np.uint64)
    if len(np.unique(all_ids)) != len(all_ids):
        raise InputError(f, "a point id appears twice")
    _check_pairs(f, all_ids, np.array(owner, np.uint64), np.array(img, np.int64), np.array(idx, np.int64), images)
