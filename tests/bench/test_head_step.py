"""bench/bench_head_step.py: every setting timed, parts that add up to the step, the table, on small tiles."""

from __future__ import annotations

from types import ModuleType

import numpy as np
import pytest
import torch

from helpers.bench_scripts import load_bench


@pytest.fixture
def bench(monkeypatch) -> ModuleType:
    return load_bench("bench_head_step.py", monkeypatch)


def test_random_tiles_have_the_cached_layout(bench):
    tiles = bench.random_tiles(3, (4, 8, 16))
    item = tiles[1]
    assert item["features"].shape == (4, 8, 16) and item["features"].dtype == torch.float32
    assert item["objects"].shape == (5, 8, 16) and item["surface"].shape == (8, 16)
    # unobserved cells are not scored
    assert torch.equal(item["surface"] == 255, ~torch.from_numpy(tiles.tiles[1].observed))
    assert not np.array_equal(tiles.tiles[0].features, tiles.tiles[1].features)


def test_every_setting_is_timed_and_tabled(bench):
    threads = torch.get_num_threads()
    try:
        rows = bench.measure(bench.random_tiles(4, (4, 8, 16)), steps=1, rounds=1)
    finally:
        torch.set_num_threads(threads)
    assert [(r["threads"], r["batch"]) for r in rows] == list(bench.SETTINGS)
    for r in rows:
        assert set(r["parts_s"]) == set(bench.PARTS) and all(v > 0 for v in r["parts_s"].values())
        assert r["step_s"] == pytest.approx(sum(r["parts_s"].values()))
        assert r["tile_s"] == pytest.approx(r["step_s"] / r["batch"])
    text = bench.table({"cpu": "test CPU", "shape": [4, 8, 16], "steps": 1, "rounds": 1, "rows": rows})
    assert "test CPU" in text and text.count("\n| ") == len(rows) + 1  # header and one line per setting
    assert "| 2 | 4 |" in text and "1.00x |" in text.splitlines()[4]  # the default row, against itself
