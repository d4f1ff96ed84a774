"""Tests of the synthetic city (snapseg.synth) on the tiny preset, generated once per session."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers.datasets import QueryDataset, SegmentDataset
from snapseg.data.dataset import DatasetReader
from snapseg.data.images import read_image
from snapseg.data.pointio import read_labelled_points
from snapseg.geo.geometry import Pose3
from snapseg.infra.errors import InputError
from snapseg.synth import generate

SURFACES_FROM_ABOVE = (0, 1, 2, 3, 4)  # road, sidewalk, crosswalk, building, tree
CAR = 10


@pytest.fixture(scope="session")
def tiny(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("synth") / "tiny", preset="tiny", segments=2, seed=0, workers=1)


def _read_gray(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_dataset_validates_and_loads(tiny):
    reader = DatasetReader(tiny)
    reader.validate()
    assert set(reader.splits) == {"train", "val"}
    seg, views, aerial = SegmentDataset(reader, "train")[0]
    assert views.images.shape[1:] == (3, 64, 96) and len(views) == len(seg.views) >= 8
    assert aerial is not None and aerial.gsd == 0.2
    assert [t.tile.shape for t in seg.tiles] == [(80, 320), (80, 320)]
    q, qv = QueryDataset(reader)[0]
    assert qv.images.shape == (1, 3, 64, 96)
    for v in seg.views:
        assert v.camera.cx == v.camera.width / 2 and v.camera.cy == v.camera.height / 2
        assert v.class_image and v.depth_image


def test_every_class_in_lidar(tiny):
    reader = DatasetReader(tiny)
    labels = set()
    for seg in reader.segments():
        pc = {p.id: p for p in seg.points}
        _, lab = read_labelled_points(reader.path(pc["lidar"].file))
        labels |= set(np.unique(lab).tolist())
    assert set(range(10)) <= labels
    assert labels <= set(range(15))


def test_queries_come_from_other_captures(tiny):
    reader = DatasetReader(tiny)
    queries = reader.queries()
    assert len(queries) == 8
    assert {q.view.platform for q in queries} == {"car", "backpack"}
    for q in queries:
        seg = reader.segment(q.segment)
        map_captures = {v.capture for v in seg.views}
        assert len(map_captures) == 1 and q.view.capture not in map_captures
        # capture gaps are whole days apart: different dates
        assert abs(q.view.time - seg.views[0].time) > 86400 / 2
        assert q.tile in {t.id for t in seg.tiles}


def test_aerial_covers_both_tiles(tiny):
    reader = DatasetReader(tiny)
    for seg in reader.segments():
        a = seg.aerial[0]
        h, w = read_image(reader.path(a.image)).shape[:2]
        for t in seg.tiles:
            corners = t.tile.tile_to_world(np.array([[-32.0, -8.0], [32, -8], [32, 8], [-32, 8]]))
            assert (corners[:, 0] > a.origin[0]).all() and (corners[:, 0] < a.origin[0] + w * a.gsd).all()
            assert (corners[:, 1] < a.origin[1]).all() and (corners[:, 1] > a.origin[1] - h * a.gsd).all()


def test_lidar_projects_onto_its_rendered_class(tiny):
    """LiDAR points seen (depth agrees) by a map view land on pixels of their own class."""
    reader = DatasetReader(tiny)
    agree = total = 0
    for seg in reader.segments():
        xyz, lab = read_labelled_points(reader.path(seg.points[0].file))
        pts = torch.as_tensor(xyz)
        for v in seg.views:
            cam = v.camera.to_camera(torch.float64)
            p_cam = Pose3.from_matrix(torch.as_tensor(v.world_T_cam)).inverse().transform(pts)
            uv, valid = cam.project(p_cam)
            uv, z = uv[valid].numpy(), p_cam[valid, 2].numpy()
            col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
            depth = _read_gray(reader.path(v.depth_image)).astype(np.float64)[row, col] / 1000.0
            cls = _read_gray(reader.path(v.class_image))[row, col]
            seen = (depth > 0) & (np.abs(depth - z) < 0.05 + 0.01 * z)
            agree += int((cls[seen] == lab[valid.numpy()][seen]).sum())
            total += int(seen.sum())
    assert total > 2000
    assert agree / total >= 0.95, agree / total


def test_aerial_matches_topmost_lidar(tiny):
    reader = DatasetReader(tiny)
    agree = total = 0
    for seg in reader.segments():
        a = seg.aerial[0]
        aerial_cls = _read_gray(reader.path(seg.meta["aerial_class"]))
        h, w = aerial_cls.shape
        xyz, lab = read_labelled_points(reader.path(seg.points[0].file))
        col = np.floor((xyz[:, 0] - a.origin[0]) / a.gsd).astype(int)
        row = np.floor((a.origin[1] - xyz[:, 1]) / a.gsd).astype(int)
        ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        cell = row[ok] * w + col[ok]
        z, lab = xyz[ok, 2], lab[ok]
        top_z = np.full(h * w, -np.inf)
        np.maximum.at(top_z, cell, z)
        is_top = z == top_z[cell]
        top = np.full(h * w, 255)
        top[cell[is_top]] = lab[is_top]
        seen_from_above = np.isin(top, SURFACES_FROM_ABOVE)
        # parked cars differ between the aerial and the map capture: leave their pixels out
        compare = seen_from_above & (aerial_cls.reshape(-1) != CAR)
        agree += int((aerial_cls.reshape(-1)[compare] == top[compare]).sum())
        total += int(compare.sum())
    assert total > 5000
    assert agree / total >= 0.9, agree / total


def test_sfm_points_are_noisy_surface_samples(tiny):
    reader = DatasetReader(tiny)
    agree = total = 0
    for seg in reader.segments():
        pc = {p.id: p for p in seg.points}
        xyz, lab = read_labelled_points(reader.path(pc["sfm"].file))
        assert pc["sfm"].kind == "sfm" and len(xyz) > 500
        for v in seg.views:
            cam = v.camera.to_camera(torch.float64)
            p_cam = Pose3.from_matrix(torch.as_tensor(v.world_T_cam)).inverse().transform(torch.as_tensor(xyz))
            uv, valid = cam.project(p_cam)
            uv, z = uv[valid].numpy(), p_cam[valid, 2].numpy()
            col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
            depth = _read_gray(reader.path(v.depth_image)).astype(np.float64)[row, col] / 1000.0
            cls = _read_gray(reader.path(v.class_image))[row, col]
            seen = (depth > 0) & (np.abs(depth - z) < 0.1 + 0.02 * z)
            agree += int((cls[seen] == lab[valid.numpy()][seen]).sum())
            total += int(seen.sum())
    # about 10% label noise: clearly below the clean LiDAR agreement, clearly above chance
    assert 0.75 < agree / total < 0.95, agree / total


def test_deterministic_across_runs_and_workers(tiny, tmp_path):
    again = generate(tmp_path / "again", preset="tiny", segments=2, seed=0, workers=2)
    assert _hashes(again) == _hashes(tiny)


def test_resume_redoes_missing_segment_only(tiny, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(tiny, copy)
    before = _hashes(copy)
    kept = {p: p.stat().st_mtime_ns for p in (copy / "segments" / "s0000").rglob("*") if p.is_file()}
    shutil.rmtree(copy / "segments" / "s0001")
    stale = copy / "segments" / ".s0001.0badc0de.tmp"  # what atomic_dir names a half-built segment
    stale.mkdir()
    (stale / "half.png").write_bytes(b"\x89PNG half")
    (copy / "queries.jsonl").unlink()
    generate(copy, preset="tiny", segments=2, seed=0)
    assert not stale.exists()
    assert _hashes(copy) == before
    assert {p: p.stat().st_mtime_ns for p in kept} == kept


def test_other_settings_in_the_same_folder_are_refused(tiny, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(tiny / "segments" / "s0000", copy / "segments" / "s0000")
    with pytest.raises(InputError, match="seed"):
        generate(copy, preset="tiny", segments=1, seed=1)


def test_cli_completes_existing_dataset(tiny, capsys):
    from snapseg.app.cli import main

    meta = json.loads((tiny / "dataset.json").read_text())
    assert main(["synth", "--out", str(tiny), "--preset", "tiny", "--segments", "2"]) == 0
    assert "contact sheets" in capsys.readouterr().out
    assert json.loads((tiny / "dataset.json").read_text()) == meta
    assert (tiny / "segments" / "s0000" / "contact_sheet.png").is_file()
