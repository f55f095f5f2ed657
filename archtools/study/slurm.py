"""The SLURM backend of ``archtools study``: the runs as one job array through submitit.

:class:`SlurmLauncher` builds a submitit ``AutoExecutor`` from the study's ``cluster:`` block
(:class:`~archtools.study.cluster.ClusterSettings`: partition, account, qos, time limit,
GPUs/CPUs/memory per run, ``slurm_array_parallelism``, extra ``#SBATCH`` lines, setup lines)
and submits the unfinished runs with ``map_array``: one array, since every run of a study asks
for the same resources. Each array task calls :class:`StudyJob`, which runs
:func:`~archtools.study.runner.run_one` in the run's own directory (its lock, its resume) and
keeps the run's ``job.json`` (running, requeued, failed, done; the requeue count).

**Preemption and time limits.** Slurm sends ``USR2`` ``signal_delay_s`` before the time limit
(submitit's ``--signal``) and ``SIGTERM`` on preemption. Either one makes the search or training
loop finish the step it is in, write its checkpoint and stop
(:class:`~archtools.search.loop.RunStopped`); then submitit's own handler takes over:
``StudyJob.checkpoint`` (a :class:`submitit.helpers.Checkpointable`) hands back the same run,
and the job is requeued (``scontrol requeue``; the local executor restarts it), at most
``max_requeues`` times. The requeued run resumes from the checkpoint, its logs cut back to it,
so every step is logged once.

**Several GPUs per run** (``gpus_per_run`` > 1): one task per GPU on one node
(``--ntasks-per-node`` = ``--gpus-per-node``), each task a DDP rank with the variables of
:class:`submitit.helpers.TorchDistributedEnvironment` (``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``) that the search's runtime reads
(:mod:`archtools.search.runtime`). Not ``torchrun`` inside one task: submitit pickles and calls
a Python function in each task, so its signal handlers, its requeue and its result files work
per rank, while torchrun's workers would be children that neither the handlers nor the
checkpoint reach, with a restart policy of their own beside Slurm's requeue.

Example:
    >>> from archtools.study.cluster import ClusterSettings
    >>> p = executor_parameters(ClusterSettings.model_validate(
    ...     {"partition": "gpu", "gpus_per_run": 2, "time_limit": "2:00:00"}), "demo")
    >>> p["timeout_min"], p["gpus_per_node"], p["tasks_per_node"], p["slurm_partition"]
    (120, 2, 2, 'gpu')
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

import submitit
from submitit.core.utils import DelayedSubmission

from archtools.errors import ArchtoolsError, ArchtoolsFailure
from archtools.study.cluster import ClusterSettings
from archtools.study.config import RunPlan, StudyConfig
from archtools.study.launch import (
    JOB_NAME,
    SUBMITTED_NAME,
    Submitted,
    read_record,
    run_dir,
    update_record,
)

SUBMITIT_DIR = "slurm"
"""Where submitit keeps the study's job files and logs (``STUDY/slurm/``)."""


def job_name(study: str) -> str:
    """The Slurm job name of a study (``archtools-<name>``, safe characters only).

    Example:
        >>> job_name("study-synthetic (64x64, 0.03 GFLOPs)")
        'archtools-study-synthetic-64x64-0.03-GFLOPs'
    """
    return "archtools-" + re.sub(r"[^A-Za-z0-9_.-]+", "-", study).strip("-")


def executor_parameters(cluster: ClusterSettings, study: str) -> dict[str, Any]:
    """The ``AutoExecutor.update_parameters`` of a study's runs."""
    params: dict[str, Any] = {
        "name": job_name(study),
        "timeout_min": cluster.timeout_min,
        "nodes": 1,
        "tasks_per_node": cluster.tasks_per_run,
        "cpus_per_task": cluster.cpus_per_task,
        "slurm_array_parallelism": cluster.array_parallelism,
        "slurm_signal_delay_s": cluster.signal_delay_s,
    }
    if cluster.gpus_per_run:
        params["gpus_per_node"] = cluster.gpus_per_run
    if cluster.mem_gb is not None:
        params["mem_gb"] = cluster.mem_gb
    for key in ("partition", "account", "qos"):
        if getattr(cluster, key) is not None:
            params[f"slurm_{key}"] = getattr(cluster, key)
    if cluster.setup:
        params["slurm_setup"] = list(cluster.setup)
    if cluster.sbatch:
        params["slurm_additional_parameters"] = cluster.extra_parameters()
    return params


