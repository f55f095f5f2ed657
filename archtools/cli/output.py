"""The one output helper: every command prints through :func:`emit` (data) and :func:`say`
(remarks on stderr).

A command builds an :class:`Output` (a JSON payload for machines, plus tables and summary lines
for people) and :func:`emit` renders it as ``table`` (aligned text), ``json`` or ``md``.

Example:
    >>> out = Output(data={"n": 1}, tables=[Table(["a", "b"], [[1, 2]])], summary=[("n", "1")])
    >>> print(render(out, "md"))
    - **n**: 1
    <BLANKLINE>
    | a | b |
    |---|---|
    | 1 | 2 |
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, TextIO


class Format(str, Enum):
    """Output formats of every data-printing command."""

    table = "table"
    json = "json"
    md = "md"


@dataclass
class Table:
    """A table: column names and rows of cells."""

    columns: list[str]
    rows: list[list[Any]]
    title: str | None = None


@dataclass
class Output:
    """What a command prints: ``data`` for JSON, tables and summary lines for people."""

    data: Any
    tables: list[Table] = field(default_factory=list)
    summary: list[tuple[str, str]] = field(default_factory=list)


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3e}" if abs(v) < 1e-3 and v != 0 else f"{v:,.4f}"
    if isinstance(v, int) and not isinstance(v, bool):
        return f"{v:,}"
    return str(v)


def _text_table(t: Table) -> str:
    cells = [[_cell(c) for c in r] for r in t.rows]
    widths = [len(c) for c in t.columns]
    for r in cells:
        widths = [max(w, len(c)) for w, c in zip(widths, r, strict=False)]
    numeric = [
        all(
            isinstance(r[i], int | float) and not isinstance(r[i], bool)
            for r in t.rows
            if i < len(r)
        )
        for i in range(len(t.columns))
    ]

    def line(r: list[str]) -> str:
        return "  ".join(
            c.rjust(w) if numeric[i] else c.ljust(w)
            for i, (c, w) in enumerate(zip(r, widths, strict=False))
        ).rstrip()

    out = [t.title] if t.title else []
    out += [line(t.columns), "  ".join("-" * w for w in widths)]
    out += [line(r) for r in cells]
    return "\n".join(out)


def _md_table(t: Table) -> str:
    def esc(s: str) -> str:
        return s.replace("|", "\\|")

    out = [f"**{t.title}**", ""] if t.title else []
    out.append("| " + " | ".join(esc(c) for c in t.columns) + " |")
    out.append("|" + "|".join("---" for _ in t.columns) + "|")
    out += ["| " + " | ".join(esc(_cell(c)) for c in r) + " |" for r in t.rows]
    return "\n".join(out)


def render(out: Output, fmt: Format | str) -> str:
    """Render an :class:`Output` as text in the given format."""
    fmt = Format(fmt)
    if fmt is Format.json:
        return json.dumps(out.data, indent=2, default=str)
    parts: list[str] = []
    if out.summary:
        if fmt is Format.md:
            parts.append("\n".join(f"- **{k}**: {v}" for k, v in out.summary))
        else:
            w = max(len(k) for k, _ in out.summary)
            parts.append("\n".join(f"{k.ljust(w)}  {v}" for k, v in out.summary))
    for t in out.tables:
        parts.append(_md_table(t) if fmt is Format.md else _text_table(t))
    return "\n\n".join(parts)


def emit(out: Output, fmt: Format | str) -> None:
    """Print an :class:`Output` to stdout."""
    sys.stdout.write(render(out, fmt) + "\n")


_warned: set[str] = set()
"""Warning lines :func:`show_warning` printed in this process (:func:`say` skips them)."""


def install_warnings() -> None:
    """Print Python warnings as :func:`show_warning` lines from now on (the CLI's ``main``)."""
    import warnings

    _warned.clear()
    warnings.showwarning = show_warning


def say(line: str) -> None:
    """Print one remark line to stderr, unless :func:`show_warning` printed it already."""
    if line not in _warned:
        sys.stderr.write(line + "\n")


def show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: TextIO | None = None,
    line: str | None = None,
) -> None:
    """A :func:`warnings.showwarning` that prints one clean ``warning: ...`` line.

    No source file, line number or code (Python's default adds them); the CLI installs it.

    Example:
        >>> show_warning(UserWarning("gates.csv: 3 row(s) skipped"), UserWarning, "x.py", 1,
        ...              file=sys.stdout)
        warning: gates.csv: 3 row(s) skipped
    """
    text = "warning: " + " ".join(str(message).split("\n"))
    _warned.add(text)
    (file or sys.stderr).write(text + "\n")
