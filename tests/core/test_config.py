"""Stage settings: flags derived from the dataclasses, --config / --set / --print-config, round trips."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import pytest

from snapseg.app.cli import COMMANDS, build_parser, main
from snapseg.infra import settings as settings_io
from snapseg.infra.errors import InputError


@dataclass
class Inner:
    width: int = 8  # channels
    names: list[str] = field(default_factory=lambda: ["a", "b"])


@dataclass
class Outer:
    inner: Inner = field(default_factory=Inner)
    # learning rate
    # of the optimiser
    lr: float = 0.1
    pair: tuple[float, float] | None = None  # metres, degrees
    flag: bool = True
    steps: int = 3


def _args(argv):
    import argparse

    p = argparse.ArgumentParser()
    settings_io.add_settings_arguments(p, Outer, Outer(), {"steps": "max_steps"})
    return p.parse_args(argv)


def test_flags_from_fields_with_comments_as_help():
    import argparse

    p = argparse.ArgumentParser()
    settings_io.add_settings_arguments(p, Outer, Outer())
    help_ = p.format_help()
    assert "--lr LR" in help_ and "learning rate of the optimiser (default: 0.1)" in help_
    assert "--pair A,B" in help_ and "metres, degrees" in help_ and "--no-flag" in help_
    assert "--inner" not in help_  # nested settings only through --set


def test_precedence_base_file_flags_set(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("lr: 0.5\nsteps: 9\ninner:\n  width: 4\n")
    got = settings_io.resolve(
        Outer,
        _args(
            [
                "--config",
                str(f),
                "--max-steps",
                "11",
                "--pair",
                "1,2",
                "--no-flag",
                "--set",
                "inner.names=[x]",
                "--set",
                "lr=0.25",
            ]
        ),
        Outer(),
    )
    assert got == Outer(Inner(4, ["x"]), 0.25, (1.0, 2.0), False, 11)


def test_unknown_keys_and_wrong_types_are_named(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"inner": {"widht": 3}, "lr": 1}))
    with pytest.raises(InputError, match=r"unknown setting\(s\) inner\.widht"):
        settings_io.resolve(Outer, _args(["--config", str(f)]), Outer())
    with pytest.raises(InputError, match="steps: expected an integer"):
        settings_io.resolve(Outer, _args(["--set", "steps=2.5"]), Outer())
    with pytest.raises(InputError, match="pair: expected 2 values"):
        settings_io.resolve(Outer, _args(["--set", "pair=[1,2,3]"]), Outer())
    with pytest.raises(InputError, match="KEY=VALUE"):
        settings_io.resolve(Outer, _args(["--set", "lr"]), Outer())
    assert settings_io.resolve(Outer, _args(["--set", "pair=null"]), Outer(pair=(1.0, 1.0))).pair is None


def test_pretrain_print_config_round_trip_and_run_json_accepted_back(tmp_path, capsys):
    from pretrain.config import PretrainConfig

    assert (
        main(
            [
                "pretrain",
                "--print-config",
                "--preset",
                "tiny",
                "--set",
                "mapper.feature_dim=12",
                "--val-every",
                "3",
                "--exclude-near-gt",
                "0.5,1",
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    (tmp_path / "p.yaml").write_text(printed)
    assert main(["pretrain", "--print-config", "--config", str(tmp_path / "p.yaml")]) == 0
    assert capsys.readouterr().out == printed
    want = PretrainConfig.preset("tiny")
    want.mapper.feature_dim, want.val_every_steps, want.exclude_near_gt = 12, 3, (0.5, 1.0)
    (tmp_path / "pretrain.json").write_text(want.to_json())  # what a run writes
    assert main(["pretrain", "--print-config", "--config", str(tmp_path / "pretrain.json")]) == 0
    assert capsys.readouterr().out == printed
    assert main(["pretrain", "--print-config", "--set", "mapper.nope=1"]) == 2
    assert "mapper.nope" in capsys.readouterr().err


def test_every_command_with_settings_takes_config_and_consistent_names():
    """Walks the command registry: one flag name per concept, and --config/--set/--print-config wherever a
    stage has settings."""
    for name in COMMANDS:
        parser = build_parser(name)
        sub = next(a for a in parser._actions if hasattr(a, "choices") and isinstance(a.choices, dict)).choices[name]
        flags = {o for a in sub._actions for o in a.option_strings}
        nested = [a.choices for a in sub._actions if isinstance(getattr(a, "choices", None), dict)]
        for choices in nested:  # import's sources
            for p in choices.values():
                flags |= {o for a in p._actions for o in a.option_strings}
        assert not flags & {"--dataset", "--device", "--num-workers"}, name
        if name in ("synth", "rasterize", "pretrain", "localize", "finetune", "report", "layout", "import"):
            assert {"--config", "--set", "--print-config"} <= flags, name
