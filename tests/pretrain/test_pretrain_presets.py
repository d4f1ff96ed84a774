"""`snapseg pretrain --preset`: cpu is the default with a 5-minute budget; the preset name is recorded."""

from __future__ import annotations

import yaml

from pretrain.config import PretrainConfig
from pretrain.train import RUNTIME_KEYS
from snapseg.app.cli import main

BASE = ["pretrain", "--data", "d", "--out", "o", "--print-config"]


def _printed(capsys, *extra: str) -> dict:
    assert main([*BASE, *extra]) == 0
    return yaml.safe_load(capsys.readouterr().out)


def test_cpu_is_the_default_five_minutes_at_most_2000_steps(capsys):
    cfg = _printed(capsys)
    assert cfg == _printed(capsys, "--preset", "cpu")
    assert (cfg["max_minutes"], cfg["max_steps"], cfg["preset_name"]) == (5.0, 2000, "cpu")
    paper = _printed(capsys, "--preset", "paper")
    assert (paper["max_minutes"], paper["max_steps"], paper["preset_name"]) == (None, 400_000, "paper")


def test_max_minutes_flag_overrides_and_is_checked(capsys):
    assert _printed(capsys, "--max-minutes", "0.5")["max_minutes"] == 0.5
    assert main(["pretrain", "--data", "d", "--out", "o", "--max-minutes", "0"]) == 2
    assert "--max-minutes" in capsys.readouterr().err


def test_unknown_preset_is_one_line_exit_2(capsys):
    assert main([*BASE, "--preset", "huge"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "huge" in err


def test_a_preset_change_that_changes_training_is_not_a_runtime_change():
    """Resuming a cpu run with --preset paper is refused by the settings mismatch: they differ beyond
    RUNTIME_KEYS; the budget and the label alone may change."""
    cpu, paper = PretrainConfig.preset("cpu").to_dict(), PretrainConfig.preset("paper").to_dict()
    assert {k for k in cpu if cpu[k] != paper[k]} - RUNTIME_KEYS
    assert {"max_minutes", "preset_name"} <= RUNTIME_KEYS
    assert PretrainConfig.from_dict(PretrainConfig.preset("cpu").to_dict()) == PretrainConfig.preset("cpu")
