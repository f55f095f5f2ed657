"""The CLI's options: no option letter used twice in a command; ``--help`` readable at 80 columns.

Every typer command of :data:`archtools.cli.main.app` is walked (groups included).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Iterator
from typing import Any

import typer

from archtools.cli.main import app


def _commands(cmd: Any, path: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Any]]:
    subs = getattr(cmd, "commands", None)
    if subs is None:
        yield path, cmd
        return
    for name, sub in subs.items():
        yield from _commands(sub, (*path, name))


def test_no_option_is_spelled_twice_in_any_command() -> None:
    root = typer.main.get_command(app)
    walked = list(_commands(root))
    assert len(walked) > 30 and ("search",) in dict(walked)
    clashes = {}
    for path, cmd in walked:
        seen: dict[str, list[str]] = {}
        for p in cmd.params:
            for opt in (*p.opts, *p.secondary_opts):
                seen.setdefault(opt, []).append(str(p.name))
        twice = {o: names for o, names in seen.items() if len(names) > 1}
        if twice:
            clashes[" ".join(path)] = twice
    assert clashes == {}


def test_convention_has_no_short_form() -> None:
    root = typer.main.get_command(app)
    for path, cmd in _commands(root):
        for p in cmd.params:
            if "--convention" in p.opts:
                assert p.opts == ["--convention"], (path, p.opts)


HELP_WALK = """
import typer
from archtools.cli.main import app, main

def walk(c, p=()):
    yield p
    for n, s in (getattr(c, "commands", None) or {}).items():
        yield from walk(s, (*p, n))

for path in walk(typer.main.get_command(app)):
    print("=== " + " ".join(path), flush=True)
    try:
        main([*path, "--help"])
    except SystemExit:
        pass
"""


def _flat(text: str) -> str:
    return re.sub(r"-\s+", "-", " ".join(text.split()))  # wrapped lines joined, hyphen breaks too


def test_help_is_whole_at_80_columns_off_a_terminal() -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "TYPER_USE_RICH")}
    out = subprocess.run([sys.executable, "-c", HELP_WALK], capture_output=True, text=True,
                         env=env, timeout=120, check=True).stdout  # fmt: skip
    sections = dict(s.split("\n", 1) for s in out.split("=== ")[1:])
    root = typer.main.get_command(app)
    walked = dict(_commands(root))
    assert {" ".join(p) for p in walked} <= set(sections)
    for path, cmd in walked.items():
        text = sections[" ".join(path)]
        assert all(len(line) <= 80 for line in text.splitlines()), path
        assert "…" not in text, path
        flat = _flat(text)
        for p in cmd.params:
            words = _flat(getattr(p, "help", None) or "")
            assert words in flat, (path, p.name, words)  # every option's help, uncut
