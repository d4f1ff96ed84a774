"""`snapseg localize` on a dataset without the default split: the test split missing, or without queries, falls
back to val, then train, with one note line; a split asked for by --split that the dataset lacks is refused."""

import json
import math

import numpy as np
import pytest
import yaml

from helpers.localize_fakes import DAY, TILE, FieldMapper, one_tile_dataset, query_view
from snapseg.app.cli import main

pytestmark = pytest.mark.usefixtures("one_thread")


def _dataset(root, split: str):
    """The one-tile dataset of helpers.localize_fakes (3 queries of seg0) with seg0 in ``split``."""
    rng = np.random.default_rng(0)
    queries = []
    for i in range(3):
        side = 1 if i % 2 else -1
        xy = TILE.tile_to_world(np.array([side * rng.uniform(4, 6), rng.uniform(-2, 2)]))
        heading = TILE.yaw + (math.pi if side > 0 else 0.0)
        queries.append(query_view(f"q{i}", xy, heading, 130 * DAY, "backpack", "s1", "c1"))
    one_tile_dataset(root, "loc", queries)
    meta = json.loads((root / "dataset.json").read_text())
    meta["splits"] = {split: ["seg0"]}
    (root / "dataset.json").write_text(json.dumps(meta))
    seg = json.loads((root / "segments" / "seg0" / "segment.json").read_text())
    seg["split"] = split
    (root / "segments" / "seg0" / "segment.json").write_text(json.dumps(seg))
    return root


def _localize(data, tmp_path, out: str, *flags: str) -> int:
    run = tmp_path / "run"
    run.mkdir(exist_ok=True)
    fast = ["--solver", "ransac", "--modalities", "multi", "--num-poses", "100", "--no-refine", "--figures", "0"]
    return main(["localize", "--data", str(data), "--mapper", str(run), "--out", str(tmp_path / out), *fast, *flags])


@pytest.fixture
def field_mapper(monkeypatch):
    import snapseg.model

    monkeypatch.setattr(snapseg.model.NeuralMapper, "load", classmethod(lambda cls, path: FieldMapper()))


@pytest.mark.parametrize("split", ["val", "train"])
def test_missing_test_split_falls_back_with_one_line(tmp_path, capsys, field_mapper, split):
    data = _dataset(tmp_path / "data", split)
    assert _localize(data, tmp_path, "loc", "--chance-draws", "0") == 0
    err = capsys.readouterr().err
    notes = [line for line in err.splitlines() if "localizing the" in line]
    assert notes == [f"note: no 'test' split in {data}: localizing the {split!r} split's queries"]
    assert yaml.safe_load((tmp_path / "loc" / "localize.yaml").read_text())["split"] == split  # reproducible
    assert json.loads((tmp_path / "loc" / "summary.json").read_text())["ransac-multi"]["queries"] == 3


def test_explicit_missing_split_is_refused(tmp_path, capsys, field_mapper):
    data = _dataset(tmp_path / "data", "val")
    assert _localize(data, tmp_path, "loc", "--split", "test") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dataset.json" in err[0] and "no split 'test'" in err[0]
    assert not (tmp_path / "loc").exists()


def test_test_split_without_queries_falls_back_to_val(tmp_path, capsys, field_mapper):
    """test lists a segment with no query (seg1, one tile, no views), val has the 3 queries."""
    data = _dataset(tmp_path / "data", "val")
    seg = json.loads((data / "segments" / "seg0" / "segment.json").read_text())
    seg.update(id="seg1", split="test", views=[], aerial=[])
    (data / "segments" / "seg1").mkdir()
    (data / "segments" / "seg1" / "segment.json").write_text(json.dumps(seg))
    meta = json.loads((data / "dataset.json").read_text())
    meta["splits"] = {"val": ["seg0"], "test": ["seg1"]}
    (data / "dataset.json").write_text(json.dumps(meta))
    assert _localize(data, tmp_path, "loc", "--chance-draws", "0") == 0
    assert (
        f"note: no query in the 'test' split in {data}: localizing the 'val' split's queries" in capsys.readouterr().err
    )
