"""The fine-cell share: the last share of training builds its maps at fine_cell, the rest (and validation) at
train_cell."""

from __future__ import annotations

import pytest

from helpers.pretrain_scene import write_dataset
from pretrain.config import PretrainConfig
from pretrain.datamodule import MapDataset
from pretrain.module import PretrainModule


def test_the_last_share_of_steps_trains_on_the_fine_grid(tmp_path):
    cfg = PretrainConfig.preset("tiny", train_cell=1.0, fine_cell=0.5, fine_cell_share=0.25, max_steps=8)
    module = PretrainModule(cfg)
    batch = [MapDataset(write_dataset(tmp_path / "ds"), "train", cfg, train=True)[0]]
    assert batch[0].tile.cell == 1.0 and batch[0].tile.shape == (8, 16)
    for progress, cell in ((0.0, 1.0), (0.74, 1.0), (0.75, 0.5), (1.0, 0.5)):
        module.progress = lambda step, p=progress: p
        (ex,) = module.train_grid(batch)
        assert ex.tile.cell == cell and ex.tile.shape == (round(8 / cell), round(16 / cell))
        assert (ex.tile.cx, ex.tile.cy, ex.tile.yaw) == (batch[0].tile.cx, batch[0].tile.cy, batch[0].tile.yaw)
    module.progress = lambda step: 1.0
    assert PretrainModule(PretrainConfig.preset("tiny", train_cell=1.0)).train_grid(batch) is batch


@pytest.mark.parametrize("bad", [dict(fine_cell=0.1), dict(fine_cell_share=1.5)])
def test_bad_fine_cell_settings_are_refused(bad):
    with pytest.raises(ValueError, match="fine_cell"):
        PretrainConfig.preset("tiny", **bad)
