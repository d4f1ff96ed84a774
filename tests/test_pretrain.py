"""Pretraining: config, data pairs, GT poses, metrics, schedule, resume checks (fast)."""

from __future__ import annotations

import math

import pytest
import torch

from pretrain.cli import check_resume
from pretrain.config import PretrainConfig
from pretrain.data import PairDataModule, PairDataset, gt_pose
from pretrain.module import lr_factor
from pretrain.objective import point_loss, pose_metrics
from pretrain_scene import write_dataset
from snapseg.errors import InputError
from snapseg.geometry import Pose2
from snapseg.tiles import Tile


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("pt") / "ds")


def test_config_presets_round_trip():
    for name in ("tiny", "cpu", "paper"):
        cfg = PretrainConfig.preset(name)
        assert PretrainConfig.from_dict(cfg.to_dict()) == cfg
    paper = PretrainConfig.preset("paper")
    assert (paper.num_poses, paper.retries, paper.init_log_temperature, paper.lr) == (10_000, 8, 2.0, 5e-5)
    with pytest.raises(InputError):
        PretrainConfig.from_dict({"nope": 1})


def test_lr_constant_then_cosine():
    assert lr_factor(0, 100) == 1.0 and lr_factor(49, 100) == 1.0
    assert lr_factor(75, 100) == pytest.approx(0.5)
    assert lr_factor(100, 100) == pytest.approx(0.0, abs=1e-12)


def test_gt_pose_maps_the_camera_and_its_heading_into_the_tile(dataset):
    cfg = PretrainConfig.preset("tiny")
    ds = PairDataset(dataset, "train", cfg, train=False)
    ex = ds[0]
    T = ex.tile_T_q
    cam = ex.query.world_T_cam.to(torch.float64)[0]
    world_xy = cam.t[:2].numpy()
    expect = ex.tile.world_to_tile(world_xy)
    torch.testing.assert_close(T.t.double(), torch.as_tensor(expect), atol=1e-5, rtol=0)
    # the query's +y (optical axis on the ground) points along the camera heading in the tile frame
    fwd = cam.R[:2, 2] / cam.R[:2, 2].norm()
    heading_tile = math.atan2(float(fwd[1]), float(fwd[0])) - ex.tile.yaw
    assert abs(math.remainder(float(T.angle) + math.pi / 2 - heading_tile, 2 * math.pi)) < 1e-5


def test_pairs_view_subsets_and_height_jitter(dataset):
    cfg = PretrainConfig.preset("tiny", map_views=3, query_z_jitter=2.0)
    train = PairDataset(dataset, "train", cfg, train=True)
    val = PairDataset(dataset, "val", cfg, train=False)
    assert len(train) == 8 and len(val) == 4
    assert {q.segment for q in train.queries} == {"s0", "s1"} and {q.segment for q in val.queries} == {"s2"}
    zs = [train[i % len(train)].z_offset for i in range(16)]
    assert all(-2 <= z <= 2 for z in zs) and len(set(zs)) > 1
    assert all(len(train[0].views) == 3 for _ in range(3))
    assert val[0].z_offset == 0.0
    a, b = val[1], val[1]
    assert torch.equal(a.views.images, b.views.images)  # deterministic at validation
    dm = PairDataModule(dataset, PretrainConfig.preset("tiny", val_examples=2))
    dm.setup()
    assert len(dm.val_set) == 2 and dm.has_val


def test_pose_metrics_thresholds():
    gt = Pose2(torch.tensor(0.0), torch.tensor([0.0, 0.0]))
    pred = Pose2(torch.tensor(math.radians(3.0)), torch.tensor([1.5, 0.0]))
    samples = Pose2(torch.tensor([0.0, math.radians(8.0), 1.0, 0.0]),
                    torch.tensor([[0.5, 0.0], [3.0, 0.0], [0.0, 0.0], [10.0, 0.0]]))
    m = pose_metrics(pred, samples, gt)
    assert (float(m["recall_1m_2deg"]), float(m["recall_2m_5deg"]), float(m["recall_5m_10deg"])) == (0, 1, 1)
    assert float(m["samples_near_1m_2deg"]) == 0.25
    assert float(m["samples_near_5m_10deg"]) == 0.5
    assert float(m["err_t"]) == pytest.approx(1.5) and float(m["err_r"]) == pytest.approx(3.0, abs=1e-4)


def test_resume_refuses_a_changed_config(tmp_path):
    cfg = PretrainConfig.preset("tiny")
    assert check_resume(tmp_path, cfg) is None
    (tmp_path / "pretrain.json").write_text(cfg.to_json())
    assert check_resume(tmp_path, cfg) is None
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "last.ckpt").write_bytes(b"x")
    assert check_resume(tmp_path, cfg) == tmp_path / "checkpoints" / "last.ckpt"
    with pytest.raises(InputError, match="lr"):
        check_resume(tmp_path, PretrainConfig.preset("tiny", lr=1.0))


def test_point_loss_is_the_nll_at_the_gt_cells():
    """Query points that the GT pose puts exactly on cell centres read -log softmax at those cells;
    points the GT puts off the map and invalid points are left out of the mean."""
    tile = Tile(0.0, 0.0, 0.0, length=2.0, width=1.0, cell=0.5)  # 2 x 4 cells
    torch.manual_seed(0)
    sim = torch.randn(4, 2, 4)
    gt = Pose2.from_xy_angle(0.25, -0.25, 0.0)  # query (0, 0) -> tile (0.25, -0.25): cell (row 0, col 2)
    q = torch.tensor([[0.0, 0.0], [-0.5, 0.5], [5.0, 0.0], [0.5, 0.0]])  # -> (0,2), (1,1), off map, (0,3)
    valid = torch.tensor([True, True, True, False])
    logp = torch.log_softmax(sim.reshape(4, -1), 1).reshape(4, 2, 4)
    expected = -(logp[0, 0, 2] + logp[1, 1, 1]) / 2
    assert point_loss(sim, q, valid, gt, tile) == pytest.approx(float(expected), abs=1e-5)
