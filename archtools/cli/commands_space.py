"""``archtools space``: the size of the space and a per-layer table of shapes and FLOPs ranges.

Its sub-commands ``count`` and ``histogram`` are those of :mod:`archtools.cli.commands_budget`.
"""

from __future__ import annotations

import typer

from archtools.cli import commands_budget
from archtools.cli.common import (
    CONVENTION_OPTION,
    FORMAT_OPTION,
    PRESET_HELP,
    RESOLUTION_HELP,
    resolve_resolution,
)
from archtools.cli.output import Format, Output, Table, emit

app = typer.Typer()
"""The commands of this module (the ``space`` group), added to the main app by ``cli.main``."""

space_app = typer.Typer(
    help="The fpgnas-v1 search space: exact size and per-layer shapes and FLOPs ranges.",
    invoke_without_command=True,
    no_args_is_help=False,
)


@space_app.callback()
def space(
    ctx: typer.Context,
    preset: str = typer.Option("linemod", "--preset", help=PRESET_HELP),
    resolution: str | None = typer.Option(None, "--resolution", "-r", help=RESOLUTION_HELP),
    convention: str = CONVENTION_OPTION,
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Print the exact size of the space and a per-layer table (shapes, candidate FLOPs min/max)."""
    from archtools.flops.space_table import space_table

    if ctx.invoked_subcommand is not None:
        return
    h, w, k = resolve_resolution(resolution, preset)
    t = space_table(h, w, k, convention)
    tables = [Table(t.columns, t.rows), Table(t.fusion_columns, t.fusion_rows)]
    emit(Output(data=t.data, tables=tables, summary=t.summary), fmt)


space_app.add_typer(commands_budget.app)
app.add_typer(space_app, name="space")
