"""bench/gpu_check.py on the CPU at tiny sizes: every figure printed, positive, with the device and the paper's number."""

from __future__ import annotations

import json
import re
from types import ModuleType

import pytest

from helpers.bench_scripts import load_bench


@pytest.fixture
def gpu_check(monkeypatch) -> ModuleType:
    return load_bench("gpu_check.py", monkeypatch)


@pytest.mark.usefixtures("one_thread")
def test_every_figure_is_printed_and_positive_on_the_cpu(gpu_check, capsys, tmp_path):
    out = tmp_path / "figures.json"
    # no --tiny: the CPU device chooses the tiny sizes by itself
    argv = ["--device", "cpu", "--warmup", "0", "--repeats", "1", "--train-steps", "1", "--json", str(out)]
    figures = gpu_check.main(argv)
    text = capsys.readouterr().out

    assert list(figures) == list(gpu_check.FIGURES)
    for name in gpu_check.FIGURES:
        lines = [line for line in text.splitlines() if line.startswith(f"{name}: ")]
        assert len(lines) == 1, name
        m = re.match(rf"{name}: (\S+) \S.* on cpu \(\d+ torch threads\) \(.+\) \| paper: .+", lines[0])
        assert m, lines[0]
        assert float(m.group(1)) > 0 and figures[name] > 0, lines[0]
    assert "tiny scale" in text and "16x32 cells" in text and "tiny sizes" in text
    assert "backbone_weights=none" in text
    assert figures["query_ms"] == pytest.approx(figures["query_bev_ms"] + figures["pose_search_ms"])

    saved = json.loads(out.read_text())
    assert saved["scale"] == "tiny" and saved["device"].startswith("cpu")
    assert {k: v["value"] for k, v in saved["figures"].items()} == figures


def test_scales(gpu_check):
    paper, tiny = gpu_check.scale_of("paper"), gpu_check.scale_of("tiny", map_views=3)
    assert paper.tile.shape == (80, 320) and paper.image_size == (684, 456) and paper.map_views == 36
    assert tiny.map_views == 3
    with pytest.raises(ValueError):
        gpu_check.scale_of("huge")
