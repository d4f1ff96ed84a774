"""`snapseg finetune --preset cpu|paper`: values reach the settings, flags override them, resume rules hold."""

from __future__ import annotations

import dataclasses

import yaml

from finetune.config import PRESETS, RUNTIME_OPTIONS, FinetuneConfig
from snapseg.app.cli import main

BASE = ["finetune", "--data", "d", "--mapper", "m", "--out", "o", "--print-config"]


def _printed(capsys, *extra: str) -> dict:
    assert main([*BASE, *extra]) == 0
    return yaml.safe_load(capsys.readouterr().out)


def test_cpu_is_the_default_a_few_minutes(capsys):
    cfg = _printed(capsys)
    assert cfg == _printed(capsys, "--preset", "cpu")
    assert (cfg["max_minutes"], cfg["max_steps"], cfg["val_every"], cfg["preset_name"]) == (3.0, 1000, 100, "cpu")


def test_paper_is_5k_iterations(capsys):
    # snap-paper.tex, appendix "Semantic fine-tuning": 5k iterations, the checkpoint of lowest val loss kept
    cfg = _printed(capsys, "--preset", "paper")
    assert (cfg["max_steps"], cfg["max_minutes"], cfg["preset_name"]) == (5000, None, "paper")


def test_flags_override_the_preset(capsys):
    cfg = _printed(capsys, "--preset", "paper", "--max-minutes", "1.5", "--set", "lr=0.01")
    assert (cfg["max_minutes"], cfg["lr"], cfg["max_steps"]) == (1.5, 0.01, 5000)
    assert _printed(capsys, "--max-steps", "7")["max_steps"] == 7


def test_unknown_preset_is_one_line_exit_2(capsys):
    assert main([*BASE, "--preset", "fast"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--preset" in err and "fast" in err


def test_presets_differ_only_in_runtime_options():
    """A run may resume under the other preset: what one training step does is the same in both."""
    cpu, paper = (dataclasses.asdict(PRESETS[n]()) for n in ("cpu", "paper"))
    differ = {k for k in cpu if cpu[k] != paper[k]}
    assert differ and differ <= set(RUNTIME_OPTIONS)
    assert "preset_name" in RUNTIME_OPTIONS
    assert FinetuneConfig.preset("cpu", seed=3).seed == 3
