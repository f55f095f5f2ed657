"""Launching the runs of a study, and reading where they stand from their run directories.

A :class:`Launcher` starts the runs that are not finished (or already queued) and returns what it
submitted; two exist: :class:`LocalLauncher` (processes on this machine,
:func:`~archtools.study.runner.run_study`) and :class:`~archtools.study.slurm.SlurmLauncher`
(one SLURM job array through submitit). Either way the unit of work is
:func:`~archtools.study.runner.run_one` in the run's own directory ``runs/<run>/``, with its lock
and its resume.

:func:`study_status` and :func:`collect` read only the run directories: ``result.json`` (done),
``submitted.json`` (the launcher's record: backend, job id, log files), ``job.json`` (the job's
own record: running, requeued, failed, with its requeue count) and the stages' ``run.json`` and
``scalars.csv`` (the step reached). For queued jobs the scheduler's word can be added
(``scheduler``: job id -> state, e.g. from ``sacct``): a job that the scheduler says ended
without a result is failed, with the last lines of its log.

Example:
    >>> import tempfile
    >>> from archtools.study.config import StudyConfig
    >>> cfg = StudyConfig.model_validate({"gates": ["softmax"], "seeds": [0]})
    >>> [(s.run, s.state) for s in study_status(cfg, tempfile.mkdtemp())]
    [('softmax-default-s0', 'not started')]
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

from archtools.errors import ArchtoolsError
from archtools.io import atomic_write_text
from archtools.study.config import RunPlan, StudyConfig
from archtools.study.runner import RESULT_NAME, RUNS_DIR, finished_rows, run_study

SUBMITTED_NAME = "submitted.json"
"""The launcher's record of a run's job (written at submission)."""
JOB_NAME = "job.json"
"""The job's own record of a run (written by the job: running, requeued, failed, done)."""
STAGES = ("search", "train")
STATES = ("not started", "pending", "running", "stopped", "done", "failed")
"""What :func:`study_status` says of a run (``stopped``: by a signal, waiting to be resumed)."""
LOG_LINES = 5


@dataclass(frozen=True)
class Submitted:
    """A run handed to a launcher: its id and its job's id (None for a local process)."""

    run: str
    job_id: str | None


@dataclass
class Launched:
    """What :func:`launch_study` did.

    Attributes:
        backend: the launcher's name.
        submitted: the runs started or queued now.
        finished: runs finished before (not run again).
        busy: runs already pending or running (not submitted twice).
        rows: the finished rows when the launch waited for its runs, else None.
    """

    backend: str
    submitted: list[Submitted] = field(default_factory=list)
    finished: list[str] = field(default_factory=list)
    busy: list[str] = field(default_factory=list)
    rows: list[dict[str, Any]] | None = None


class Launcher(Protocol):
    """Starts runs of a study; the one interface of the local and the SLURM backends."""

    name: str

    def launch(
        self,
        cfg: StudyConfig,
        runs: Sequence[RunPlan],
        study_dir: Path,
        *,
        wait: bool,
        on_done: Callable[[str], object] | None = None,
    ) -> tuple[list[Submitted], bool]:
        """Start ``runs``; returns what was submitted and whether it waited for their end."""
        ...


@dataclass
class LocalLauncher:
    """The runs as processes on this machine (``jobs`` at once); always waits."""

    jobs: int | None = None
    name: str = "local"

    def launch(
        self,
        cfg: StudyConfig,
        runs: Sequence[RunPlan],
        study_dir: Path,
        *,
        wait: bool,
        on_done: Callable[[str], object] | None = None,
    ) -> tuple[list[Submitted], bool]:
        """Run every unfinished run of ``cfg`` (``runs`` are those) to its end."""
        run_study(
            cfg,
            study_dir,
            jobs=self.jobs,
            on_done=None if on_done is None else (lambda row: on_done(str(row["run"]))),
        )
        return [Submitted(r.run_id, None) for r in runs], True


@dataclass(frozen=True)
class RunStatus:
    """Where one run stands.

    Attributes:
        run: the run id.
        state: one of :data:`STATES`.
        job_id: its job (None: none submitted, or a local process).
        stage: ``search`` or ``train`` (the stage reached), None before the first.
        step: the last step logged in that stage's ``scalars.csv``.
        steps: that stage's total steps (from its ``run.json``).
        requeues: times the job was requeued (preemption, time limit).
        detail: why it failed or stopped, with the last lines of its log; the scheduler's state.
    """

    run: str
    state: str
    job_id: str | None = None
    stage: str | None = None
    step: int | None = None
    steps: int | None = None
    requeues: int = 0
    detail: str = ""

    def as_dict(self) -> dict[str, Any]:
        """Plain data (JSON output)."""
        return asdict(self)


def run_dir(study_dir: str | Path, run: RunPlan | str) -> Path:
    """The directory of a run."""
    name = run if isinstance(run, str) else run.run_id
    return Path(study_dir) / RUNS_DIR / name


