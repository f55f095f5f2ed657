"""A tiny document model rendered twice: a self-contained HTML page and a Markdown twin.

A :class:`Document` is a title and a list of blocks (headings, paragraphs, key-value lists,
tables, images, preformatted text, notes). :func:`render_html` escapes every string
(``html.escape``) and embeds each image as a base64 ``data:`` URI, with inline CSS only, so
the page needs no network and no other file. :func:`render_markdown` backslash-escapes the
characters Markdown would take as HTML, an entity or table syntax (no ``&gt;``) and returns
the images separately, to be written as files beside the Markdown.

Example:
    >>> doc = Document("<b>t</b>", [Heading("h"), Para("a < b"), Table(["x"], [["<i>"]])])
    >>> "<b>" in render_html(doc), "&lt;b&gt;" in render_html(doc)
    (False, True)
    >>> md, images = render_markdown(doc)
    >>> md.splitlines()[0], images
    ('# \\\\<b>t\\\\</b>', {})
"""

from __future__ import annotations

import base64
import html
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Heading:
    """A section heading (level 2 by default; the title is level 1)."""

    text: str
    level: int = 2


@dataclass
class Para:
    """A paragraph of plain text."""

    text: str


@dataclass
class Note:
    """A highlighted remark: ``kind`` is ``info`` or ``warning``."""

    text: str
    kind: str = "info"


@dataclass
class KeyValues:
    """A list of (key, value) lines."""

    items: Sequence[tuple[str, Any]]


@dataclass
class Table:
    """A table with a caption."""

    columns: Sequence[str]
    rows: Sequence[Sequence[Any]]
    caption: str = ""


@dataclass
class Image:
    """A PNG image; ``name`` is its file name in the Markdown twin."""

    name: str
    png: bytes
    caption: str = ""


@dataclass
class Pre:
    """Preformatted text (e.g. a spec's JSON)."""

    text: str


Block = Heading | Para | Note | KeyValues | Table | Image | Pre


@dataclass
class Document:
    """A title and blocks."""

    title: str
    blocks: list[Block] = field(default_factory=list)

    def add(self, *blocks: Block) -> None:
        """Append blocks."""
        self.blocks.extend(blocks)

    def images(self) -> list[Image]:
        """The image blocks."""
        return [b for b in self.blocks if isinstance(b, Image)]