class StudyJob(submitit.helpers.Checkpointable):
    """One array task: :func:`~archtools.study.runner.run_one` of a run, requeued when stopped.

    Args:
        cfg_json: the study config as JSON.
        study_dir: the study directory (shared by the login node and the compute nodes).
        max_requeues: requeues allowed per run.
    """

    def __init__(self, cfg_json: str, study_dir: str, max_requeues: int) -> None:
        self.cfg_json, self.study_dir, self.max_requeues = cfg_json, study_dir, max_requeues

    def __call__(self, run: RunPlan) -> dict[str, Any]:
        """Run (or resume) ``run``; its result row."""
        from archtools.search.loop import RunStopped
        from archtools.study.runner import run_one

        env = submitit.JobEnvironment()
        if env.num_tasks > 1:  # one DDP rank per task (module docstring)
            submitit.helpers.TorchDistributedEnvironment().export(
                set_cuda_visible_devices=False, overwrite=True
            )
        main = env.global_rank == 0
        record = run_dir(self.study_dir, run) / JOB_NAME
        if main:
            before = read_record(record)
            same = before.get("job_id") == env.job_id
            logs = {}
            if "SUBMITIT_FOLDER" in os.environ:  # set by submitit's runner (not in debug mode)
                logs = {"stderr": str(env.paths.stderr), "stdout": str(env.paths.stdout)}
            update_record(
                record,
                job_id=env.job_id,
                state="running",
                requeues=int(before.get("requeues", 0)) if same else 0,
                host=socket.gethostname(),
                pid=os.getpid(),
                error=None,
                **logs,
            )
        usr = env._usr_sig()
        # submitit's handlers: USR2 checkpoint() and requeue, SIGTERM only logged; while the
        # run runs, both stop the loop instead (the loop's own SIGTERM handler, in a loop)
        saved = {sig: signal.getsignal(sig) for sig in (usr, signal.SIGTERM)}
        for sig in saved:
            signal.signal(sig, _stop_the_loop)
        try:
            row = run_one(StudyConfig.model_validate_json(self.cfg_json), run, self.study_dir)
        except RunStopped as exc:
            _restore(saved)
            requeue = saved[usr]
            if callable(requeue):  # rank 0 requeues and exits; the other ranks return here
                requeue(usr, None)
            if main:
                update_record(record, state="stopped", error=str(exc))
            raise
        except Exception as exc:
            if main:
                update_record(record, state="failed", error=f"{type(exc).__name__}: {exc}")
            raise
        finally:
            _restore(saved)
        if main:
            update_record(record, state="done")
        return row

    def checkpoint(self, run: RunPlan) -> DelayedSubmission | None:  # type: ignore[override]
        """The same run again, while requeues are left (None: not requeued)."""
        record = run_dir(self.study_dir, run) / JOB_NAME
        done = int(read_record(record).get("requeues", 0))
        if done >= self.max_requeues:
            update_record(
                record,
                state="failed",
                error=f"stopped after {done} requeues (cluster.max_requeues {self.max_requeues})",
            )
            return None
        update_record(record, state="requeued", requeues=done + 1)
        return DelayedSubmission(self, run)


RESEND_S = 1.0
"""How often a stop asked for between two loops is asked again (the next loop then stops)."""


def _restore(saved: dict[int, Any]) -> None:
    for sig, handler in saved.items():
        if signal.getsignal(sig) is _stop_the_loop:
            signal.signal(sig, handler)


def _stop_the_loop(signum: int, frame: FrameType | None) -> None:
    """USR2 (time limit near) or SIGTERM outside a loop: stop as SIGTERM stops a loop.

    In a loop (its own SIGTERM handler installed) that handler is called: the loop stops
    after the step it is in. Where no loop listens (between the search and the training) the
    request is kept (:func:`archtools.search.loop.request_stop`): the next loop stops after its
    first step instead of it being lost. It is also repeated (SIGTERM to this process every
    :data:`RESEND_S`), for a loop that started before the request was kept.
    """
    handler = signal.getsignal(signal.SIGTERM)
    if callable(handler) and handler is not _stop_the_loop:
        handler(signal.SIGTERM, frame)
    else:  # no loop listens: the next one stops after its first step
        from archtools.search.loop import request_stop

        request_stop()
    if not _RESENDING.is_set():
        _RESENDING.set()
        pid = os.getpid()

        def resend() -> None:
            while True:
                time.sleep(RESEND_S)
                os.kill(pid, signal.SIGTERM)

        threading.Thread(target=resend, name="archtools-stop", daemon=True).start()


