"""``archtools space count`` and ``archtools space histogram``: FLOPs budgets over the space.

Thin commands over :mod:`archtools.budget` (the counts, the distribution, and their summaries,
tables and plot in :mod:`archtools.budget.report`); :data:`app` is merged into the ``space``
group of :mod:`archtools.cli.commands_space`.

Example:
    >>> to_flops(4.37, "--budget-gflops")
    4370000000
"""

from __future__ import annotations

from pathlib import Path

import typer

from archtools.cli.common import (
    CONVENTION_OPTION,
    FORMAT_OPTION,
    PRESET_HELP,
    RESOLUTION_HELP,
    resolve_resolution,
)
from archtools.cli.output import Format, Output, Table, emit
from archtools.errors import ArchtoolsError
from archtools.flops.conventions import GFLOP

app = typer.Typer()
"""The budget commands of the ``space`` group."""


def to_flops(value: float, where: str) -> int:
    """A GFLOPs flag as an integer number of FLOPs (> 0)."""
    if not value > 0:
        raise ArchtoolsError(f"must be > 0 GFLOPs, got {value}", where=where)
    return round(value * GFLOP)


@app.command("count")
def count(
    budget_gflops: float = typer.Option(..., "--budget-gflops", "-b", help="Budget (inclusive)."),
    min_gflops: float | None = typer.Option(None, "--min-gflops", help="Lower end (inclusive)."),
    preset: str = typer.Option("linemod", "--preset", help=PRESET_HELP),
    resolution: str | None = typer.Option(None, "--resolution", "-r", help=RESOLUTION_HELP),
    rel_width: float = typer.Option(1e-3, "--rel-width", help="Target (upper-lower)/upper."),
    convention: str = CONVENTION_OPTION,
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Count the architectures within a FLOPs budget: a guaranteed [lower, upper] bracket."""
    from archtools.budget import count_under_budget
    from archtools.budget.report import count_summary, count_table

    h, w, k = resolve_resolution(resolution, preset)
    budget = to_flops(budget_gflops, "--budget-gflops")
    low = None if min_gflops is None else to_flops(min_gflops, "--min-gflops")
    if low is not None and low > budget:
        raise ArchtoolsError(
            f"{min_gflops} is above the budget {budget_gflops}", where="--min-gflops"
        )
    c = count_under_budget(
        None, budget, h, w, k, min_flops=low, rel_width=rel_width, convention=convention
    )
    cols, rows = count_table(c)
    emit(
        Output(data=c.as_dict(), tables=[Table(cols, rows)], summary=count_summary(c, h, w, k)), fmt
    )


@app.command("histogram")
def histogram(
    out: Path = typer.Option(..., "--out", "-o", help="PNG file to write."),
    budget_gflops: list[float] = typer.Option(
        [], "--budget-gflops", "-b", help="Budget line (repeatable)."
    ),
    preset: str = typer.Option("linemod", "--preset", help=PRESET_HELP),
    resolution: str | None = typer.Option(None, "--resolution", "-r", help=RESOLUTION_HELP),
    bins: int = typer.Option(200, "--bins", help="Bars in the plot."),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Plot log10(number of architectures) against GFLOPs, with budget lines."""
    from archtools.budget import flops_distribution
    from archtools.budget.report import distribution_summary, distribution_table, histogram_png
    from archtools.io import atomic_write_bytes

    if bins < 1:
        raise ArchtoolsError(f"must be >= 1, got {bins}", where="--bins")
    budgets = [to_flops(b, "--budget-gflops") for b in budget_gflops]
    h, w, k = resolve_resolution(resolution, preset)
    dist = flops_distribution(None, h, w, k, budgets=budgets)
    atomic_write_bytes(out, histogram_png(dist, budgets, bins))
    cols, rows = distribution_table(dist)
    tables = [Table(cols, rows)] if rows else []
    summary = [("wrote", str(out)), *distribution_summary(dist)]
    emit(Output(data={"path": str(out), **dist.as_dict()}, tables=tables, summary=summary), fmt)
