"""``archtools demo``: the README's main job on its built-in defaults.

A tour of the space: its exact size; the per-layer FLOPs tables of both presets written to
``reports/`` (Markdown report and CSV tables); the tables verified against fvcore at both
presets; then a small search on synthetic data and the report of that search
(:func:`archtools.search.demo.run_demo` does each step).
"""

from __future__ import annotations

from pathlib import Path

import typer

app = typer.Typer()
"""The commands of this module (``demo``)."""


@app.command("demo")
def demo(
    reports: Path = typer.Option(Path("reports"), "--reports", help="Where reports are written."),
    runs: Path = typer.Option(Path("runs"), "--runs", help="Where the demo search run is written."),
    verify: bool = typer.Option(True, "--verify/--no-verify", help="Verify tables against fvcore."),
    search: bool = typer.Option(True, "--search/--no-search", help="Run the small demo search."),
) -> None:
    """Tour: space size, per-layer FLOPs tables at both presets, fvcore check, demo search."""
    from archtools.search.demo import run_demo

    run_demo(reports, runs, verify=verify, search=search, say=typer.echo)
