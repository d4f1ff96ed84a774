"""A bench/ script loaded as a module in a test (bench/ is not a package)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench"


def load_bench(script: str, monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    """``bench/<script>`` as a module, registered in sys.modules (for its dataclasses) and with bench/ on the
    path (it imports its neighbours as a script does), both undone after the test."""
    monkeypatch.syspath_prepend(str(BENCH))
    name = script.removesuffix(".py")
    spec = importlib.util.spec_from_file_location(name, BENCH / script)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, name, module)
    spec.loader.exec_module(module)
    return module
