"""The `snapseg` command line: light start-up, the subcommand list, `snapseg validate` exit codes."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from snapseg.app.cli import COMMANDS, main
from snapseg.data.images import write_image


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name, (_, help_) in COMMANDS.items():
        assert name in out and help_ in out
    assert {"synth", "validate", "rasterize", "pretrain", "localize", "finetune", "report", "demo"} <= set(COMMANDS)


def test_no_command_prints_help(capsys):
    assert main([]) == 0
    assert "validate" in capsys.readouterr().out


def test_help_does_not_import_torch():
    code = (
        "import sys, contextlib, io, snapseg.app.cli\n"
        "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
        "    try:\n"
        "        snapseg.app.cli.main(['--help'])\n"
        "    except SystemExit as e:\n"
        "        assert e.code == 0\n"
        "assert 'validate' in out.getvalue()\n"
        "heavy = sorted(m for m in ('torch', 'lightning', 'open3d') if m in sys.modules)\n"
        "assert not heavy, heavy\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def test_validate_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["validate", "--help"])
    assert e.value.code == 0
    assert "--images" in capsys.readouterr().out


def test_validate_good_dataset_exits_0(tiny_dataset, capsys):
    assert main(["validate", "--data", str(tiny_dataset), "--images"]) == 0
    out = capsys.readouterr().out
    assert "ok (1 segments, 2 queries" in out


def _break_fx(root):
    seg = root / "segments" / "seg0" / "segment.json"
    doc = json.loads(seg.read_text())
    doc["views"][1]["camera"]["fx"] = float("nan")
    seg.write_text(json.dumps(doc))
    return seg


def _drop_query_image(root):
    (root / "images" / "q0.png").unlink()
    return root / "queries.jsonl"


def _truncate_index(root):
    (root / "dataset.json").write_text("{")
    return root / "dataset.json"


@pytest.mark.parametrize(
    "make_bad, expect",
    [
        (_break_fx, "segment.json: views[1][v1].camera.fx: must be finite"),
        (_drop_query_image, "queries.jsonl: line 1.view[q0].image: file 'images/q0.png' does not exist"),
        (_truncate_index, "dataset.json: not valid JSON"),
    ],
)
def test_validate_bad_dataset_exits_2_with_one_line(tiny_dataset, capsys, make_bad, expect):
    bad_file = make_bad(tiny_dataset)
    assert main(["validate", "--data", str(tiny_dataset)]) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    lines = cap.err.splitlines()
    assert len(lines) == 1, cap.err
    assert lines[0].startswith(f"snapseg validate: error: {bad_file}: ")
    assert expect in lines[0]


def test_validate_images_checks_decoded_size(tiny_dataset, capsys):
    write_image(tiny_dataset / "images" / "v0.png", np.zeros((5, 5, 3), np.uint8))
    assert main(["validate", "--data", str(tiny_dataset)]) == 0  # sizes are only checked with --images
    assert main(["validate", "--data", str(tiny_dataset), "--images"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("v0.png: size 5x5 differs from its camera") and "\n" not in err


def test_validate_missing_folder(tmp_path, capsys):
    assert main(["validate", "--data", str(tmp_path / "absent")]) == 2
    assert "dataset folder does not exist" in capsys.readouterr().err


def test_an_existing_out_is_never_silently_replaced(tmp_path, capsys):
    """Stages that cannot resume refuse an existing --out unless --overwrite; the folder is left as it was."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    cases = [
        ["localize", "--data", str(tmp_path / "d"), "--mapper", str(tmp_path / "m"), "--out", str(out)],
        ["import", "opensfm", str(tmp_path / "r.json"), "--out", str(out)],
    ]
    for argv in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "--overwrite" in err and str(out) in err
        assert [p.name for p in out.iterdir()] == ["mine.txt"] and (out / "mine.txt").read_text() == "keep"


def test_quiet_and_verbose_after_an_importer_name():
    from snapseg.app.cli import build_parser

    parse = build_parser("import").parse_args
    assert parse(["import", "points", "f.las", "--data", "d", "--classes", "asprs", "-q"]).quiet is True
    assert parse(["import", "-q", "points", "f.las", "--data", "d", "--classes", "asprs"]).quiet is True
    assert parse(["import", "points", "f.las", "--data", "d", "--classes", "asprs"]).quiet is False
    assert parse(["import", "colmap", "m", "--images", "i", "--out", "o", "-vv"]).verbose == 2
