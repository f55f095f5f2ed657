"""``archtools study CONFIG``: gates x budgets x seeds, each searched, fitted, retrained, scored.

The library does the work (:func:`archtools.study.launch.launch_study` with the local or the
SLURM launcher, :func:`~archtools.study.launch.study_status`,
:func:`~archtools.study.launch.collect`); this command parses, shows a progress bar over the
runs and prints the Table-3-like summary, the submitted jobs or the status table.
"""

from __future__ import annotations

import sys
import time
from enum import Enum
from pathlib import Path
from typing import Any

import typer

from archtools.cli.common import FORMAT_OPTION
from archtools.cli.output import Format, Output, Table, emit

app = typer.Typer()
"""The ``study`` command, added to the main app by ``cli.main``."""


class Backend(str, Enum):
    """Where the runs run."""

    local = "local"
    slurm = "slurm"


SUMMARY_COLUMNS = [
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


def _summary(rows: list[dict[str, Any]], files: list[Path], where: Path, n_plan: int) -> Output:
    import pandas as pd

    from archtools.study import summary_table

    summ = summary_table(pd.DataFrame(rows))
    return Output(
        data={"rows": rows, "files": [str(f) for f in files]},
        tables=[
            Table(
                SUMMARY_COLUMNS,
                summ[SUMMARY_COLUMNS].values.tolist(),
                title="mean and std over seeds",
            )
        ],
        summary=[
            ("study", str(where)),
            ("runs", f"{len(rows)} of {n_plan}"),
            ("all meet their budget", str(all(r["meets_budget"] for r in rows))),
            ("report", str(where / "report.md")),
        ],
    )


def _status_output(statuses: list[Any], where: Path) -> Output:
    counts = {s: sum(st.state == s for st in statuses) for s in {st.state for st in statuses}}
    rows = [
        [
            st.run,
            st.state,
            st.job_id or "",
            st.stage or "",
            "" if st.step is None else f"{st.step}/{st.steps or '?'}",
            st.requeues,
            st.detail.splitlines()[-1] if st.detail else "",
        ]
        for st in statuses
    ]
    return Output(
        data={"runs": [st.as_dict() for st in statuses]},
        tables=[Table(["run", "state", "job", "stage", "step", "requeues", "detail"], rows)],
        summary=[("study", str(where))] + [(k, str(v)) for k, v in sorted(counts.items())],
    )


@app.command("study")
def study(
    config: Path = typer.Argument(..., help="Study config (YAML or JSON).", show_default=False),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Study directory (default: the config file's directory)."
    ),
    backend: Backend = typer.Option(
        Backend.local, "--backend", "-b", help="local: processes here; slurm: a job array."
    ),
    jobs: int | None = typer.Option(
        None,
        "--jobs",
        "-j",
        min=1,
        help="Local backend: runs at once, each in its own process (default: the config's jobs).",
    ),
    wait: bool = typer.Option(
        False, "--wait", help="SLURM: block until the jobs end, then collect (default: submit)."
    ),
    status: bool = typer.Option(
        False, "--status", help="Only print where each run stands (pending/running/done/failed)."
    ),
    collect: bool = typer.Option(
        False, "--collect", help="Only write study.csv and the report from the finished runs."
    ),
    report_only: bool = typer.Option(False, "--report-only", help="The same as --collect."),
    partition: str | None = typer.Option(None, "--partition", help="cluster.partition"),
    account: str | None = typer.Option(None, "--account", help="cluster.account"),
    qos: str | None = typer.Option(None, "--qos", help="cluster.qos"),
    time_limit: str | None = typer.Option(
        None, "--time-limit", help="cluster.time_limit (Slurm's forms, e.g. 12:00:00, 1-0)."
    ),
    gpus: int | None = typer.Option(None, "--gpus", help="cluster.gpus_per_run"),
    cpus: int | None = typer.Option(None, "--cpus", help="cluster.cpus_per_run"),
    mem_gb: float | None = typer.Option(None, "--mem-gb", help="cluster.mem_gb"),
    array_parallelism: int | None = typer.Option(
        None, "--array-parallelism", help="cluster.array_parallelism"
    ),
    max_requeues: int | None = typer.Option(None, "--max-requeues", help="cluster.max_requeues"),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Compare gates at equal budget: search -> fit to the budget -> train -> evaluate, per run.

    Each run lives in OUT/runs/<gate>-<budget>-s<seed>/; finished runs are skipped, so the
    command resumes an interrupted study. Locally it runs them and writes OUT/study.csv,
    summary.csv, report.md and figures; with --backend slurm it submits the unfinished runs as
    one job array (the config's cluster: block, the flags override it) and returns; --status
    and --collect then read the run directories.
    """
    from tqdm import tqdm

    from archtools.study import load_study_config
    from archtools.study.launch import (
        auto_scheduler,
        launch_study,
        make_launcher,
        study_status,
    )
    from archtools.study.launch import (
        collect as collect_rows,
    )

    cfg = load_study_config(config)
    where = out if out is not None else config.parent
    plan = cfg.plan()
    if status:
        statuses = study_status(cfg, where, scheduler=auto_scheduler(cfg, where))
        emit(_status_output(statuses, where), fmt)
        return
    if collect or report_only:
        rows, files = collect_rows(cfg, where)
        emit(_summary(rows, files, where, len(plan)), fmt)
        return
    launcher = make_launcher(
        backend.value,
        cfg,
        jobs=jobs,
        partition=partition,
        account=account,
        qos=qos,
        time_limit=time_limit,
        gpus_per_run=gpus,
        cpus_per_run=cpus,
        mem_gb=mem_gb,
        array_parallelism=array_parallelism,
        max_requeues=max_requeues,
    )
    t0 = time.perf_counter()
    with tqdm(
        total=len(plan),
        desc="study",
        unit="run",
        file=sys.stderr,
        disable=not sys.stderr.isatty() or (backend == Backend.slurm and not wait),
    ) as bar:
        done = launch_study(
            cfg,
            where,
            launcher,
            wait=wait,
            scheduler=auto_scheduler(cfg, where),
            on_done=lambda _run: bar.update(1),
        )
    if done.rows:
        output = _summary(done.rows, [where / "study.csv", where / "report.md"], where, len(plan))
        output.summary.append(("wall (s)", f"{time.perf_counter() - t0:.0f}"))
        emit(output, fmt)
        return
    emit(
        Output(
            data={
                "backend": done.backend,
                "submitted": [{"run": s.run, "job_id": s.job_id} for s in done.submitted],
                "finished": done.finished,
                "busy": done.busy,
            },
            tables=[Table(["run", "job"], [[s.run, s.job_id or ""] for s in done.submitted])],
            summary=[
                ("study", str(where)),
                ("submitted", str(len(done.submitted))),
                ("finished before", str(len(done.finished))),
                ("already pending or running", str(len(done.busy))),
                ("next", f"archtools study {config} --status, then --collect"),
            ],
        ),
        fmt,
    )
