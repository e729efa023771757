"""The page's building blocks: escaping, tables, embedded JSON, the external-reference check, figures."""

from __future__ import annotations

import json
import re

from hypothesis import given, strategies as st

from pipelines.report.figures import PNG_SIGNATURE, figure, figure_png, png_img
from pipelines.report.html import Raw, esc, external_references, json_script, page, table


def test_esc() -> None:
    assert esc('<a href="x">&') == "&lt;a href=&quot;x&quot;&gt;&amp;"
    assert esc("see https://x.org") == "see https:&#47;&#47;x.org" and esc(None) == ""
    assert esc(Raw("<b>")) == "<b>" and esc(3.5) == "3.5"


def test_table_escapes_cells_but_not_raw_fragments() -> None:
    html = table(["a<", "b"], [["<i>", Raw("<b>ok</b>")]], caption="c&", id="t1", numeric=[1])
    assert '<table class="data" id="t1"><caption>c&amp;</caption>' in html
    assert "<th>a&lt;</th>" in html and '<td class="num"><b>ok</b></td>' in html and "<td>&lt;i&gt;</td>" in html


@given(st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.text()),
                    lambda kids: st.one_of(st.lists(kids, max_size=4), st.dictionaries(st.text(max_size=5), kids,
                                                                                        max_size=4)), max_leaves=12))
def test_json_script_round_trips_and_cannot_break_out(data) -> None:
    html = json_script("d", data)
    body = re.fullmatch(r'<script type="application/json" id="d">(.*)</script>\n', html, re.S).group(1)
    assert json.loads(body) == data
    assert "<" not in body and ">" not in body and "://" not in body


def test_json_script_escapes_script_end_and_urls() -> None:
    html = json_script("d", {"x": "</script><script>alert(1)</script>", "u": "https://a.b"})
    assert "</script><script>" not in html and "https://" not in html


def test_external_references_finds_what_a_browser_would_fetch() -> None:
    assert external_references(page("t", [("a", "A", "<p>hi</p>")])) == []
    assert external_references('<img src="data:image/png;base64,AA"><a href="#x">x</a>') == []
    bad = ('<img src="pic.png"><a href="https://x.org">x</a><link href="s.css">'
           '<style>body{background:url(a.png)}@import "b.css";</style><div style="background: url(\'c.png\')"></div>')
    found = external_references(bad)
    assert 'src="pic.png' in found and "https://" in found and 'href="s.css' in found
    assert "url(a.png" in found and "@import" in found and "url('c.png" in found
    # text that merely mentions src= (escaped user data) is not a reference
    assert external_references("<td>src=foo.png</td>") == []


def test_page_structure() -> None:
    html = page("T<", [("one", "One", "<p>1</p>"), ("two", "Two", "<p>2</p>")], [json_script("data-one", [1])])
    assert html.startswith("<!DOCTYPE html>") and "<title>T&lt;</title>" in html
    assert '<meta name="generator" content="datakit report">' in html
    assert html.index('<section id="one">') < html.index('<section id="two">') < html.index('id="data-one"')
    assert '<a href="#one">One</a>' in html


def test_figures_are_deterministic_pngs() -> None:
    def draw() -> bytes:
        with figure(2, 1.5) as (fig, ax):
            ax.plot([0, 1, 2], [1, 0, 1])
            ax.set_title("t")
            return figure_png(fig)

    a, b = draw(), draw()
    assert a == b and a.startswith(PNG_SIGNATURE) and b"Software" not in a
    assert png_img(a, "alt<").startswith('<img src="data:image/png;base64,') and 'alt="alt&lt;"' in png_img(a, "alt<")
