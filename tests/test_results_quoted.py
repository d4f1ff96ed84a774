"""The numbers docs quote come from one place: each bench's results file under bench/results/, rendered by the
bench's own table function, appears verbatim in the docs that quote it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from helpers.bench_scripts import load_bench

ROOT = Path(__file__).resolve().parents[1]
# results file -> (the bench script that wrote it, its function that renders the table, the docs that quote it)
QUOTED = {
    "demo.json": ("bench_demo.py", "results_table", ("README.md", "docs/benchmarks.md")),
    "frozen_cache.json": ("bench_frozen_cache.py", "table", ("docs/benchmarks.md",)),
    "object_heads.json": ("bench_object_heads.py", "table", ("docs/benchmarks.md",)),
    "head_step.json": ("bench_head_step.py", "table", ("docs/benchmarks.md",)),
    "learning_curve.json": ("bench_learning_curve.py", "results_table", ("docs/benchmarks.md",)),
}


@pytest.mark.parametrize("results", sorted(QUOTED))
def test_docs_quote_the_results_file(results, monkeypatch):
    script, render, docs = QUOTED[results]
    table = getattr(load_bench(script, monkeypatch), render)(
        json.loads((ROOT / "bench" / "results" / results).read_text())
    )
    for doc in docs:
        assert table in (ROOT / doc).read_text(), f"{doc} does not quote bench/results/{results} as it is now"


def test_every_results_file_is_quoted():
    assert {p.name for p in (ROOT / "bench" / "results").glob("*.json")} == set(QUOTED)
