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
from typing import TYPE_CHECKING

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

if TYPE_CHECKING:
    from archtools.flops import SpaceCosts

app = typer.Typer()
"""The budget commands of the ``space`` group."""


def to_flops(value: float, where: str) -> int:
    """A GFLOPs flag as an integer number of FLOPs (> 0)."""
    if not value > 0:
        raise ArchtoolsError(f"must be > 0 GFLOPs, got {value}", where=where)
    return round(value * GFLOP)


def latency_budget(
    budget_ms: float | None,
    table: Path | None,
    h: int,
    w: int,
    k: int,
    *,
    flops_given: bool = False,
) -> tuple[SpaceCosts, int] | None:
    """``--budget-ms`` with ``--latency-table``: the table's cost table and the budget in its
    integer nanoseconds (None without them), checked here; ``flops_given``: a FLOPs budget
    was given too (refused)."""
    if budget_ms is None and table is None:
        return None
    if flops_given:
        raise ArchtoolsError("give --budget-gflops or --budget-ms, not both", where="--budget-ms")
    if budget_ms is None or table is None:
        raise ArchtoolsError("--budget-ms and --latency-table go together",
                             where="--budget-ms" if budget_ms is None else "--latency-table")
    if not budget_ms > 0:
        raise ArchtoolsError(f"must be > 0 ms, got {budget_ms}", where="--budget-ms")
    from archtools.flops.latency_table import NS_PER_MS, LatencyTable
    from archtools.flops.machine import machine_info

    lut = LatencyTable.load(str(table))
    lut.check_resolution(h, w, k)
    lut.check_machine(machine_info(lut.backend, lut.threads))
    return lut.to_costs(), round(budget_ms * NS_PER_MS)


@app.command("count")
def count(
    budget_gflops: float | None = typer.Option(
        None, "--budget-gflops", "-b", help="Budget (inclusive)."
    ),
    budget_ms: float | None = typer.Option(
        None, "--budget-ms", help="Instead, a latency budget in ms (with --latency-table)."
    ),
    latency_table: Path | None = typer.Option(
        None, "--latency-table", help="Latency table (archtools latency table) for --budget-ms."
    ),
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
    flops_given = budget_gflops is not None or min_gflops is not None
    lat = latency_budget(budget_ms, latency_table, h, w, k, flops_given=flops_given)
    if lat is not None:
        costs, budget_ns = lat
        c = count_under_budget(None, budget_ns, h, w, k, rel_width=rel_width, costs=costs)
        cols, rows = count_table(c)
        summary = [("window", f"latency <= {budget_ms:g} ms (table {latency_table})"),
                   *count_summary(c, h, w, k)[1:-1],
                   ("relative width", f"{c.relative_width:.2e} ({c.method}, bins of "
                                      f"{c.bin_flops} ns)")]  # fmt: skip
        data = {**c.as_dict(), "unit": "ns", "budget_ms": budget_ms,
                "latency_table": str(latency_table)}  # fmt: skip
        emit(Output(data=data, tables=[Table(cols, rows)], summary=summary), fmt)
        return
    if budget_gflops is None:
        raise ArchtoolsError("give --budget-gflops (or --budget-ms with --latency-table)",
                             where="--budget-gflops")  # fmt: skip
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
