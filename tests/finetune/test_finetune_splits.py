"""finetune.splits: which split trains, validates and is scored when a small dataset lacks val or test."""

import json
import shutil

import pytest

from finetune.config import FinetuneConfig
from finetune.splits import settle_splits, splits_record
from snapseg.infra.errors import InputError
from tests.conftest import write_tiny_dataset


def _with_splits(tmp_path, splits: dict[str, str]):
    """The tiny dataset (seg0, one tile) with copies of seg0 as the segments ``{id: split}``."""
    root = write_tiny_dataset(tmp_path / "ds")
    index = {}
    for sid, split in splits.items():
        if sid != "seg0":
            shutil.copytree(root / "segments" / "seg0", root / "segments" / sid)
        seg = json.loads((root / "segments" / sid / "segment.json").read_text())
        seg.update(id=sid, split=split)
        (root / "segments" / sid / "segment.json").write_text(json.dumps(seg))
        index.setdefault(split, []).append(sid)
    meta = json.loads((root / "dataset.json").read_text())
    meta["splits"] = index
    (root / "dataset.json").write_text(json.dumps(meta))
    return root


def test_all_three_splits_are_used_as_given(tmp_path):
    data = _with_splits(tmp_path, {"seg0": "train", "seg1": "val", "seg2": "test"})
    opts, note = settle_splits(data, FinetuneConfig())
    assert opts.splits == ("train", "val", "test") and note is None
    assert splits_record(opts, note) == {"train": "train", "val": "val", "test": "test"}


def test_missing_test_scores_val_and_missing_val_calibrates_on_train(tmp_path):
    data = _with_splits(tmp_path / "a", {"seg0": "train", "seg1": "val"})
    opts, note = settle_splits(data, FinetuneConfig())
    assert opts.splits == ("train", "val", "val")
    assert note.startswith("no 'test' split: the 'val' split is scored") and note.endswith(
        "so the numbers are optimistic (--splits train,val,val)"
    )
    assert splits_record(opts, note) == {"train": "train", "val": "val", "test": "val", "note": note}
    data = _with_splits(tmp_path / "b", {"seg0": "train", "seg2": "test"})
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
    data = _with_splits(tmp_path, splits)
    with pytest.raises(InputError) as e:
        settle_splits(data, config)
    assert message in str(e.value) and "dataset.json" in str(e.value)
