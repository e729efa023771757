"""The page's building blocks: escaped text, tables, embedded JSON data and the page itself, all inline.

Every string that comes from the inputs (episode ids, reasons, policy names, paths) goes through
:func:`esc`; a fragment built here is a :class:`Raw` string and is inserted as it is. The page references
nothing outside itself: figures are ``data:`` URIs, styles are inline, and text that happens to hold a URL
has its ``://`` written as character references (it reads the same and fetches nothing), so
:func:`external_references` of a report is always empty.
"""

from __future__ import annotations

import html
import json
import re
from html.parser import HTMLParser
from typing import Any, Iterable, Sequence

__all__ = ["Raw", "esc", "table", "json_script", "details", "note", "heading", "page", "external_references",
           "GENERATOR"]

GENERATOR = "datakit report"     # <meta name="generator">: how run() recognises a file it may replace


class Raw(str):
    """An HTML fragment built by this module (trusted: inserted without escaping)."""


def esc(value: Any) -> Raw:
    """Escape any value for HTML text or attributes; ``None`` becomes empty."""
    if isinstance(value, Raw):
        return value
    text = "" if value is None else str(value)
    return Raw(html.escape(text, quote=True).replace("://", ":&#47;&#47;"))


def _cell(value: Any) -> Raw:
    return value if isinstance(value, Raw) else esc(value)


def table(columns: Sequence[Any], rows: Iterable[Sequence[Any]], *, caption: Any = None, id: str | None = None,
          numeric: Iterable[int] = ()) -> Raw:
    """A ``<table class="data">``: header from ``columns``, one ``<tr>`` per row; cells escaped unless :class:`Raw`.

    Args:
        columns: header cells.
        rows: body rows (same length as ``columns``).
        caption: optional caption (escaped unless Raw).
        id: optional element id (a fixed name, never from the inputs).
        numeric: indices of right-aligned columns.
    """
    right = set(numeric)
    cls = lambda i: ' class="num"' if i in right else ""  # noqa: E731
    head = "".join(f"<th{cls(i)}>{_cell(c)}</th>" for i, c in enumerate(columns))
    body = "".join("<tr>" + "".join(f"<td{cls(i)}>{_cell(v)}</td>" for i, v in enumerate(row)) + "</tr>\n"
                   for row in rows)
    cap = f"<caption>{_cell(caption)}</caption>" if caption is not None else ""
    ident = f' id="{esc(id)}"' if id else ""
    return Raw(f'<table class="data"{ident}>{cap}<thead><tr>{head}</tr></thead><tbody>\n{body}</tbody></table>\n')


def json_script(id: str, data: Any) -> Raw:
    """Embed JSON data in the page: ``<script type="application/json" id=...>``, readable with ``JSON.parse``.

    Keys are sorted and the text is ASCII; ``<``, ``>``, ``&`` and ``://`` are written as JSON escapes, so no
    string can close the script element or form a URL in the file.
    """
    text = json.dumps(data, sort_keys=True, ensure_ascii=True, allow_nan=False, separators=(",", ":"))
    text = (text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
            .replace("://", ":\\/\\/"))
    return Raw(f'<script type="application/json" id="{esc(id)}">{text}</script>\n')


def details(summary: Any, body: str, open: bool = False) -> Raw:
    """A block that folds: ``<details><summary>…</summary>body</details>`` (shown unfolded with ``open``)."""
    return Raw(f"<details{' open' if open else ''}><summary>{_cell(summary)}</summary>\n{body}</details>\n")


def note(text: Any) -> Raw:
    """A remark paragraph (what is missing, how to read a table)."""
    return Raw(f'<p class="note">{_cell(text)}</p>\n')


def heading(level: int, text: Any, id: str | None = None) -> Raw:
    """``<hN>``; ``id`` is a fixed anchor name."""
    ident = f' id="{esc(id)}"' if id else ""
    return Raw(f"<h{level}{ident}>{_cell(text)}</h{level}>\n")


