"""Progress off a terminal: whole lines at most every LINE_SECONDS and one at the end, never a carriage
return; -q turns bars off and notes down to warnings."""

import io
import logging

import pytest

from snapseg.infra import progress


@pytest.fixture
def clock(monkeypatch):
    now = [0.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: now[0])
    return now


def test_plain_lines_off_a_terminal(clock, monkeypatch):
    out = io.StringIO()
    monkeypatch.setattr(progress, "LINE_SECONDS", 10.0)
    bar = progress.bar(total=100, desc="work", file=out, mininterval=0, miniters=1)
    for _ in range(100):
        clock[0] += 1.0  # one update per simulated second
        bar.update(1)
    bar.close()
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 10 and lines[-1].startswith("work: 100%")  # at 10, 20, ..., 100 s; the end not twice
    assert all(line.startswith("work:") for line in lines)


def test_quiet_disables_bars_and_notes(capsys):
    try:
        progress.configure(-1)
        assert progress.bar(total=3).disable
        progress.log.info("note: hidden")
        progress.log.warning("shown")
        err = capsys.readouterr().err
        assert "hidden" not in err and "shown" in err
    finally:
        progress.configure(0)
    assert progress.log.level == logging.INFO and progress.bars_enabled()
