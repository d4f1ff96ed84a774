"""A static, self-contained HTML page (no server, no scripts from the internet) from tables and figures."""

from __future__ import annotations

import html
from dataclasses import dataclass, field
from pathlib import Path

from snapseg.infra.atomic import write_text


@dataclass
class Table:
    """A table: ``header`` (names) and ``rows`` (cells: str, int, float or None shown as an em dash)."""

    header: list[str]
    rows: list[list]
    caption: str = ""


@dataclass
class Section:
    title: str
    text: str = ""
    tables: list[Table] = field(default_factory=list)
    figures: list[tuple[str, str]] = field(default_factory=list)  # (relative image path, caption)


def _cell(v) -> str:
    if v is None:
        return "&mdash;"
    if isinstance(v, float):
        return f"{v:.3f}"
    return html.escape(str(v))


def render(title: str, sections: list[Section]) -> str:
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title>",
        "<style>body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em;color:#222}"
        "table{border-collapse:collapse;margin:0.5em 0 1em}td,th{border:1px solid #bbb;padding:3px 8px;"
        "text-align:right}th{background:#eee}td:first-child,th:first-child{text-align:left}"
        "figure{display:inline-block;margin:0.5em;vertical-align:top}img{max-width:100%;border:1px solid #ddd}"
        "figcaption{font-size:90%;color:#555}</style>",
        "</head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    for s in sections:
        parts.append(f"<h2>{html.escape(s.title)}</h2>")
        if s.text:
            parts.append(f"<p>{html.escape(s.text)}</p>")
        for t in s.tables:
            parts.append("<table>")
            if t.caption:
                parts.append(f"<caption>{html.escape(t.caption)}</caption>")
            parts.append("<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in t.header) + "</tr>")
            for r in t.rows:
                parts.append("<tr>" + "".join(f"<td>{_cell(v)}</td>" for v in r) + "</tr>")
            parts.append("</table>")
        for src, cap in s.figures:
            parts.append(
                f'<figure><img src="{html.escape(src)}" alt="{html.escape(cap)}">'
                f"<figcaption>{html.escape(cap)}</figcaption></figure>"
            )
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_page(path: str | Path, title: str, sections: list[Section]) -> Path:
    """Write the page atomically; every figure path must exist relative to the page's folder."""
    path = Path(path)
    for s in sections:
        for src, _ in s.figures:
            if not (path.parent / src).is_file():
                raise FileNotFoundError(f"{path}: figure {src} does not exist")
    write_text(path, render(title, sections))
    return path
