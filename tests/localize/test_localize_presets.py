"""`snapseg localize --preset cpu|paper`: the presets reach the settings, flags override them, cpu is the default."""

from __future__ import annotations

import yaml

from localize.config import LocalizeConfig
from snapseg.app.cli import main

BASE = ["localize", "--data", "d", "--mapper", "m", "--out", "o", "--print-config"]


def _printed(capsys, *extra: str) -> dict:
    assert main([*BASE, *extra]) == 0
    return yaml.safe_load(capsys.readouterr().out)


def test_cpu_is_the_default_and_the_demos_settings(capsys):
    cfg = _printed(capsys)
    assert cfg == _printed(capsys, "--preset", "cpu")
    # the demo's settings (snapseg demo, issue 25): 5k poses, coarse-to-fine, voting at 10 deg bins
    assert (cfg["num_poses"], cfg["coarse_to_fine"], cfg["num_rotations"], cfg["refine"]) == (5000, True, 36, True)
    assert cfg["preset_name"] == "cpu"
    assert cfg["refine_step"] == [0.2, 0.25]  # the final lattice stays the paper's


def test_paper_is_the_official_evaluation(capsys):
    cfg = _printed(capsys, "--preset", "paper")
    # snap-official-code.md, sections 5.4/5.5: 20 000 samples, 8 retries, grid refinement +-4 m / +-5 deg
    assert (cfg["num_poses"], cfg["retries"], cfg["refine"], cfg["coarse_to_fine"]) == (20_000, 8, True, False)
    assert (cfg["refine_range"], cfg["refine_step"]) == ([4.0, 5.0], [0.2, 0.25])
    assert cfg["preset_name"] == "paper"


def test_flags_config_and_set_override_the_preset(capsys, tmp_path):
    cfg = _printed(capsys, "--preset", "paper", "--num-poses", "123", "--set", "num_rotations=72")
    assert (cfg["num_poses"], cfg["num_rotations"], cfg["refine"]) == (123, 72, True)
    (tmp_path / "l.yaml").write_text("coarse_to_fine: false\n")
    cfg = _printed(capsys, "--config", str(tmp_path / "l.yaml"))
    assert (cfg["coarse_to_fine"], cfg["num_poses"]) == (False, 5000)


def test_unknown_preset_is_one_line_exit_2(capsys):
    assert main([*BASE, "--preset", "gpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--preset" in err and "gpu" in err


def test_preset_function_matches_the_table():
    assert LocalizeConfig.preset("cpu", max_queries=4).max_queries == 4
    assert LocalizeConfig.preset("paper").num_poses == LocalizeConfig().num_poses
