"""``archtools study --backend slurm``: submitit's local and debug executors, a fake SLURM.

One tiny study (2 gates x 2 seeds, 32x32, a few steps) runs, once per module, in this process
(the local backend, the reference) and through submitit's local executor (one process per run,
one of them preempted by USR2 and requeued): the same ``study.csv`` rows, times aside. Through
the fake SLURM of :mod:`fake_slurm` (real ``sbatch``/``sacct``/``srun``/``scontrol``
executables on PATH, the test as the scheduler) two of its array tasks run for real (the same
rows again), one is killed by the scheduler and one stays queued, for ``--status`` and
``--collect`` midway. Each run is a process that imports torch: on a loaded 2-core machine
these tests take a minute or two.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
import yaml
from fake_slurm import env_for, install, jobs, log_paths, run_tasks, script_option, set_state

from archtools.cli.main import main
from archtools.study import load_study_config, run_study, write_report
from archtools.study.cluster import ClusterSettings
from archtools.study.launch import (
    JOB_NAME,
    launch_study,
    read_record,
    run_dir,
    study_status,
    update_record,
)
from archtools.study.runner import finished_rows
from archtools.study.slurm import SlurmLauncher, StudyJob

SEARCH_STEPS = 8
TINY: dict[str, Any] = {
    "name": "tiny-slurm",
    "gates": ["polarized", "softmax"],
    "budget_fractions": [0.5],
    "seeds": [0, 1],
    "common": {
        "resolution": "32x32", "batch_size": 2, "train_size": 8, "val_size": 4, "num_threads": 1,
    },
    "search": {
        "candidates": ["k3_e1_g3", "skip"], "fusions": ["simple"], "steps": SEARCH_STEPS,
        "checkpoint_every": 50, "log_every": 1,
    },
    "train": {"steps": 2, "checkpoint_every": 50, "log_every": 1},
    "eval": {"n": 2},
    "cluster": {
        "time_limit": "00:30:00", "cpus_per_run": 1, "array_parallelism": 2, "max_requeues": 1,
        "setup": ["export OMP_NUM_THREADS=1"],
    },
}  # fmt: skip
WAIT_S = 300


def _write(d: Path, **changes: Any) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    path = d / "study.yaml"
    path.write_text(yaml.safe_dump({**TINY, **changes}))
    return path


def _rows(study: Path) -> pd.DataFrame:
    """study.csv without the wall times (which differ from run to run)."""
    csv = pd.read_csv(study / "study.csv")
    return csv[[c for c in csv.columns if not c.endswith("_s")]]


def _cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as info:
        main(args)
    out, err = capsys.readouterr()
    return int(info.value.code or 0), out, err


def _steps(scalars: Path) -> list[int]:
    return list(pd.read_csv(scalars)["step"])


@pytest.fixture(scope="module")
def local(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny study through the local backend (this process)."""
    d = tmp_path_factory.mktemp("local")
    cfg = load_study_config(_write(d))
    write_report(run_study(cfg, d), d, cfg.name)
    return d


@pytest.fixture(scope="module")
def fake(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, dict[str, str]]]:
    """A fake SLURM on PATH (and FAKE_SLURM_DIR) for the module."""
    bin_dir, state = install(tmp_path_factory.mktemp("fake-slurm"))
    env = env_for(bin_dir, state)
    before = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    yield state, {**os.environ}
    for k, v in before.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


