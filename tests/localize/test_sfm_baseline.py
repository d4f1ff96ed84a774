"""The SfM+SIFT baseline (localize.sfm.baseline) and its wiring into `snapseg localize --solver sfm-sift`."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pycolmap  # a dependency (pyproject): a missing one must fail, not skip
import pytest
import torch

from helpers.localize_fakes import save_untrained_mapper, snapseg_cli
from localize.sfm.baseline import QueryLocalizer, localize_sfm_query, tile_T_query
from localize.sfm.colmap import SfmConfig, colmap_camera, colmap_model, uint8_image
from localize.sfm.map import MapImage, SfmMap, spatial_pairs
from localize.summaries import neural_map_bytes
from snapseg.geo.cameras import Camera  # noqa: E402

# --------------------------------------------------------------------------------------------
# (c) cameras: snapseg's projection == the converted pycolmap camera's
# --------------------------------------------------------------------------------------------
CAMERAS = {
    "PINHOLE": ("pinhole", [0.0] * 5),
    "OPENCV": ("pinhole", [-0.12, 0.03, 0.002, -0.001, 0.0]),
    "FULL_OPENCV": ("pinhole", [-0.12, 0.03, 0.002, -0.001, 0.004]),
    "OPENCV_FISHEYE": ("fisheye", [0.05, -0.01, 0.003, -0.0005]),
}


@pytest.mark.parametrize("colmap_name", sorted(CAMERAS))
def test_camera_conversion_projects_to_the_same_pixel(colmap_name):
    model, dist = CAMERAS[colmap_name]
    cam = Camera.create(model, 96, 64, 60.5, 58.25, 47.3, 33.1, dist, dtype=torch.float64)
    ccam = colmap_camera(cam, camera_id=7)
    assert ccam.model.name == colmap_name and ccam.camera_id == 7 and (ccam.width, ccam.height) == (96, 64)
    assert colmap_model(cam)[0] == colmap_name
    rng = np.random.default_rng(0)
    p = np.c_[rng.uniform(-4, 4, 200), rng.uniform(-3, 3, 200), rng.uniform(3, 12, 200)]
    uv, valid = cam.project(torch.as_tensor(p))
    assert int(valid.sum()) > 50
    uv_colmap = np.asarray(ccam.img_from_cam(p[valid.numpy()]))
    np.testing.assert_allclose(uv_colmap, uv[valid].numpy(), atol=1e-6)
    # and back: COLMAP's unprojection of snapseg's pixels gives snapseg's rays
    rays = cam.unproject(uv[valid]).numpy()
    np.testing.assert_allclose(np.asarray(ccam.cam_from_img(uv[valid].numpy())), rays[:, :2], atol=1e-6)


def test_camera_conversion_refuses_a_batch():
    cams = Camera.stack([Camera.create("pinhole", 8, 6, 5, 5, 4, 3)] * 2)
    with pytest.raises(ValueError, match="single camera"):
        colmap_model(cams)


# --------------------------------------------------------------------------------------------
# small pieces
# --------------------------------------------------------------------------------------------
def test_spatial_pairs_are_nearest_neighbours():
    centres = np.c_[np.arange(6) * 10.0, np.zeros(6), np.zeros(6)]
    assert spatial_pairs(centres, 1) == [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5)]
    assert spatial_pairs(centres, 2) == [(0, 1), (0, 2), (1, 2), (2, 3), (3, 4), (3, 5), (4, 5)]
    assert len(spatial_pairs(centres, 99)) == 15  # capped at all pairs


def test_tile_T_query_is_the_ground_truth_formula():
    from snapseg.data.tensors import ViewTensors, gt_pose
    from snapseg.geo.geometry import Pose3
    from snapseg.geo.tiles import Tile

    tile = Tile(3.0, -2.0, 0.4, length=32.0, width=16.0, cell=0.5)
    yaw, pitch = 0.9, -0.1
    R = torch.tensor(
        [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1.0]], dtype=torch.float64
    )
    look = torch.tensor(
        [[0.0, math.sin(pitch), math.cos(pitch)], [-1.0, 0, 0], [0, -math.cos(pitch), math.sin(pitch)]],
        dtype=torch.float64,
    )
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = R @ look, torch.tensor([5.0, 1.0, 1.7], dtype=torch.float64)
    views = ViewTensors(
        torch.zeros(1, 3, 4, 4),
        Camera.stack([Camera.create("pinhole", 4, 4, 2, 2, 2, 2)]),
        Pose3.from_matrix(T[None]),
        torch.zeros(1),
    )
    mine, gt = tile_T_query(tile, T.numpy()), gt_pose(tile, views)
    dt, dr = mine.error(gt)
    assert float(dt) < 1e-5 and float(dr) < 1e-4


def test_storage_formulas():
    smap = SfmMap(
        np.zeros(3),
        np.zeros((10, 3)),
        [
            MapImage("a", np.zeros((4, 128), np.uint8), np.arange(4), np.zeros((4, 2))),
            MapImage("b", np.zeros((7, 128), np.uint8), np.arange(7), np.zeros((7, 2))),
        ],
        views=2,
        keypoints=30,
        verified_pairs=1,
    )
    assert smap.observations == 11 and smap.storage_bytes() == 12 * 10 + 132 * 11

    class _Map:
        matching = torch.zeros(32, 80, 321)

    assert neural_map_bytes(_Map()) == 32 * 80 * 321 * 2 + math.ceil(80 * 321 / 8)


def test_config_validation():
    with pytest.raises(ValueError):
        SfmConfig(min_inliers=3)
    with pytest.raises(ValueError):
        SfmConfig(exhaustive_max_images=1)


def test_localize_options_accept_sfm_sift():
    from localize.config import LocalizeConfig
    from localize.run import RunSettings, solver_configs
    from pretrain.config import PretrainConfig

    opts = LocalizeConfig(solvers=["sfm-sift", "ransac"])
    assert opts.solvers == ["sfm-sift", "ransac"]
    cfgs = solver_configs(opts, RunSettings(PretrainConfig(), 2.0, "default"))
    assert [c.solver for c in cfgs] == ["ransac"]  # sfm-sift runs outside the neural-map solvers
    with pytest.raises(ValueError, match="sfm-orb"):
        LocalizeConfig(solvers=["sfm-orb"])


# --------------------------------------------------------------------------------------------
# (a), (b), (d) end to end on the tiny synthetic city
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def city(tmp_path_factory):
    """The tiny synthetic city (3 segments) plus, on the tile of its first test query: every map view of that
    tile as an extra query (the easiest queries there are: 0 m from a map view; the tiny preset's own queries,
    96 x 64 px and 12 m between map frames, give SIFT too little to register) and one constant grey image."""
    from snapseg import synth
    from snapseg.data.dataset import DatasetReader, DatasetWriter, Query
    from snapseg.data.images import write_image
    from snapseg.data.views import views_for_tile

    data = synth.generate(tmp_path_factory.mktemp("city"), preset="tiny", segments=3, seed=0)
    reader = DatasetReader(data)
    test_seg = reader.segment(reader.splits["test"][0])
    q0 = next(q for q in reader.queries() if q.segment == test_seg.id)
    tile = test_seg.tile(q0.tile)
    extra = [
        Query(f"dup_{test_seg.views[i].id}", test_seg.id, tile.id, test_seg.views[i])
        for i in views_for_tile(test_seg, tile.tile, 16.0, 0.0)
    ]
    w, h = q0.view.camera.width, q0.view.camera.height
    write_image(data / "segments" / test_seg.id / "queries" / "blank.png", np.full((h, w, 3), 128, np.uint8))
    from dataclasses import replace

    blank = Query(
        "blank", q0.segment, q0.tile, replace(q0.view, id="blank", image=f"segments/{test_seg.id}/queries/blank.png")
    )
    DatasetWriter(data).write_queries(reader.queries() + extra + [blank])
    return data


@pytest.fixture(scope="module")
def localized(city, tmp_path_factory):
    run = save_untrained_mapper(tmp_path_factory.mktemp("run"))
    out = run / "loc"
    rc = snapseg_cli(
        "localize",
        city,
        run,
        out,
        "--split",
        "test",
        "--solver",
        "ransac,sfm-sift",
        "--modalities",
        "multi",
        "--num-poses",
        "200",
        "--coarse-to-fine",
        "--figures",
        "0",
        "--chance-draws",
        "10",
    )
    assert rc == 0
    return out, run


@pytest.mark.slow
def test_sfm_sift_localizes_easy_queries_beside_ransac(localized, city):
    from snapseg.data.dataset import DatasetReader

    out, _ = localized
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"ransac-multi", "sfm-sift-streetview", "chance"}
    n = len([q for q in DatasetReader(city).queries() if q.segment in DatasetReader(city).splits["test"]])
    s = summary["sfm-sift-streetview"]
    assert s["queries"] == summary["ransac-multi"]["queries"] == n  # failures are counted, none is skipped
    assert s["recall"]["5m_10deg"] > 0 and s["splits"]["easy"]["recall"]["5m_10deg"] > 0
    assert set(s["splits"]) == {"easy", "medium", "hard"} and s["seconds_per_query"] > 0
    assert (out / "sfm-sift-streetview" / "summary.json").is_file()
    rows = [r for r in csv.DictReader((out / "errors.csv").open()) if r["solver"] == "sfm-sift"]
    assert len(rows) == n and {r["modality"] for r in rows} == {"streetview"}
    reg = [r for r in rows if math.isfinite(float(r["err_m"]))]
    assert reg and all(math.isfinite(float(r["err_deg"])) and math.isfinite(float(r["pred_x"])) for r in reg)
    # a map view as its own query comes back where it was taken
    dup = [r for r in reg if r["query"].startswith("dup_")]
    assert dup and all(float(r["err_m"]) < 0.5 and float(r["err_deg"]) < 1.0 for r in dup)
    assert all(float(r["map_seconds"]) > 0 for r in rows)


@pytest.mark.slow
def test_blank_query_is_a_failure_not_a_skip(localized):
    out, _ = localized
    rows = {(r["query"], r["solver"]): r for r in csv.DictReader((out / "errors.csv").open())}
    blank = rows[("blank", "sfm-sift")]
    assert float(blank["err_m"]) == math.inf and float(blank["err_deg"]) == 180.0
    assert float(blank["score"]) == 0 and math.isnan(float(blank["pred_x"]))
    assert ("blank", "ransac") in rows  # the neural solver still gives it a (bad or good) pose


@pytest.mark.slow
def test_mb_per_tile_of_every_entry(localized, city):
    from snapseg.data.dataset import DatasetReader
    from snapseg.model import MapperConfig

    out, _ = localized
    summary = json.loads((out / "summary.json").read_text())
    reader = DatasetReader(city)
    seg = reader.segment(reader.splits["test"][0])
    rows, cols = seg.tiles[0].tile.shape
    assert all(t.tile.shape == (rows, cols) for t in seg.tiles)
    cm = MapperConfig.preset("tiny").matching_dim
    assert summary["ransac-multi"]["mb_per_tile"] == pytest.approx(
        (cm * rows * cols * 2 + rows * cols / 8) / 1e6, abs=1e-6
    )
    mb = summary["sfm-sift-streetview"]["mb_per_tile"]
    assert mb is not None and mb > 0
    assert "mb_per_tile" not in summary["chance"]


@pytest.mark.slow
def test_map_building_and_blank_query(city):
    """Every matching path builds a map of the tile's views; (b) at the function level: a constant image has no
    SIFT keypoints -> a failure with a reason."""
    from localize.evaluate import EvalPlan, view_selection
    from localize.sfm.map import build_sfm_map
    from snapseg.data.dataset import DatasetReader
    from snapseg.data.tile_inputs import tile_inputs

    reader = DatasetReader(city)
    seg_id = reader.splits["test"][0]
    tile_id = reader.segment(seg_id).tiles[0].id
    inputs = tile_inputs(reader, seg_id, tile_id, view_selection(EvalPlan()), ("streetview",))
    views = inputs.views
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        smap = build_sfm_map(views, inputs.view_poses, tmp, SfmConfig())
        db = pycolmap.Database.open(f"{tmp}/database.db")
        im = next(i for i in db.read_all_images() if i.name == "map_0000.png")
        stored = np.asarray(db.read_keypoints(im.image_id))[:, :2], np.asarray(db.read_descriptors(im.image_id).data)
        db.close()
    # a query's extraction (from the tensor) gives the very features extract_features stored (from the PNG)
    kps, desc = QueryLocalizer(SfmConfig()).extractor.extract(
        pycolmap.Bitmap.from_array(uint8_image(views.images[0])).clone_as_grey()
    )
    np.testing.assert_array_equal(np.asarray(pycolmap.keypoints_to_matrix(kps))[:, :2], stored[0])
    np.testing.assert_array_equal(np.asarray(desc.data), stored[1])
    assert len(smap.points) > 0 and smap.views == len(views) and smap.observations >= 2 * len(smap.points)
    assert np.abs(smap.points).max() < 100  # map frame: centred on the map cameras
    for cfg in (
        SfmConfig(exhaustive_max_images=4, spatial_neighbors=3),  # spatial pairs, pose-guided
        SfmConfig(guided=False),  # COLMAP's exhaustive matcher, pose-free verification
        SfmConfig(guided=False, exhaustive_max_images=4),
    ):  # COLMAP's matcher on the spatial pairs
        with tempfile.TemporaryDirectory() as tmp:
            other = build_sfm_map(views, inputs.view_poses, tmp, cfg)
        assert other.views == len(views) and other.storage_bytes() >= 0
        if cfg.guided:
            assert len(other.points) > 0
    res = localize_sfm_query(smap, torch.full_like(views.images[0], 0.5), views.cameras[0], SfmConfig())
    assert not res.ok and res.keypoints == 0 and res.world_T_cam is None and "correspondences" in res.reason
