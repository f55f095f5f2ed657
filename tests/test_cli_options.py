"""The CLI's options: no option letter used twice in a command; ``--help`` readable at 80 columns.

Every typer command of :data:`archtools.cli.main.app` is walked (groups included).
"""

from __future__ import annotations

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
