"""finetune.splits: which split trains, validates and is scored when a small dataset lacks val or test."""

import pytest

from finetune.config import FinetuneConfig
from finetune.splits import settle_splits, splits_record
from snapseg.infra.errors import InputError
from tests.conftest import tiny_with_splits


def test_all_three_splits_are_used_as_given(tmp_path):
    data = tiny_with_splits(tmp_path, {"seg0": "train", "seg1": "val", "seg2": "test"})
    opts, note = settle_splits(data, FinetuneConfig())
    assert opts.splits == ("train", "val", "test") and note is None
    assert splits_record(opts, note) == {"train": "train", "val": "val", "test": "test"}


def test_missing_test_scores_val_and_missing_val_calibrates_on_train(tmp_path):
    data = tiny_with_splits(tmp_path / "a", {"seg0": "train", "seg1": "val"})
    opts, note = settle_splits(data, FinetuneConfig())
    assert opts.splits == ("train", "val", "val")
    assert note.startswith("no 'test' split: the 'val' split is scored") and note.endswith(
        "so the numbers are optimistic (--splits train,val,val)"
    )
    assert splits_record(opts, note) == {"train": "train", "val": "val", "test": "val", "note": note}
    data = tiny_with_splits(tmp_path / "b", {"seg0": "train", "seg2": "test"})
    opts, note = settle_splits(data, FinetuneConfig())
    assert opts.splits == ("train", "train", "test") and "(--splits train,train,test)" in note


@pytest.mark.parametrize(
    "splits,config,message",
    [
        ({"seg0": "val", "seg1": "test"}, FinetuneConfig(), "no 'train' split with tiles"),
        ({"seg0": "train"}, FinetuneConfig(), "no val or test split to score on"),
        ({"seg0": "train", "seg1": "val"}, FinetuneConfig(splits=("train", "val", "holdout")), "holdout"),
    ],
)
def test_refusals_name_dataset_json(tmp_path, splits, config, message):
    data = tiny_with_splits(tmp_path, splits)
    with pytest.raises(InputError) as e:
        settle_splits(data, config)
    assert message in str(e.value) and "dataset.json" in str(e.value)
