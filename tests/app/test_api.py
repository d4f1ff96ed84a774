"""The documented Python API (docs/api.md) run as a notebook would, on the tiny synthetic city."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_thread")]


def test_notebook_walkthrough(tmp_path):
    from snapseg.app import api

    data = api.synth(tmp_path / "city", preset="tiny", segments=3)
    assert data.complete and len(api.load_dataset(data).segments()) == 3

    r = api.rasterize(data)
    assert len(r.written) == 6 and not r.skipped and data.rasters() == sorted(r.written)
    assert api.rasterize(data).skipped == r.written  # a rerun resumes: nothing left to do

    cfg = replace(api.PretrainConfig.preset("tiny"), max_steps=4, val_every_steps=2)
    run = api.pretrain(data, tmp_path / "run", cfg, accelerator="cpu")
    assert run.steps == 4 and run.run.complete and "val/loss" in run.metrics
    # the run's own settings file reads back to the same settings
    assert api.load_settings(api.PretrainConfig, run.run.settings) == cfg

    loc = api.localize(
        data,
        run,
        tmp_path / "loc",
        api.LocalizeConfig(
            split="test",
            num_poses=100,
            max_queries=2,
            figures=0,
            chance_draws=10,
            modalities=["multi"],
            accelerator="cpu",
        ),
    )
    assert set(loc.summaries) == {"ransac-multi", "chance"}
    assert json.loads((tmp_path / "loc" / "summary.json").read_text()) == loc.summaries
    assert api.LocalizeRun(tmp_path / "loc").complete

    opts = api.FinetuneConfig(max_steps=4, val_every=2, batch_size=2, hidden=8, progress=False, accelerator="cpu")
    ft = api.finetune(data, run, tmp_path / "ft", opts)
    control = api.finetune(data, run, tmp_path / "ft-random", replace(opts, mode="random"))
    assert ft.run.complete and ft.report["steps"] == 4 and control.report["mode"] == "random"
    assert set(ft.report["classes"]) == set(control.report["classes"])

    rebuilt = api.report(ft, baselines=[control], tsne_per_class=5)
    assert rebuilt["mean_recall"] == ft.report["mean_recall"]
    assert (tmp_path / "ft" / "report.md").is_file()
