"""snapseg.app.html_report: escaping, missing values, number formatting and the missing-figure error, read back
with the standard library's HTML parser (no browser)."""

from html.parser import HTMLParser

import pytest

from snapseg.app.html_report import Section, Table, render, write_page


class _Page(HTMLParser):
    """Start tags (with attributes) and the text of every element, in document order."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.tags: list[tuple[str, dict]] = []
        self.text: list[tuple[str, str]] = []  # (innermost open tag, text)
        self._open: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        if tag not in ("img", "meta"):
            self._open.append(tag)

    def handle_endtag(self, tag):
        assert self._open and self._open[-1] == tag, (self._open, tag)  # well nested
        self._open.pop()

    def handle_data(self, data):
        if data.strip():
            self.text.append((self._open[-1] if self._open else "", data.strip()))


def _parse(page: str) -> _Page:
    p = _Page()
    p.feed(page)
    p.close()
    assert p._open == []
    return p


EVIL = "<script>alert(\"x\")</script> & 'q'"


def _sections(figure: str = "figs/a.png") -> list[Section]:
    table = Table(["name <b>", "value & more"], [[EVIL, 1.23456], ["none", None], [7, "<i>"]], caption="cap <u>")
    return [Section("first <h1>", EVIL, [table], [(figure, 'caption "quoted" <img>')]), Section("second")]


def test_render_escapes_every_user_string_and_shows_missing_values():
    page = render("title <script>", _sections())
    p = _parse(page)
    tags = [t for t, _ in p.tags]
    assert "script" not in tags and "b" not in tags and "u" not in tags and "i" not in tags
    assert tags.count("h1") == 1 and tags.count("h2") == 2 and tags.count("table") == 1
    assert tags.count("tr") == 4 and tags.count("th") == 2 and tags.count("td") == 6 and tags.count("img") == 1
    text = p.text
    assert ("title", "title <script>") in text and ("h1", "title <script>") in text
    assert ("h2", "first <h1>") in text and ("p", EVIL) in text and ("caption", "cap <u>") in text
    assert [t for tag, t in text if tag == "th"] == ["name <b>", "value & more"]
    # cells: strings escaped, floats to 3 decimals, ints as they are, None as an em dash
    assert [t for tag, t in text if tag == "td"] == [EVIL, "1.235", "none", "\u2014", "7", "<i>"]
    (img,) = [a for t, a in p.tags if t == "img"]
    assert img == {"src": "figs/a.png", "alt": 'caption "quoted" <img>'}
    assert ("figcaption", 'caption "quoted" <img>') in text
    # a section without text, tables or figures is only its heading
    assert page.split("<h2>second</h2>")[1].strip() == "</body></html>"


def test_write_page_refuses_a_missing_figure_and_writes_nothing(tmp_path):
    path = tmp_path / "report" / "index.html"
    with pytest.raises(FileNotFoundError, match="figure figs/a.png does not exist"):
        write_page(path, "t", _sections())
    assert not path.exists()
    (tmp_path / "report" / "figs").mkdir(parents=True)
    (tmp_path / "report" / "figs" / "a.png").write_bytes(b"\x89PNG")
    assert write_page(path, "t", _sections()) == path
    assert path.read_text() == render("t", _sections())
    with pytest.raises(FileNotFoundError, match="figure figs/b.png"):  # relative to the page's folder
        write_page(path, "t", _sections("figs/b.png"))
    assert path.read_text() == render("t", _sections())  # the old page is left as it was