def read_record(path: Path) -> dict[str, Any]:
    """A JSON record (``submitted.json``, ``job.json``); empty when missing or unreadable."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def update_record(path: Path, **changes: Any) -> dict[str, Any]:
    """Merge ``changes`` into a JSON record, written atomically; returns it."""
    record = {**read_record(path), **changes, "updated": time.time()}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(record, indent=2) + "\n")
    return record


def last_step(scalars: Path) -> int | None:
    """The step of the last row of a ``scalars.csv`` (None: no row yet).

    Example:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "scalars.csv"
        >>> _ = p.write_text("step,loss\\n1,0.5\\n2,0.4\\n")
        >>> last_step(p), last_step(p.with_name("none.csv"))
        (2, None)
    """
    try:
        lines = [ln for ln in scalars.read_text(encoding="utf-8").splitlines() if ln.strip()]
    except OSError:
        return None
    if len(lines) < 2:
        return None
    try:
        col = lines[0].split(",").index("step")
        return int(float(lines[-1].split(",")[col]))
    except (ValueError, IndexError):
        return None


def tail(path: str | os.PathLike[str] | None, n: int = LOG_LINES) -> str:
    """The last ``n`` non-empty lines of a log file ('' when there is none)."""
    if not path:
        return ""
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""
    return "\n".join([ln for ln in text.splitlines() if ln.strip()][-n:])


def _alive(host: str | None, pid: int | None) -> bool | None:
    """Whether a process lives (None: on another host, cannot tell)."""
    if not host or not pid:
        return None
    if host != socket.gethostname():
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _lock_holder(stage: Path) -> tuple[str | None, int | None]:
    """The host and pid written in a stage's lock file (``pid N on HOST``)."""
    try:
        words = (stage / ".lock").read_text(encoding="utf-8").split()
        return words[3], int(words[1])
    except (OSError, ValueError, IndexError):
        return None, None


def _stages(d: Path) -> tuple[str | None, int | None, int | None, dict[str, Any]]:
    """The stage reached, its last logged step, its total steps and its ``run.json``."""
    for name in reversed(STAGES):
        stage = d / name
        if stage.is_dir():
            summary = read_record(stage / "run.json")
            total = summary.get("steps_total")
            return name, last_step(stage / "scalars.csv"), total, summary
    return None, None, None, {}


SchedulerStates = Callable[[Sequence[str]], Mapping[str, str]]
"""job ids -> the scheduler's state of each (e.g. ``RUNNING``, ``PENDING``, ``OUT_OF_MEMORY``)."""

_PENDING = {"PENDING", "REQUEUED", "CONFIGURING", "RESIZING", "REQUEUE_HOLD", "REQUEUE_FED"}
_RUNNING = {"RUNNING", "COMPLETING", "SUSPENDED", "STAGE_OUT", "SIGNALING"}


def scheduler_state(raw: str) -> str:
    """A SLURM job state (``sacct``'s State) as a run state: pending, running or ended.

    Example:
        >>> [scheduler_state(s) for s in ("PENDING", "RUNNING", "CANCELLED by 1000", "TIMEOUT")]
        ['pending', 'running', 'ended', 'ended']
    """
    word = raw.split()[0].upper().rstrip("+") if raw.strip() else "UNKNOWN"
    if word in _PENDING:
        return "pending"
    if word in _RUNNING:
        return "running"
    return "unknown" if word == "UNKNOWN" else "ended"


def _join(*parts: str) -> str:
    return "\n".join(p for p in parts if p)


def _status_of(run: RunPlan, study_dir: Path, scheduler: Mapping[str, str] | None) -> RunStatus:
    d = run_dir(study_dir, run)
    stage, step, steps, summary = _stages(d)
    sub = read_record(d / SUBMITTED_NAME)
    job = read_record(d / JOB_NAME)
    if sub and job and job.get("job_id") != sub.get("job_id"):
        job = {}  # the record of an earlier submission
    job_id = sub.get("job_id") or job.get("job_id")
    raw = (scheduler or {}).get(str(job_id)) if job_id else None
    state, detail = _state_of(d, stage, summary, sub, job, raw)
    return RunStatus(
        run.run_id,
        state,
        job_id=None if job_id is None else str(job_id),
        stage=stage,
        step=step,
        steps=None if steps is None else int(steps),
        requeues=int(job.get("requeues", 0)),
        detail=detail,
    )


def _state_of(
    d: Path,
    stage: str | None,
    summary: dict[str, Any],
    sub: dict[str, Any],
    job: dict[str, Any],
    raw: str | None,
) -> tuple[str, str]:
    """The state of a run and its detail, from its records (``raw``: the scheduler's state)."""
    if (d / RESULT_NAME).is_file():
        return "done", ""
    log = tail(job.get("stderr") or sub.get("stderr"))
    state = job.get("state")
    if state == "failed":
        return "failed", _join(str(job.get("error") or ""), log)
    if raw is not None and scheduler_state(raw) != "unknown":
        where = scheduler_state(raw)
        if where == "ended":  # the scheduler says it ended, and there is no result.json
            return "failed", _join(f"the job ended: {raw}", log)
        return where, raw
    if state == "running":
        if _alive(job.get("host"), job.get("pid")) is False:
            return "failed", _join("the job's process is gone", log)
        return "running", ""
    if state == "stopped":
        return "stopped", str(job.get("error") or "")
    if state == "requeued" or (sub and not job):
        return "pending", ""
    # a run of the local backend (or its job's record is gone): the stage's own summary
    status = summary.get("status")
    if status in ("failed", "stopped"):
        return str(status), str(summary.get("failure") or "")
    if status == "running" and stage is not None:
        alive = _alive(*_lock_holder(d / stage))
        return ("stopped", "its process is gone") if alive is False else ("running", "")
    if stage is not None:
        return "stopped", "interrupted between stages"
    return "not started", ""


