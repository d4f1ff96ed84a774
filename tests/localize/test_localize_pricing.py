"""localize.run.run_queries and time_query: the queries a run evaluates and what one of them costs, for pricing a
run before it starts (the demo's plan)."""

from dataclasses import replace

import pytest

from helpers.localize_fakes import tiny_city
from localize.config import LocalizeConfig
from localize.evaluate import select_queries
from localize.run import QuerySeconds, run_queries, time_query
from pretrain.config import PretrainConfig
from snapseg.data.dataset import DatasetReader
from snapseg.model import NeuralMapper


@pytest.mark.usefixtures("one_thread")
def test_the_run_queries_and_the_seconds_of_the_first(tmp_path):
    data, _, split = tiny_city(tmp_path / "city", tmp_path / "run", segments=1)
    reader = DatasetReader(data)
    opts = LocalizeConfig.preset("cpu", max_queries=2, modalities=["multi"])
    # no split asked for: the first of test, val, train with a query, as localize() falls back
    assert [q.id for q in run_queries(reader, opts)] == [q.id for q in select_queries(reader, split, 2)]
    cfg = PretrainConfig.preset("tiny")
    seconds = time_query(reader, NeuralMapper.fresh(cfg.mapper, 0).eval(), cfg, opts)
    assert seconds.map > 0 and seconds.query > 0
    no_neural_solver = replace(opts, solvers=["sfm-sift"])
    assert time_query(reader, NeuralMapper.fresh(cfg.mapper, 0).eval(), cfg, no_neural_solver) == QuerySeconds(0, 0)