_STYLE = """
body{font-family:DejaVu Sans,Verdana,sans-serif;margin:0 auto;max-width:1400px;padding:0 1.5em 3em;color:#222;
background:#fff;font-size:14px}
header{border-bottom:2px solid #345;margin-bottom:1em}
nav a{margin-right:1.2em}
h1{font-size:1.6em}h2{font-size:1.35em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
h3{font-size:1.1em;margin-top:1.4em}
table.data{border-collapse:collapse;margin:.6em 1.2em .8em 0;font-size:13px}
table.data caption{text-align:left;font-weight:bold;padding:.2em 0}
table.data th,table.data td{border:1px solid #bbb;padding:.2em .5em;vertical-align:top}
table.data th{background:#e8edf2}
table.data tbody tr:nth-child(even){background:#f6f8fa}
td.num,th.num{text-align:right;font-variant-numeric:tabular-nums}
.row{display:flex;flex-wrap:wrap;align-items:flex-start}
.note{color:#555;font-style:italic}
figure{margin:.6em 1em .6em 0;display:inline-block;vertical-align:top}
figcaption{font-size:12px;color:#444}
img.topdown{max-width:160px}
video{max-width:480px;display:block}
.slot:empty::after{content:"(not written yet)";color:#999}
details{margin:.5em 0}
"""


def page(title: str, body: Sequence[tuple[str, str, str]], data: Sequence[str] = ()) -> str:
    """The whole document.

    Args:
        title: page title (escaped).
        body: ``(anchor, heading, html)`` per section, in order.
        data: :func:`json_script` elements, placed at the end of the body.

    Returns:
        The HTML text: doctype, inline style, a table of contents, the sections, the data.
    """
    nav = " ".join(f'<a href="#{esc(name)}">{esc(head)}</a>' for name, head, _ in body)
    sections = "".join(f'<section id="{esc(name)}">\n<h2>{esc(head)}</h2>\n{html_}</section>\n'
                       for name, head, html_ in body)
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f'<meta name="generator" content="{GENERATOR}">\n'
            '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
            f"<title>{esc(title)}</title>\n<style>{_STYLE}</style>\n</head>\n<body>\n"
            f"<header><h1>{esc(title)}</h1>\n<nav>{nav}</nav></header>\n{sections}{''.join(data)}</body>\n</html>\n")


_SCHEME = re.compile(r"(?i)\b(?:https?|ftp|wss?)://")
_URL_ATTRS = frozenset({"src", "href", "srcset", "action", "poster", "data", "background", "formaction", "cite",
                        "longdesc", "manifest", "icon", "ping", "xlink:href"})
_CSS_URL = re.compile(r"(?i)url\(\s*['\"]?([^'\")]*)")


class _References(HTMLParser):
    """Walks the page as a browser parses it: only real attributes of real tags count (the text of an
    attribute value, e.g. a run folder named ``mpn src=x`` in an ``alt``, is not an attribute)."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.found: list[str] = []
        self._style = False

    def _css(self, css: str) -> None:
        self.found += [m.group(0) for m in _CSS_URL.finditer(css) if not m.group(1).startswith("data:")]
        self.found += ["@import"] * css.lower().count("@import")

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for name, value in attrs:
            v = (value or "").strip()
            if name in _URL_ATTRS and not v.startswith(("data:", "#")):
                self.found.append(f'{name}="{v}')
            elif name == "style":
                self._css(v)
        self._style = tag == "style"

    def handle_startendtag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.handle_starttag(tag, attrs)
        self._style = False

    def handle_endtag(self, tag: str) -> None:
        self._style = False

    def handle_data(self, data: str) -> None:
        if self._style:
            self._css(data)


def external_references(text: str) -> list[str]:
    """Everything in an HTML text that could make a browser fetch something: URLs with a network scheme
    anywhere, tag attributes (``src``, ``href``, …) that are neither ``data:`` nor ``#anchor``, and CSS
    ``url()`` other than ``data:`` or ``@import`` in styles. The tags are parsed as a browser parses them
    (:class:`html.parser.HTMLParser`), so text inside an attribute's value is never taken for an attribute."""
    found = [m.group(0) for m in _SCHEME.finditer(text)]
    parser = _References()
    parser.feed(text)
    parser.close()
    return found + parser.found
