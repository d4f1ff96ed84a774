"""Code shape rules of docs/architecture.md: no function over 60 lines (data tables declared here aside)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("snapseg", "rasterize", "pretrain", "localize", "finetune")
MAX_LINES = 60
# Functions that are a data table (one record per entry), exempt from MAX_LINES.
TABLES = {"snapseg/app/demo_stages.py:stages"}


def long_functions(root: Path) -> list[str]:
    """``path:function (lines)`` of every function longer than MAX_LINES, nested ones included."""
    out = []
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    lines = node.end_lineno - node.lineno + 1
                    name = f"{path.relative_to(root)}:{node.name}"
                    if lines > MAX_LINES and name not in TABLES:
                        out.append(f"{name} ({lines} lines)")
    return out


def test_no_function_is_over_60_lines():
    assert long_functions(ROOT) == []


def test_a_long_function_is_found(tmp_path):
    pkg = tmp_path / "snapseg"
    pkg.mkdir()
    (pkg / "long.py").write_text("def f():\n" + "    x = 1\n" * MAX_LINES)
    (pkg / "short.py").write_text("def g():\n" + "    x = 1\n" * (MAX_LINES - 1))
    assert long_functions(tmp_path) == [f"snapseg/long.py:f ({MAX_LINES + 1} lines)"]
