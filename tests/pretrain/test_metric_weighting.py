"""Logged metrics are means over queries, not over maps: a map with one query left over weighs one query (it
once lifted val/recall_2m_5deg from 9% to 17% in a 5-minute run, docs/benchmarks.md)."""

from __future__ import annotations

import pytest
import torch

from pretrain.config import PretrainConfig
from pretrain.module import PretrainModule


def test_metrics_are_weighted_by_their_queries():
    module = PretrainModule(PretrainConfig.preset("tiny"))
    per_example = [  # (queries, view queries, recall, view recall)
        (8, 2, 0.25, 1.0),
        (1, 0, 1.0, None),
    ]

    def objective(mapper, ex, **_):
        q, vq, r, vr = per_example[ex]
        m = {"recall_2m_5deg": torch.tensor(r), "queries": torch.tensor(float(q)), "view_queries": torch.tensor(vq)}
        if vr is not None:
            m["view_recall_2m_5deg"] = torch.tensor(vr)
        return torch.tensor(float(ex)), m

    logged = {}
    del module.objective  # a stub in place of the module
    module.objective = objective
    module.log = lambda name, value, batch_size, **kw: logged.__setitem__(name, (float(value), batch_size))
    module._step([0, 1], train=False, prefix="val")
    assert logged["val/recall_2m_5deg"] == (pytest.approx((8 * 0.25 + 1.0) / 9), 9)
    assert logged["val/view_recall_2m_5deg"] == (1.0, 2)  # only the first map has view queries: its two
    assert logged["val/objective"] == (0.5, 2)  # the loss stays the mean over the batch's maps