_RESENDING = threading.Event()


def _submitted(job: Any, backend: str) -> dict[str, Any]:
    return {
        "backend": backend,
        "job_id": str(job.job_id),
        "stdout": str(job.paths.stdout),
        "stderr": str(job.paths.stderr),
        "submission_file": str(job.paths.submission_file),
    }


class SlurmLauncher:
    """The runs as one job array through submitit (see the module docstring).

    Args:
        cluster: the resources of each run.
        executor: submitit's executor: ``slurm``, or ``local`` / ``debug`` (tests, trials).
    """

    name = "slurm"

    def __init__(self, cluster: ClusterSettings, executor: str = "slurm") -> None:
        self.cluster, self.executor_kind = cluster, executor

    def executor(self, study: str, study_dir: Path) -> submitit.AutoExecutor:
        """The submitit executor of a study's array.

        Raises:
            ArchtoolsError: SLURM asked for where there is none (no ``srun`` on PATH).
        """
        if self.executor_kind == "slurm" and shutil.which("srun") is None:
            raise ArchtoolsError(
                "no SLURM here (srun is not on PATH): submit from a login node, or use "
                "--backend local",
                where="--backend slurm",
            )
        ex = submitit.AutoExecutor(
            folder=study_dir / SUBMITIT_DIR,
            cluster=self.executor_kind,
            slurm_max_num_timeout=self.cluster.max_requeues,
            local_max_num_timeout=self.cluster.max_requeues,
        )
        ex.update_parameters(**executor_parameters(self.cluster, study))
        return ex

    def launch(
        self,
        cfg: StudyConfig,
        runs: Sequence[RunPlan],
        study_dir: Path,
        *,
        wait: bool,
        on_done: Callable[[str], object] | None = None,
    ) -> tuple[list[Submitted], bool]:
        """Submit ``runs`` as one array; with ``wait``, block until every job has ended."""
        ex = self.executor(cfg.name, study_dir)
        fn = StudyJob(cfg.model_dump_json(), str(study_dir), self.cluster.max_requeues)
        try:
            jobs = ex.map_array(fn, list(runs))
        except (subprocess.CalledProcessError, submitit.core.utils.FailedSubmissionError) as exc:
            raise ArchtoolsFailure(f"sbatch refused the array: {exc}") from None
        out = []
        for run, job in zip(runs, jobs, strict=True):
            update_record(run_dir(study_dir, run) / SUBMITTED_NAME, **_submitted(job, ex.cluster))
            out.append(Submitted(run.run_id, str(job.job_id)))
        if wait:
            by_job = {str(j.job_id): r.run_id for r, j in zip(runs, jobs, strict=True)}
            for job in submitit.helpers.as_completed(jobs, poll_frequency=2):
                job.exception()  # waits; a failed run is in its job.json and its log
                if on_done is not None:
                    on_done(by_job[str(job.job_id)])
        return out, wait


def sacct_states(job_ids: Sequence[str]) -> Mapping[str, str]:
    """The SLURM state of each job id (``sacct``, through submitit's reader); {} without it.

    Array task ids (``123_4``) are looked up through their array; a job sacct does not know
    (yet) is left out.
    """
    if not job_ids or shutil.which("sacct") is None:
        return {}
    from submitit.slurm.slurm import SlurmInfoWatcher

    watcher = SlurmInfoWatcher(delay_s=0)  # a fresh one: no states cached from before
    for jid in job_ids:
        watcher.register_job(str(jid))
    watcher.update()
    return {jid: state for jid in job_ids if (state := watcher.get_state(str(jid), "cache"))}


def script_of(study_dir: str | Path, run: RunPlan) -> str:
    """The sbatch script submitted for a run (its ``submission_file``)."""
    path = read_record(run_dir(study_dir, run) / SUBMITTED_NAME).get("submission_file")
    if not path:
        raise ArchtoolsError("not submitted to SLURM", where=str(run_dir(study_dir, run)))
    return Path(path).read_text(encoding="utf-8")
