"""``archtools study CONFIG``: gates x budgets x seeds, each searched, fitted, retrained, scored.

The library does the work (:func:`archtools.study.run_study`, :func:`archtools.study.write_report`);
this command parses, shows a progress bar over the runs and prints the Table-3-like summary.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import typer

from archtools.cli.common import FORMAT_OPTION
from archtools.cli.output import Format, Output, Table, emit

app = typer.Typer()
"""The ``study`` command, added to the main app by ``cli.main``."""


@app.command("study")
def study(
    config: Path = typer.Argument(..., help="Study config (YAML or JSON).", show_default=False),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Study directory (default: the config file's directory)."
    ),
    jobs: int | None = typer.Option(
        None,
        "--jobs",
        "-j",
        min=1,
        help="Runs at once, each in its own process (default: the config's jobs).",
    ),
    report_only: bool = typer.Option(
        False, "--report-only", help="Only rewrite study.csv and the report from finished runs."
    ),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Compare gates at equal budget: search -> fit to the budget -> train -> evaluate, per run.

    Each run lives in OUT/runs/<gate>-<budget>-s<seed>/; finished runs are skipped, so the
    command resumes an interrupted study. Writes OUT/study.csv, summary.csv, report.md and
    figures (Pareto, candidates per layer, FLOPs per run, gate trajectories).
    """
    import pandas as pd
    from tqdm import tqdm

    from archtools.study import load_study_config, run_study, summary_table, write_report
    from archtools.study.runner import finished_rows

    cfg = load_study_config(config)
    where = out if out is not None else config.parent
    t0 = time.perf_counter()
    plan = cfg.plan()
    if report_only:
        rows = finished_rows(cfg, where)
    else:
        with tqdm(
            total=len(plan),
            desc="study",
            unit="run",
            file=sys.stderr,
            disable=not sys.stderr.isatty(),
        ) as bar:
            rows = run_study(cfg, where, jobs=jobs, on_done=lambda _row: bar.update(1))
    files = write_report(rows, where, cfg.name)
    summ = summary_table(pd.DataFrame(rows))
    cols = [
        "gate",
        "budget_gflops",
        "n",
        "keypoint_error_px_mean",
        "keypoint_error_px_std",
        "add_s_accuracy_mean",
        "add_s_accuracy_std",
        "fitted_gflops_mean",
        "meets_budget",
    ]
    emit(
        Output(
            data={"rows": rows, "files": [str(f) for f in files]},
            tables=[Table(cols, summ[cols].values.tolist(), title="mean and std over seeds")],
            summary=[
                ("study", str(where)),
                ("runs", f"{len(rows)} of {len(plan)}"),
                ("all meet their budget", str(all(r["meets_budget"] for r in rows))),
                ("wall (s)", f"{time.perf_counter() - t0:.0f}"),
                ("report", str(Path(where) / "report.md")),
            ],
        ),
        fmt,
    )