def cell(v: Any) -> str:
    """A table cell as text: floats to 4 significant digits, big integers with separators."""
    if isinstance(v, bool) or v is None:
        return "" if v is None else str(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, int):
        return f"{v:,}"
    return str(v)


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;
max-width:1200px;color:#222;line-height:1.45;padding:0 1em}
h1{border-bottom:2px solid #444}h2{border-bottom:1px solid #bbb;margin-top:2em}
table{border-collapse:collapse;margin:.6em 0;font-size:.85em}
th,td{border:1px solid #ccc;padding:.2em .5em;text-align:right}
th{background:#f0f0f0}td:first-child,th:first-child{text-align:left}
caption{caption-side:top;text-align:left;font-weight:600;padding:.3em 0}
figure{margin:1em 0}img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:.85em;color:#555}
pre{background:#f6f6f6;padding:.8em;overflow:auto;font-size:.8em}
.note{padding:.5em .8em;border-left:4px solid #4a90d9;background:#eef5fc;margin:.6em 0}
.warning{border-left-color:#d9822b;background:#fdf3e7}
dl{display:grid;grid-template-columns:max-content auto;gap:.15em 1em}dt{font-weight:600}dd{margin:0}
"""


def _e(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _html_block(b: Block) -> str:
    if isinstance(b, Heading):
        n = min(max(b.level, 1), 6)
        return f"<h{n}>{_e(b.text)}</h{n}>"
    if isinstance(b, Para):
        return f"<p>{_e(b.text)}</p>"
    if isinstance(b, Note):
        kind = "warning" if b.kind == "warning" else "info"
        return f'<div class="note {kind}">{_e(b.text)}</div>'
    if isinstance(b, KeyValues):
        items = "".join(f"<dt>{_e(k)}</dt><dd>{_e(cell(v))}</dd>" for k, v in b.items)
        return f"<dl>{items}</dl>"
    if isinstance(b, Table):
        cap = f"<caption>{_e(b.caption)}</caption>" if b.caption else ""
        head = "".join(f"<th>{_e(c)}</th>" for c in b.columns)
        body = "".join(
            "<tr>" + "".join(f"<td>{_e(cell(v))}</td>" for v in r) + "</tr>" for r in b.rows
        )
        return f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    if isinstance(b, Image):
        data = base64.b64encode(b.png).decode("ascii")
        cap = f"<figcaption>{_e(b.caption)}</figcaption>" if b.caption else ""
        img = f'<img alt="{_e(b.caption or b.name)}" src="data:image/png;base64,{data}">'
        return f"<figure>{img}{cap}</figure>"
    return f"<pre>{_e(b.text)}</pre>"


def render_html(doc: Document) -> str:
    """The document as one self-contained HTML page (UTF-8, inline CSS, embedded images)."""
    body = "\n".join(_html_block(b) for b in doc.blocks)
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{_e(doc.title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
        f"<h1>{_e(doc.title)}</h1>\n{body}\n</body>\n</html>\n"
    )


_ENTITY = re.compile(r"&(?=#?\w+;)")


def _m(text: Any) -> str:
    """Markdown-safe text: no raw HTML, no entity, no stray table pipes, no quote at the start.

    Backslash escapes (CommonMark), so the raw file still reads as written: ``a -> b`` stays
    ``a -> b`` (``&gt;`` would be what a reader of the raw Markdown sees), ``<b>`` is ``\\<b>``.

    Example:
        >>> print(_m("-> x < y & z | w"), _m("> q"), _m("&amp;"))
        -> x \\< y & z \\| w \\> q \\&amp;
    """
    s = str(text).replace("\\", "\\\\").replace("<", "\\<").replace("|", "\\|")
    s = _ENTITY.sub(r"\\&", s).replace("\n", " ")
    return "\\" + s if s.startswith(">") else s


def render_markdown(doc: Document, image_dir: str = "img") -> tuple[str, dict[str, bytes]]:
    """The document as Markdown and its images ``{relative path: PNG bytes}``."""
    out = [f"# {_m(doc.title)}", ""]
    images: dict[str, bytes] = {}
    for b in doc.blocks:
        if isinstance(b, Heading):
            out += ["#" * min(max(b.level, 1), 6) + " " + _m(b.text), ""]
        elif isinstance(b, Para):
            out += [_m(b.text), ""]
        elif isinstance(b, Note):
            out += [f"> **{'Warning' if b.kind == 'warning' else 'Note'}:** {_m(b.text)}", ""]
        elif isinstance(b, KeyValues):
            out += [f"- **{_m(k)}**: {_m(cell(v))}" for k, v in b.items] + [""]
        elif isinstance(b, Table):
            if b.caption:
                out += [f"**{_m(b.caption)}**", ""]
            out.append("| " + " | ".join(_m(c) for c in b.columns) + " |")
            out.append("|" + "|".join("---" for _ in b.columns) + "|")
            out += ["| " + " | ".join(_m(cell(v)) for v in r) + " |" for r in b.rows]
            out.append("")
        elif isinstance(b, Image):
            rel = f"{image_dir}/{b.name}"
            images[rel] = b.png
            out += [f"![{_m(b.caption or b.name)}]({rel})", ""]
            if b.caption:
                out += [f"*{_m(b.caption)}*", ""]
        else:
            fence = "````" if "```" in b.text else "```"
            out += [fence, b.text.rstrip("\n"), fence, ""]
    return "\n".join(out), images
