"""finetune.pipeline.run_tiles: the tiles a run trains, validates and tests on, as the run selects them (the demo's
plan counts its maps with it)."""

import pytest

from finetune.config import FinetuneConfig
from finetune.datamodule import select_fraction
from finetune.features import tile_key
from finetune.pipeline import run_tiles
from snapseg.data.dataset import DatasetReader
from snapseg.infra.errors import InputError
from tests.conftest import tiny_with_splits


def _dataset(tmp_path, splits: dict[str, str], rasters: bool = True):
    """The tiny dataset's seg0 (one tile, t0) copied to the segments ``{id: split}``, with (empty) raster files."""
    root = tiny_with_splits(tmp_path, splits)
    reader = DatasetReader(root)
    for sid in splits if rasters else ():
        reader.raster_path(sid, "t0").parent.mkdir(parents=True, exist_ok=True)
        reader.raster_path(sid, "t0").touch()
    return root


def test_the_train_fraction_and_the_settled_splits(tmp_path):
    splits = {f"seg{i}": "train" for i in range(5)} | {"seg5": "val"}  # no test split: val is scored
    data = _dataset(tmp_path, splits)
    tiles = run_tiles(DatasetReader(data), FinetuneConfig(train_fraction=0.5, seed=1))
    keys = [tile_key(f"seg{i}", "t0") for i in range(5)]
    assert [tile_key(*t) for t in tiles["train"]] == select_fraction(keys, 0.5, seed=1)  # 2 of 5, seeded
    assert len(tiles["train"]) == 2 and tiles["val"] == tiles["test"] == [("seg5", "t0")]
    assert run_tiles(data, FinetuneConfig(train_fraction=1.0))["train"] == [(f"seg{i}", "t0") for i in range(5)]


def test_a_missing_raster_or_a_bad_fraction_is_refused(tmp_path):
    data = _dataset(tmp_path, {"seg0": "train", "seg1": "test"}, rasters=False)
    with pytest.raises(InputError, match="raster does not exist"):
        run_tiles(data, FinetuneConfig())
    with pytest.raises(InputError, match="--train-fraction"):
        run_tiles(data, FinetuneConfig(train_fraction=0.0))
