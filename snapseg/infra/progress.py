"""Progress and messages: bars on a terminal, plain lines elsewhere, levels from ``-v`` / ``-q``.

On a terminal, tqdm bars. Where stderr is not a terminal (a log file, CI), the same bar is written as one
plain line every :data:`LINE_SECONDS` seconds and at its end, never as carriage-return redraws. ``-q``
turns bars and notes off; ``-v`` adds debug messages. Notes go through :mod:`logging` (logger
``snapseg``) to stderr; a command's result lines go to stdout.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Iterable
from typing import Any

LINE_SECONDS = 10.0
log = logging.getLogger("snapseg")
_state = {"bars": True}


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is at emit time (pytest and notebooks swap it)."""

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def configure(verbosity: int = 0) -> None:
    """``verbosity``: -1 (``-q``: warnings only, no bars), 0 (notes), 1+ (``-v``: debug)."""
    level = logging.WARNING if verbosity < 0 else logging.DEBUG if verbosity > 0 else logging.INFO
    log.setLevel(level)
    if not any(getattr(h, "_snapseg", False) for h in log.handlers):
        h = _StderrHandler()
        h.setFormatter(logging.Formatter("%(message)s"))
        h._snapseg = True  # type: ignore[attr-defined]
        log.addHandler(h)
        log.propagate = False
    _state["bars"] = verbosity >= 0


def bars_enabled() -> bool:
    return _state["bars"]


class _Silent:
    def write(self, _: str) -> None:
        pass

    def flush(self) -> None:
        pass


def _plain_class():
    from tqdm.auto import tqdm  # lazy: tqdm (0.2 s); `snapseg --help` reaches this module

    class PlainBar(tqdm):
        """tqdm that prints its status as a whole line at most every LINE_SECONDS, and once when it ends."""

        def __init__(self, *args: Any, **kw: Any):
            kw.setdefault("mininterval", LINE_SECONDS)
            kw.setdefault("ascii", True)
            self._last_line, self._written_n = time.monotonic(), -1
            super().__init__(*args, **kw)

        def display(self, msg: str | None = None, pos: int | None = None) -> bool:
            now = time.monotonic()
            if now - self._last_line >= LINE_SECONDS and self.n != self._written_n:
                self._line(now)
            return True

        def _line(self, now: float) -> None:
            self._last_line, self._written_n = now, self.n
            self.fp.write(self.format_meter(**self.format_dict) + "\n")
            self.fp.flush()

        def close(self) -> None:
            if not self.disable and self.n and self.n != self._written_n:
                self._line(time.monotonic())  # the final state, once
            self.fp = _Silent()  # tqdm's own close writes a carriage return: not here
            super().close()

    return PlainBar


def bar(iterable: Iterable | None = None, *, enabled: bool = True, **kw: Any):
    """A progress bar (tqdm's arguments); off when ``enabled`` is False or after ``-q``."""
    from tqdm.auto import tqdm  # lazy: tqdm (0.2 s); `snapseg --help` reaches this module

    if not (enabled and bars_enabled()):
        return tqdm(iterable, disable=True, **kw)
    if sys.stderr.isatty():
        return tqdm(iterable, **kw)
    return _plain_class()(iterable, **kw)


configure()  # notes are shown by default, also to Python API users; the CLI re-configures from -v / -q
