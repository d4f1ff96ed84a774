"""The tables of an HTML report page as text cells, and the page's number format."""

from __future__ import annotations

from html.parser import HTMLParser


class Rows(HTMLParser):
    """The text cells of every table row of a page, in order."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.rows: list[list[str]] = []
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        if tag == "tr":
            self.rows.append([])
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self.rows[-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


FMT = lambda v: "\u2014" if v is None else f"{v:.3f}"  # noqa: E731  (the page's number format)


def tables(page: str) -> list[list[list[str]]]:
    """The rows (cells as text) of every table of a page, table by table."""
    tables = [t.split("</table>")[0] for t in page.split("<table>")[1:]]
    out = []
    for t in tables:
        parser = Rows()
        parser.feed(t)
        out.append([r for r in parser.rows if r])
    return out
