"""The demo calls each stage's typed entry point with the settings that `snapseg <stage>` resolves from the flags the
demo passed when it ran the stages through the command line (the same presets, values and mapper overrides, so
the same numbers), writing the same folders; a bad demo flag is one line and exit status 2 before any stage runs."""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

import pytest

from snapseg.app import demo, demo_stages
from snapseg.app.cli import COMMANDS, _output_folder, build_parser, main
from snapseg.data.outputs import PretrainRun

MINUTES = 3.21749  # a training budget as the plan hands it out (the CLI took it to the hundredth)


def _demo_args(*flags: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    demo.add_arguments(p)
    return p.parse_args(list(flags))


def _cli(argv: list[str]):
    """(settings, output folder) `snapseg` resolves from ``argv``."""
    args = build_parser(argv[0]).parse_args(argv)
    module = importlib.import_module(COMMANDS[argv[0]][0])
    return module.settings(args), Path(_output_folder(module, args))


# The argv the demo built before it called the entry points (snapseg/app/demo.py, issue 36).
def _backbone_flags(backbone):
    return [a for k, v in demo_stages.backbone_overrides(backbone).items() for a in ("--set", f"mapper.{k}={v}")]


def _old_argv(name: str, a: argparse.Namespace, o: Path, m: float) -> list[str]:
    cache = str(PretrainRun(o / "pretrain").frozen_cache)
    if name == "synth":
        segments = ["--segments", str(a.segments)] if a.segments else []
        return ["synth", "--out", str(o / "data"), "--preset", a.preset, "--seed", str(a.seed), *segments,
                "--workers", str(a.workers)]  # fmt: skip
    if name == "rasterize":
        return ["rasterize", "--data", str(o / "data"), "--workers", str(a.workers)]
    if name == "pretrain":
        steps = ["--max-steps", str(a.pretrain_steps)] if a.pretrain_steps else []
        return ["pretrain", "--data", str(o / "data"), "--out", str(o / "pretrain"), "--preset", a.pretrain_preset,
                "--max-minutes", f"{m:.2f}", *steps, *_backbone_flags(a.backbone)]  # fmt: skip
    if name == "localize":
        queries = ["--max-queries", str(a.max_queries)] if a.max_queries else []
        return ["localize", "--data", str(o / "data"), "--mapper", str(o / "pretrain"), "--out", str(o / "localize"),
                "--overwrite", "--solvers", a.solvers, "--modalities", "multi,streetview,aerial", "--random-control",
                "--imagenet-control", "--frozen-cache", cache, "--preset", "cpu", *queries]  # fmt: skip
    mode = {"finetune-random": ["--random-init"], "finetune-imagenet": ["--imagenet-init"]}.get(name, [])
    mode = ["--from-scratch"] if name == "finetune-scratch" else mode
    if name in ("finetune-random", "finetune-imagenet"):
        budget = ["--max-steps", str(json.loads((o / "finetune-pretrained" / "report.json").read_text())["steps"])]
    else:
        budget = ["--max-minutes", f"{m:.2f}", *(["--max-steps", str(a.finetune_steps)] if a.finetune_steps else [])]
    return ["finetune", "--data", str(o / "data"), "--mapper", str(o / "pretrain"), "--out", str(o / name),
            "--train-fraction", str(a.train_fraction), "--preset", "cpu", "--frozen-cache", cache, *mode,
            *budget]  # fmt: skip


E2E = ["--preset", "tiny", "--segments", "3", "--pretrain-preset", "tiny", "--backbone", "efficientnet_lite0",
       "--pretrain-steps", "10", "--finetune-steps", "6", "--max-queries", "2", "--workers", "1",
       "--solvers", "ransac,voting"]  # fmt: skip


@pytest.mark.parametrize(
    "flags",
    [[], E2E, ["--backbone", "bit_resnet", "--train-fraction", "0.25", "--max-queries", "0", "--seed", "3"]],
    ids=["defaults", "e2e", "bit"],
)
def test_every_stage_gets_the_settings_and_folder_of_its_command(flags, tmp_path, monkeypatch):
    monkeypatch.setattr(demo_stages, "bars_enabled", lambda: True)  # as a `snapseg <stage>` run without -q
    a, o = _demo_args(*flags), tmp_path / "out"
    (o / "finetune-pretrained").mkdir(parents=True)
    (o / "finetune-pretrained" / "report.json").write_text(json.dumps({"steps": 37}))
    for st in demo_stages.stages():
        call = st.call(a, o, MINUTES)
        settings, folder = _cli(_old_argv(st.name, a, o, MINUTES))
        assert call.settings == settings, st.name
        assert call.folder.absolute() == folder.absolute(), st.name
    assert demo_stages.stages()[1].call(a, o, MINUTES).options == {"workers": a.workers}


def test_the_console_line_names_the_preset_and_what_the_demo_changed(tmp_path):
    a, o = _demo_args(*E2E), tmp_path
    pretrain = next(s for s in demo_stages.stages() if s.name == "pretrain").call(a, o, MINUTES).describe()
    assert pretrain.startswith("PretrainConfig preset tiny, ")
    assert "max_minutes=3.22" in pretrain and "max_steps=10" in pretrain
    assert "mapper.backbone=efficientnet_lite0" in pretrain and "mapper.backbone_weights=imagenet" in pretrain
    localize = next(s for s in demo_stages.stages() if s.name == "localize").call(a, o, MINUTES).describe()
    assert localize.startswith("LocalizeConfig preset cpu, solvers=ransac,voting") and "max_queries=2" in localize
    assert "modalities" not in localize  # the preset's own: not a change


@pytest.mark.parametrize(
    "flags, where",
    [
        (["--solvers", "ransac,sift"], "solvers"),
        (["--pretrain-steps", "-1"], "--pretrain-steps"),
        (["--train-fraction", "1.5"], "--train-fraction"),
        (["--backbone", "resnet9000"], "backbone"),
        (["--workers", "0"], "workers"),
    ],
)
def test_a_bad_demo_flag_is_one_line_exit_2_before_any_stage(flags, where, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["demo", "--out", str(out), *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("snapseg demo: error: ") and where in err[0], err
    assert not out.exists()
