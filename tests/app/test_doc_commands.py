"""The docs say what is true: every `snapseg` line in a fenced code block of README.md and docs/*.md is a
command line today's CLI parses (each subcommand's own argparse parser, as `snapseg` builds it), and no doc
points at files a user of the repository does not have."""

from __future__ import annotations

import contextlib
import io
import re
import shlex
from pathlib import Path

import pytest

from snapseg.app.cli import COMMANDS, build_parser

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NOT_SHELL = {"python", "json", "yaml", "toml"}  # fenced blocks whose `snapseg` lines are not command lines
# a command continued on the next line without a backslash (a synopsis) is read as one line, so that it fails
CONTINUATION = re.compile(r"^\s+(--|\[|-[a-zA-Z]\b|\.\.\.)")


def fenced_commands(path: Path) -> list[tuple[int, str]]:
    """(line number, command) of every `snapseg ...` line in the fenced code blocks of ``path`` (a leading
    ``$ `` prompt dropped, backslash continuations and indented flag continuations joined)."""
    out: list[tuple[int, str]] = []
    fence, lang, pending = None, "", None
    for number, raw in enumerate(path.read_text().splitlines(), 1):
        stripped = raw.strip()
        if fence is None:
            m = re.match(r"^\s*(```+|~~~+)\s*([\w+-]*)", raw)
            if m:
                fence, lang = m.group(1), m.group(2).lower()
            continue
        if stripped.startswith(fence[:3]) and stripped.strip(fence[0]) == "":
            fence, pending = None, None
            continue
        if lang in NOT_SHELL:
            continue
        if pending is not None and (pending[1].endswith("\\") or CONTINUATION.match(raw)):
            pending[1] = pending[1].removesuffix("\\") + " " + stripped
            continue
        line = stripped.removeprefix("$ ")
        if line.startswith("snapseg ") or line == "snapseg":
            pending = [number, line]
            out.append(pending)
        else:
            pending = None
    return [(n, c) for n, c in out]


LINES = [(p, n, c) for p in DOCS for n, c in fenced_commands(p)]


def test_the_docs_have_command_lines():
    per_file = {p.name for p, _, _ in LINES}
    assert {"README.md", "import.md", "finetune.md", "localize.md", "demo.md"} <= per_file
    assert len(LINES) > 60


@pytest.mark.parametrize(("path", "number", "command"), LINES, ids=[f"{p.name}:{n}" for p, n, _ in LINES])
def test_doc_command_parses(path, number, command):
    where = f"{path.relative_to(ROOT)}:{number}: {command}"
    argv = shlex.split(command, comments=True)[1:]
    assert argv, f"{where}: no subcommand"
    assert argv[0] in COMMANDS, f"{where}: unknown subcommand {argv[0]!r}"
    assert "-h" not in argv and "--help" not in argv, f"{where}: show a real example, not --help"
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            build_parser(argv[0]).parse_args(argv)
    except SystemExit as e:  # argparse exits 2 on an unknown flag, a missing required one or a bad value
        lines = err.getvalue().strip().splitlines()
        pytest.fail(f"{where}\n  does not parse: {lines[-1] if lines else e}")


OUTSIDE = re.compile(r"\.\./shared|/work/")


@pytest.mark.parametrize("path", DOCS, ids=[p.name for p in DOCS])
def test_doc_points_inside_the_repository(path):
    bad = [
        f"{path.name}:{n}: {line.strip()}"
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if OUTSIDE.search(line)
    ]
    assert not bad, "paths a user of the repository does not have:\n" + "\n".join(bad)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_benchmarks_contents_links_resolve():
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    anchors: set[str] = set()
    for line in text.splitlines():
        m = re.match(r"^#{1,6} (.+)$", line)
        if m:
            slug, k = _slug(m.group(1)), 1
            while slug in anchors:
                slug, k = f"{_slug(m.group(1))}-{k}", k + 1
            anchors.add(slug)
    links = re.findall(r"\]\(#([^)]+)\)", text)
    assert len(links) >= 30, "docs/benchmarks.md has lost its table of contents"
    assert not sorted(set(links) - anchors), "links to no heading of docs/benchmarks.md"
