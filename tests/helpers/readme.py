"""The README's command lines, read from its fenced ``bash`` blocks, so that tests run what the README says."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"
WALKTHROUGH = "### Your own data, step by step"


def bash_blocks(text: str) -> list[tuple[str, list[str]]]:
    """(heading of the section, command lines) of every ```bash block; comments and blank lines dropped,
    backslash continuations joined."""
    blocks, heading, lines, inside = [], "", [], False
    for raw in text.splitlines():
        if not inside and raw.startswith("#"):
            heading = raw.strip()
        if raw.strip().startswith("```"):
            if inside:
                blocks.append((heading, _commands(lines)))
            inside, lines = (not inside and raw.strip() == "```bash"), []
            continue
        if inside:
            lines.append(raw)
    return blocks


def _commands(lines: list[str]) -> list[str]:
    joined = re.sub(r"\\\n\s*", " ", "\n".join(lines))
    out = []
    for line in joined.splitlines():
        words = shlex.split(line, comments=True)
        if words:
            out.append(shlex.join(words))
    return out


def snapseg_commands(section: str | None = None) -> list[list[str]]:
    """Every ``snapseg ...`` line of the README (of one section when given), as argv lists without the
    leading ``snapseg``."""
    cmds = []
    for heading, block in bash_blocks(README.read_text()):
        if section is not None and heading != section:
            continue
        cmds += [shlex.split(c)[1:] for c in block if c.startswith("snapseg ")]
    return cmds