# -- the cluster block, refused before anything is submitted --------------------------------
@pytest.mark.parametrize(
    ("block", "key", "why"),
    [
        ({"gpu": 1}, "cluster.gpu", "Extra inputs"),
        ({"gpus_per_run": -1}, "cluster.gpus_per_run", "greater than or equal to 0"),
        ({"time_limit": "5 hours"}, "cluster.time_limit", "cannot parse time limit"),
        ({"sbatch": ["--time=10"]}, "cluster.sbatch", "use cluster.time_limit"),
    ],
)
def test_a_bad_cluster_block_is_refused_naming_the_key(
    tmp_path: Path,
    fake: tuple[Path, dict[str, str]],
    capsys: pytest.CaptureFixture[str],
    block: dict[str, Any],
    key: str,
    why: str,
) -> None:
    state, _ = fake
    cfg = _write(tmp_path, cluster=block)
    code, _, err = _cli(["study", str(cfg), "--backend", "slurm"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert repr(key) in err and why in err and str(cfg) in err
    assert not (state / "calls.log").exists() and not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    ("flag", "key"), [(["--time-limit", "soon"], "time_limit"), (["--gpus", "-2"], "gpus_per_run")]
)
def test_a_bad_flag_override_is_refused_naming_the_key(
    tmp_path: Path,
    fake: tuple[Path, dict[str, str]],
    capsys: pytest.CaptureFixture[str],
    flag: list[str],
    key: str,
) -> None:
    state, _ = fake
    code, _, err = _cli(["study", str(_write(tmp_path)), "--backend", "slurm", *flag], capsys)
    assert code == 2 and f"'cluster.{key}'" in err and len(err.strip().splitlines()) == 1, err
    assert not (state / "calls.log").exists()


def test_without_slurm_the_backend_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PATH", str(tmp_path))  # no srun
    code, _, err = _cli(["study", str(_write(tmp_path)), "--backend", "slurm"], capsys)
    assert code == 2 and "no SLURM here" in err and "--backend local" in err


# -- the generated sbatch script --------------------------------------------------------------
def test_the_sbatch_script_has_the_resources_the_array_and_the_setup(
    tmp_path: Path, fake: tuple[Path, dict[str, str]], capsys: pytest.CaptureFixture[str]
) -> None:
    state, _ = fake
    cluster = {
        "partition": "gpu", "account": "proj42", "qos": "high", "time_limit": "1-00:00:00",
        "gpus_per_run": 2, "cpus_per_run": 8, "mem_gb": 16, "array_parallelism": 3,
        "sbatch": ["--constraint=a100", "#SBATCH --exclusive"], "max_requeues": 2,
        "setup": ["module load cuda/12.1", "source /opt/venv/bin/activate"],
    }  # fmt: skip
    cfg_path = _write(tmp_path, cluster=cluster)
    code, out, err = _cli(["study", str(cfg_path), "--backend", "slurm", "-f", "json"], capsys)
    assert code == 0, err
    submitted = json.loads(out)["submitted"]
    (jid,) = {int(s["job_id"].split("_")[0]) for s in submitted}
    job = jobs(state)[jid]
    script, n = job["script"], len(submitted)
    assert n == len(load_study_config(cfg_path).plan())
    assert [s["job_id"] for s in submitted] == [f"{jid}_{i}" for i in range(n)]
    expected = {
        "partition": "gpu", "account": "proj42", "qos": "high", "time": str(24 * 60),
        "gpus-per-node": "2", "ntasks-per-node": "2", "cpus-per-task": str(8 // 2),
        "mem": "16GB", "array": f"0-{n - 1}%3", "constraint": "a100", "exclusive": "",
        "signal": "USR2@120", "nodes": "1",
    }  # fmt: skip
    assert {k: script_option(script, k) for k in expected} == expected
    lines = script.splitlines()
    srun = next(i for i, ln in enumerate(lines) if ln.startswith("srun "))
    setup = [lines.index(s) for s in cluster["setup"]]
    assert all(i < srun for i in setup), script  # the setup runs before the run
    assert "submitit.core._submit" in lines[srun]
    # right after submission every run is pending, with its array task's id, per sacct
    code, out, _ = _cli(["study", str(cfg_path), "--status", "-f", "json"], capsys)
    runs = json.loads(out)["runs"]
    assert [(r["state"], r["job_id"], r["requeues"]) for r in runs] == [
        ("pending", s["job_id"], 0) for s in submitted
    ]
    # submitting again adds nothing: every run is queued already
    code, out, _ = _cli(["study", str(cfg_path), "--backend", "slurm", "-f", "json"], capsys)
    again = json.loads(out)
    assert again["submitted"] == [] and len(again["busy"]) == n and len(jobs(state)) == 1


@pytest.mark.parametrize(
    ("raw", "state"),
    [
        ("RUNNING", "running"),
        ("REQUEUED", "pending"),
        ("TIMEOUT", "failed"),
        ("CANCELLED by 1000", "failed"),
        ("NODE_FAIL", "failed"),
        ("COMPLETED", "failed"),  # ended, but no result.json
    ],
)
def test_the_sacct_states_map_to_run_states(
    tmp_path: Path,
    fake: tuple[Path, dict[str, str]],
    capsys: pytest.CaptureFixture[str],
    raw: str,
    state: str,
) -> None:
    fake_state, _ = fake
    cfg_path = _write(tmp_path)
    code, out, _ = _cli(["study", str(cfg_path), "--backend", "slurm", "-f", "json"], capsys)
    first = json.loads(out)["submitted"][0]["job_id"]
    set_state(fake_state, first, raw)
    code, out, _ = _cli(["study", str(cfg_path), "--status", "-f", "json"], capsys)
    assert code == 0
    runs = json.loads(out)["runs"]
    assert (runs[0]["state"], runs[0]["job_id"]) == (state, first)
    assert raw in runs[0]["detail"]
    assert {r["state"] for r in runs[1:]} == {"pending"}


# -- the study through the fake SLURM -----------------------------------------------------------
def test_the_fake_cluster_runs_the_study_and_status_collect_work_midway(
    tmp_path: Path,
    local: Path,
    fake: tuple[Path, dict[str, str]],
    capsys: pytest.CaptureFixture[str],
) -> None:
    state, env = fake
    cfg_path = _write(tmp_path)
    plan = load_study_config(cfg_path).plan()
    code, out, err = _cli(["study", str(cfg_path), "--backend", "slurm", "-f", "json"], capsys)
    assert code == 0, err
    jid = int(json.loads(out)["submitted"][0]["job_id"].split("_")[0])
    assert run_tasks(state, jid, [0, 1], env) == [0, 0]
    # task 2 killed by the scheduler (out of memory), slurmstepd's line in its log; 3 queued
    oom = f"slurmstepd: error: Detected 1 oom-kill event(s) in StepId={jid}_2.batch."
    log_paths(state, jid, 2)[1].write_text(oom + "\n")
    set_state(state, f"{jid}_2", "OUT_OF_MEMORY")
    code, out, _ = _cli(["study", str(cfg_path), "--status", "-f", "json"], capsys)
    runs = {r["run"]: r for r in json.loads(out)["runs"]}
    assert [runs[r.run_id]["state"] for r in plan] == ["done", "done", "failed", "pending"]
    failed = runs[plan[2].run_id]
    assert "OUT_OF_MEMORY" in failed["detail"] and oom in failed["detail"]
    assert runs[plan[3].run_id]["job_id"] == f"{jid}_3"
    # collect what finished: the two rows of the local backend
    code, out, err = _cli(["study", str(cfg_path), "--collect", "-f", "json"], capsys)
    assert code == 0, err
    want = _rows(local)
    assert _rows(tmp_path).equals(want[want["run"].isin([r.run_id for r in plan[:2]])])
    # submit again: only the failed run (done ones are not rerun, the queued one not twice)
    code, out, _ = _cli(["study", str(cfg_path), "--backend", "slurm", "-f", "json"], capsys)
    again = json.loads(out)
    assert [s["run"] for s in again["submitted"]] == [plan[2].run_id]
    assert again["busy"] == [plan[3].run_id]
    jid2 = int(again["submitted"][0]["job_id"])  # one run: a plain job, no array
    assert script_option(jobs(state)[jid2]["script"], "array") is None
    code, out, _ = _cli(["study", str(cfg_path), "--status", "-f", "json"], capsys)
    runs = {r["run"]: r for r in json.loads(out)["runs"]}
    assert runs[plan[2].run_id]["state"] == "pending" and runs[plan[2].run_id]["job_id"] == str(
        jid2
    )


# -- submitit's local executor: the study, one run preempted and requeued ----------------------
PREEMPT = {0: signal.SIGUSR2, 3: signal.SIGTERM}
"""Runs (plan index) preempted mid-search: USR2 (Slurm, before the time limit), SIGTERM (a
preemption)."""


@pytest.fixture(scope="module")
def executed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """The study through submitit's local executor; two of its runs are signalled mid-search."""
    d = tmp_path_factory.mktemp("executor")
    cfg = load_study_config(_write(d))
    cluster = cfg.cluster or ClusterSettings.model_validate({})
    launched = launch_study(cfg, d, SlurmLauncher(cluster, executor="local"))
    plan = cfg.plan()
    seen: dict[str, Any] = {"launched": launched, "signalled": {}}
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        statuses = study_status(cfg, d)
        for i, sig in PREEMPT.items():
            mine = statuses[i]
            pid = read_record(run_dir(d, plan[i]) / JOB_NAME).get("pid")
            if i in seen["signalled"] or mine.state != "running" or (mine.step or 0) < 2:
                continue
            assert mine.stage == "search" and mine.step < SEARCH_STEPS, "too late to preempt"
            os.kill(int(pid), sig)
            seen["signalled"][i] = mine  # what --status said when the signal went
        if all(s.state in ("done", "failed") for s in statuses):
            seen["final"] = statuses
            break
        time.sleep(0.1)
    write_report(finished_rows(cfg, d), d, cfg.name)
    return d, seen


def test_the_local_executor_gives_the_local_backends_rows(
    executed: tuple[Path, dict[str, Any]], local: Path
) -> None:
    d, seen = executed
    assert [s.state for s in seen["final"]] == ["done"] * 4
    assert len({s.job_id for s in seen["launched"].submitted}) == 4
    assert _rows(d).equals(_rows(local))


@pytest.mark.parametrize("index", sorted(PREEMPT))
def test_a_preempted_run_is_requeued_and_resumes_every_step_once(
    executed: tuple[Path, dict[str, Any]], local: Path, index: int
) -> None:
    d, seen = executed
    cfg = load_study_config(d / "study.yaml")
    target = run_dir(d, cfg.plan()[index])
    signalled = seen["signalled"][index]
    assert signalled.state == "running" and signalled.job_id and signalled.step >= 2
    job = read_record(target / JOB_NAME)
    assert job["requeues"] == 1 and job["state"] == "done"
    search = json.loads((target / "search" / "run.json").read_text())
    (stopped_at,) = search["resumed_from"]
    assert signalled.step <= stopped_at < SEARCH_STEPS
    assert _steps(target / "search" / "scalars.csv") == list(range(1, SEARCH_STEPS + 1))
    assert _steps(target / "train" / "scalars.csv") == [1, 2]
    assert "Requeued job" in Path(job["stdout"]).read_text()
    assert seen["final"][index].requeues == 1
    # the resumed search is the very search that was never stopped
    twin = local / "runs" / target.name / "search"
    for name in ("scalars.csv", "gates.csv", "final_spec.json"):
        assert (target / "search" / name).read_bytes() == (twin / name).read_bytes(), name


def test_requeues_stop_at_max_requeues(tmp_path: Path) -> None:
    cfg = load_study_config(_write(tmp_path))
    run = cfg.plan()[0]
    job = StudyJob(cfg.model_dump_json(), str(tmp_path), max_requeues=1)
    record = run_dir(tmp_path, run) / JOB_NAME
    update_record(record, job_id="7_0", state="running", requeues=0)
    again = job.checkpoint(run)  # the first stop: requeued, the same run handed back
    assert again is not None and again.function is job and again.args == (run,)
    assert read_record(record)["requeues"] == 1
    assert study_status(cfg, tmp_path)[0].state == "pending"
    assert job.checkpoint(run) is None  # the second: no requeue left
    (status,) = study_status(cfg, tmp_path)[:1]
    assert status.state == "failed" and "max_requeues 1" in status.detail


# -- submitit's debug executor: --wait, finished runs not submitted again ----------------------
def test_wait_submits_only_the_unfinished_runs_and_collects(tmp_path: Path, local: Path) -> None:
    d = tmp_path / "study"
    shutil.copytree(local, d)
    cfg = load_study_config(d / "study.yaml")
    redo = cfg.plan()[1]
    (run_dir(d, redo) / "result.json").unlink()
    (d / "study.csv").unlink()
    cluster = cfg.cluster or ClusterSettings.model_validate({})
    launched = launch_study(cfg, d, SlurmLauncher(cluster, executor="debug"), wait=True)
    assert [s.run for s in launched.submitted] == [redo.run_id]
    assert len(launched.finished) == len(cfg.plan()) - 1 and launched.busy == []
    assert launched.rows is not None and len(launched.rows) == len(cfg.plan())
    assert _rows(d).equals(_rows(local))
    assert read_record(run_dir(d, redo) / JOB_NAME)["state"] == "done"
    assert [s.state for s in study_status(cfg, d)] == ["done"] * len(cfg.plan())


# -- several GPUs per run: one task per GPU, each a DDP rank ------------------------------------
@pytest.mark.slow
def test_a_run_asking_for_two_gpus_runs_one_ddp_rank_per_task(tmp_path: Path) -> None:
    # on the CPU here (gloo): the same tasks and variables as two GPUs of a node get
    search = {**TINY["search"], "impl": "naive"}
    cfg = load_study_config(
        _write(tmp_path, gates=["softmax"], seeds=[0], search=search,
               common={**TINY["common"], "device": "cpu"})
    )  # fmt: skip
    cluster = ClusterSettings.model_validate({"gpus_per_run": 2, "cpus_per_run": 2})
    launched = launch_study(cfg, tmp_path, SlurmLauncher(cluster, executor="local"), wait=True)
    (run,) = cfg.plan()
    d = run_dir(tmp_path, run)
    assert launched.rows is not None and [r["run"] for r in launched.rows] == [run.run_id]
    for stage in ("search", "train"):
        assert json.loads((d / stage / "run.json").read_text())["world_size"] == 2
    # rank 0 alone wrote the logs: one row per step
    assert _steps(d / "search" / "scalars.csv") == list(range(1, SEARCH_STEPS + 1))
    assert [s.state for s in study_status(cfg, tmp_path)] == ["done"]


@pytest.mark.slow
def test_a_stop_asked_for_between_loops_stops_the_next_loop(tmp_path: Path) -> None:
    # USR2 before any loop listens (as between the search and the training): the next loop
    # stops after its first step with a checkpoint, instead of running into the time limit
    child = f"""
import signal, sys
from archtools.search import build_search_config, run_search
from archtools.search.loop import RunStopped
from archtools.study import slurm
signal.signal(signal.SIGTERM, slurm._stop_the_loop)
signal.signal(signal.SIGUSR2, slurm._stop_the_loop)
signal.raise_signal(signal.SIGUSR2)
cfg = build_search_config({{**{TINY["common"]!r}, **{TINY["search"]!r}, "progress": False}})
try:
    run_search(cfg, {str(tmp_path / "run")!r})
except RunStopped as exc:
    print("stopped:", exc)
    sys.exit(3)
"""
    proc = subprocess.run(
        [sys.executable, "-c", child], capture_output=True, text=True, timeout=WAIT_S
    )
    assert proc.returncode == 3 and "stopped by SIGTERM" in proc.stdout, proc.stderr[-2000:]
    steps = _steps(tmp_path / "run" / "scalars.csv")
    assert steps[0] == 1 and steps[-1] < SEARCH_STEPS
    summary = json.loads((tmp_path / "run" / "run.json").read_text())
    assert summary["status"] == "stopped" and summary["steps_done"] == steps[-1]