def study_status(
    cfg: StudyConfig,
    study_dir: str | Path,
    *,
    scheduler: SchedulerStates | None = None,
) -> list[RunStatus]:
    """Where each run of ``cfg`` stands, in plan order (see the module docstring).

    Args:
        cfg: the study.
        study_dir: its directory.
        scheduler: asked once for the states of the runs' submitted jobs that have not
            finished (None: the run directories alone).
    """
    out = Path(study_dir)
    plan = cfg.plan()
    states: Mapping[str, str] | None = None
    if scheduler is not None:
        ids = []
        for run in plan:
            d = run_dir(out, run)
            job_id = read_record(d / SUBMITTED_NAME).get("job_id")
            if job_id and not (d / RESULT_NAME).is_file():
                ids.append(str(job_id))
        states = scheduler(ids) if ids else {}
    return [_status_of(run, out, states) for run in plan]


def collect(cfg: StudyConfig, study_dir: str | Path) -> tuple[list[dict[str, Any]], list[Path]]:
    """``study.csv`` and the report from the runs finished so far; the rows and the files.

    Raises:
        ArchtoolsError: no run has finished yet.
    """
    from archtools.study.report import write_report
    from archtools.study.runner import write_baselines

    rows = finished_rows(cfg, study_dir)
    write_baselines(cfg, rows, study_dir)  # the centre guess and the untrained networks
    return rows, write_report(rows, study_dir, cfg.name)


def launch_study(
    cfg: StudyConfig,
    study_dir: str | Path,
    launcher: Launcher,
    *,
    wait: bool = False,
    scheduler: SchedulerStates | None = None,
    on_done: Callable[[str], object] | None = None,
) -> Launched:
    """Hand the runs of ``cfg`` that are neither finished nor queued to ``launcher``.

    Runs that are done are not run again; runs pending or running (their job's record, and
    the scheduler's word when given) are not submitted twice. When the launcher waited for
    its runs (``wait``, or the local launcher), the finished rows are collected into
    ``study.csv`` and the report.

    Raises:
        ArchtoolsError: a bad config or cluster block (before anything is submitted).
    """
    out = Path(study_dir)
    result = Launched(launcher.name)
    todo = []
    for run, status in zip(cfg.plan(), study_status(cfg, out, scheduler=scheduler), strict=True):
        if status.state == "done":
            result.finished.append(run.run_id)
        elif status.state in ("pending", "running"):
            result.busy.append(run.run_id)
        else:
            todo.append(run)
    waited = wait
    if todo:
        out.mkdir(parents=True, exist_ok=True)
        result.submitted, waited = launcher.launch(cfg, todo, out, wait=wait, on_done=on_done)
    if waited:
        try:
            result.rows, _ = collect(cfg, out)
        except ArchtoolsError:
            result.rows = []
    return result


def auto_scheduler(cfg: StudyConfig, study_dir: str | Path) -> SchedulerStates | None:
    """``sacct`` (:func:`~archtools.study.slurm.sacct_states`) if a run went to SLURM, else None."""
    for run in cfg.plan():
        if read_record(run_dir(study_dir, run) / SUBMITTED_NAME).get("backend") == "slurm":
            from archtools.study.slurm import sacct_states

            return sacct_states
    return None


def make_launcher(
    backend: str, cfg: StudyConfig, *, jobs: int | None = None, **cluster: Any
) -> Launcher:
    """The launcher of a backend: ``local`` (``jobs`` processes) or ``slurm``.

    ``cluster`` overrides keys of the config's ``cluster:`` block (None: unchanged); for
    ``slurm`` they are checked here, before anything is submitted.

    Raises:
        ArchtoolsError: an unknown backend, a bad override (naming the key).

    Example:
        >>> cfg = StudyConfig.model_validate({"gates": ["softmax"]})
        >>> make_launcher("slurm", cfg, gpus_per_run=2).cluster.tasks_per_run
        2
    """
    from archtools.study.cluster import ClusterSettings

    if backend == "local":
        return LocalLauncher(jobs)
    if backend == "slurm":
        from archtools.study.slurm import SlurmLauncher

        settings = (cfg.cluster or ClusterSettings.model_validate({})).override(**cluster)
        return SlurmLauncher(settings)
    raise ArchtoolsError(f"unknown backend {backend!r} (local or slurm)", where="--backend")
