"""``archtools demo``: the README's main job on its built-in defaults.

A tour of the space: its exact size; the per-layer FLOPs tables of both presets written to
``reports/`` (Markdown report and CSV tables); the tables verified against fvcore at both
presets (one trace per preset of a network holding every candidate); then a small search on
synthetic data and the report of that search, when those parts are installed.
"""

from __future__ import annotations

import time
from pathlib import Path

import typer

from archtools.errors import ArchtoolsFailure

PRESET_NAMES = ("linemod", "speedplus")

app = typer.Typer()
"""The commands of this module (``demo``)."""


def _say(msg: str) -> None:
    typer.echo(msg, err=False)


@app.command("demo")
def demo(
    reports: Path = typer.Option(Path("reports"), "--reports", help="Where reports are written."),
    runs: Path = typer.Option(Path("runs"), "--runs", help="Where the demo search run is written."),
    verify: bool = typer.Option(True, "--verify/--no-verify", help="Verify tables against fvcore."),
    search: bool = typer.Option(True, "--search/--no-search", help="Run the small demo search."),
) -> None:
    """Tour: space size, per-layer FLOPs tables at both presets, fvcore check, demo search."""
    from archtools.flops.report import space_report_markdown, write_space_tables
    from archtools.io import atomic_write_text
    from archtools.space import SearchSpace, get_preset

    sp = SearchSpace.full()
    _say(f"fpgnas-v1 search space: {sp.size()} architectures (log10 = {sp.log10_size():.4f})")
    verified: dict[str, str] = {}
    if verify:
        from archtools.verify import verify_space

        for name in PRESET_NAMES:
            p = get_preset(name)
            t = time.perf_counter()
            rep = verify_space(p.height, p.width, p.keypoints)
            _say(f"verify {name}: {rep.summary()} [{time.perf_counter() - t:.1f} s]")
            verified[name] = rep.summary()
            if not rep.ok:
                raise ArchtoolsFailure(
                    f"analytic table disagrees with fvcore at {name}: {rep.mismatches[0]}"
                )
    from archtools.budget import budget_report_section

    p = get_preset("linemod")
    extra = [budget_report_section(p.height, p.width)]
    report = reports / "fpgnas-v1.md"
    atomic_write_text(report, space_report_markdown(PRESET_NAMES, verified, extra))
    tables = write_space_tables(reports / "tables", PRESET_NAMES)
    _say(f"wrote {report} and {len(tables)} CSV tables in {reports / 'tables'}")
    if search:
        _demo_search(reports, runs)


def _demo_search(reports: Path, runs: Path) -> None:
    from archtools.analysis.report import write_report
    from archtools.search import run_demo_search

    run_dir = runs / "demo"
    t = time.perf_counter()
    run_demo_search(run_dir)
    _say(f"demo search written to {run_dir} [{time.perf_counter() - t:.1f} s]")
    out = reports / "demo-search"
    write_report([run_dir], out)
    _say(f"report of the demo search written to {out}")
