"""The README's own-data walkthrough, run line by line as the README prints it (parsed from README.md, so
the doc cannot drift), on the export of the tiny synthetic city that its first lines make: an SfM model in a
scaled, rotated frame with true camera positions in a CRS, LAS files and a GeoTIFF.

Checked independently of the importers: every imported camera centre and rotation against the city's own
view records, every raster cell against the city's LiDAR rasterized on the imported tile, and the report.
"""

import glob
import json
import shlex
import time
from pathlib import Path

import numpy as np
import pytest

from helpers.readme import WALKTHROUGH, snapseg_commands
from rasterize.core import rasterize
from snapseg.app.cli import main
from snapseg.data.capture import read_capture
from snapseg.data.dataset import DatasetReader
from snapseg.data.pointio import read_points
from snapseg.data.rasters import load_raster
from snapseg.geo.tiles import Tile

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_thread")]


def _expand(argv: list[str], cwd: Path) -> list[str]:
    """Shell glob expansion, as bash does it for the README's lines."""
    out = []
    for a in argv:
        hits = sorted(glob.glob(str(cwd / a))) if any(c in a for c in "*?[") else []
        out += [str(Path(h).relative_to(cwd)) for h in hits] or [a]
    return out


@pytest.fixture(scope="module")
def walkthrough(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("walkthrough")
    commands = snapseg_commands(WALKTHROUGH)
    times = []
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        for argv in commands:
            argv = _expand(argv, cwd)
            t0 = time.perf_counter()
            rc = main(argv)
            times.append((shlex.join(argv), time.perf_counter() - t0))
            assert rc == 0, f"`snapseg {shlex.join(argv)}` exited {rc}"
    for line, s in times:
        print(f"{s:7.1f} s  snapseg {line}")
    return cwd, commands, times


def _arg(commands: list[list[str]], command: str, flag: str) -> str:
    for argv in commands:
        if argv[0] == command and flag in argv:
            return argv[argv.index(flag) + 1]
    raise AssertionError(f"no `snapseg {command} ... {flag}` line in the walkthrough")


def _folders(walkthrough):
    cwd, commands, _ = walkthrough
    city = cwd / _arg(commands, "synth", "--out")
    export = cwd / _arg(commands, "export", "--out")
    mine = next(cwd / a[a.index("--out") + 1] for a in commands if a[:2] == ["import", "colmap"])
    return city, export, mine


def _city_views(city: Path) -> dict[str, np.ndarray]:
    """The city's posed views by their export name ``<sequence>/<image file name>`` -> world_T_cam (4, 4)."""
    reader = DatasetReader(city)
    views = [v for s in reader.segments() for v in s.views] + [q.view for q in reader.queries()]
    return {f"{v.sequence}/{Path(v.image).name}": v.world_T_cam for v in views}


def test_walkthrough_recovers_the_city_poses(walkthrough):
    city, export, mine = _folders(walkthrough)
    origin_city = np.array(json.loads((export / "export.json").read_text())["origin"], np.float64)
    capture = read_capture(mine)
    origin_mine = np.array(capture.georef.origin, np.float64)
    truth = _city_views(city)
    assert {v.id for v in capture.views} <= set(truth)
    assert len(capture.views) == len(truth)
    dc, dr = [], []
    for v in capture.views:
        T = truth[v.id]
        dc.append(np.linalg.norm((v.world_T_cam[:3, 3] + origin_mine) - (T[:3, 3] + origin_city)))
        R = v.world_T_cam[:3, :3].T @ T[:3, :3]
        dr.append(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    print(f"camera centres: max {max(dc) * 100:.3f} cm; rotations: max {max(dr):.5f} deg over {len(dc)} views")
    assert max(dc) < 0.01
    assert max(dr) < 0.01


LAS_STEP = 1e-4  # the export's LAS coordinate step (m): a point moves by at most half of it


def _ambiguous_cells(xyz: np.ndarray, tile: Tile, tol: float) -> np.ndarray:
    """(rows, cols) bool: cells within one cell of a point that lies within ``tol`` metres of a cell edge (or
    of the tile's z range), where moving the point by ``tol`` may change its cell. Plain numpy, independent of
    the rasterizer."""
    c, s = np.cos(tile.yaw), np.sin(tile.yaw)
    dx, dy = xyz[:, 0] - tile.cx, xyz[:, 1] - tile.cy
    u = (c * dx + s * dy + tile.length / 2) / tile.cell
    v = (-s * dx + c * dy + tile.width / 2) / tile.cell
    rows, cols = tile.shape
    near = (np.abs(u - np.round(u)) * tile.cell < tol) | (np.abs(v - np.round(v)) * tile.cell < tol)
    for bound in (tile.z_min, tile.z_max):
        if bound is not None:
            near |= np.abs(xyz[:, 2] - bound) < tol
    inside = near & (u > -1) & (u < cols + 1) & (v > -1) & (v < rows + 1)
    mask = np.zeros((rows + 2, cols + 2), bool)  # one cell of margin on every side
    r, k = np.floor(v[inside]).astype(int) + 1, np.floor(u[inside]).astype(int) + 1
    for dr in (-1, 0, 1):
        for dk in (-1, 0, 1):
            mask[np.clip(r + dr, 0, rows + 1), np.clip(k + dk, 0, cols + 1)] = True
    return mask[1:-1, 1:-1]


def test_walkthrough_rasters_equal_the_citys(walkthrough):
    """Each imported tile's raster equals the city's own LiDAR rasterized on that tile (moved to the city's
    frame by the two origins), cell for cell, except the cells beside a point that lies within the LAS step of
    a cell edge: the synthetic city has walls and curbs at whole-cell distances, ~1% of its points lie on an
    edge to float precision, and any quantization moves about half of those across it."""
    city, export, mine = _folders(walkthrough)
    shift = np.array(read_capture(mine).georef.origin, np.float64) - np.array(
        json.loads((export / "export.json").read_text())["origin"], np.float64
    )
    city_reader = DatasetReader(city)
    records = {p.file: p for s in city_reader.segments() for p in s.points if p.kind == "lidar"}
    assert {p.class_map for p in records.values()} == {"snapseg"}
    clouds = [read_points(city_reader.path(p.file), "auto", p.label_attribute) for p in records.values()]
    xyz = np.concatenate([c[0] for c in clouds])
    labels = np.concatenate([c[1] for c in clouds])
    reader = DatasetReader(mine)
    cells = compared = differ = differ_anywhere = rasters = 0
    for seg in reader.segments():
        for rec in seg.tiles:
            path = reader.raster_path(seg.id, rec.id)
            if not path.exists():
                continue
            got, t = load_raster(path), rec.tile
            moved = Tile(
                t.cx + shift[0], t.cy + shift[1], t.yaw, t.length, t.width, t.cell,
                None if t.z_min is None else t.z_min + shift[2], None if t.z_max is None else t.z_max + shift[2],
            )  # fmt: skip
            want = rasterize(xyz, labels, moved, "snapseg", min_surface_points=got.min_points[0],
                             object_min_points=got.min_points[1])  # fmt: skip
            keep = ~_ambiguous_cells(xyz, moved, LAS_STEP)
            cells += keep.size
            compared += int(keep.sum())
            assert want.observed.sum() > 0
            for key in ("surface", "objects", "counts", "observed"):
                a, b = getattr(got, key), getattr(want, key)
                bad = (a != b).reshape(*keep.shape, -1).any(-1)
                differ += int(bad[keep].sum())
                differ_anywhere += int(bad.sum())
            rasters += 1
    print(
        f"{rasters} rasters: {compared} of {cells} cells away from an edge point, {differ} of them differ "
        f"({differ_anywhere} differences anywhere, counted per array)"
    )
    assert rasters >= 3
    assert compared > 0.9 * cells
    assert differ == 0


def test_walkthrough_ends_with_a_report_in_time(walkthrough):
    cwd, commands, times = walkthrough
    run = cwd / _arg(commands, "report", "--run")
    assert (run / "report.md").is_file() and (run / "report.json").is_file()
    report = json.loads((run / "report.json").read_text())
    assert report
    started = next(i for i, (line, _) in enumerate(times) if line.startswith("import colmap"))
    minutes = sum(s for _, s in times[started:]) / 60
    print(f"import -> report: {minutes:.1f} min")
    assert minutes < 10
