"""Run directories: the lock, finished runs, restarts, leftover temporaries (issue 20)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
from warm import CLI, start_code

from archtools.cli.main import main
from archtools.errors import ArchtoolsError
from archtools.search.checkpoint import last_checkpoint_path, load_checkpoint
from archtools.search.config import build_search_config
from archtools.search.loop import Hooks
from archtools.search.rundir import LOCK_NAME, RunLock, prepare_run_dir
from archtools.search.trainer import run_search

TINY: dict[str, Any] = {
    "height": 32, "width": 32, "batch_size": 2, "train_size": 8, "val_size": 4,
    "num_threads": 1, "progress": False, "candidates": ["k3_e1_g3", "skip"], "fusions": ["simple"],
}  # fmt: skip
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _sets(cfg: dict[str, Any]) -> list[str]:
    return [x for k, v in cfg.items() for x in ("--set", f"{k}={json.dumps(v)}")]


def _main(args: list[str]) -> int:
    with pytest.raises(SystemExit) as info:
        main(args)
    return int(info.value.code or 0)


def _steps(path: Path) -> list[int]:
    return list(pd.read_csv(path).groupby("step").size().index)


def test_a_held_lock_refuses_with_pid_and_host(tmp_path: Path) -> None:
    run = tmp_path / "run"
    with RunLock(run), pytest.raises(ArchtoolsError, match=rf"in use by pid {os.getpid()} on \S+"):
        run_search(build_search_config({**TINY, "steps": 1}), run)
    last = {**TINY, "checkpoint_every": 1, "keep_checkpoint": "last"}  # extended below
    result = run_search(build_search_config({**last, "steps": 1}), run)
    assert result.summary["status"] == "complete"  # released: it ran
    more = build_search_config({**last, "steps": 2})
    with RunLock(run), pytest.raises(ArchtoolsError, match="in use by pid"):
        run_search(more, run, resume=True)  # a resume while the run lives is refused too
    assert run_search(more, run, resume=True).summary["steps_done"] == 2


def test_the_lock_of_a_killed_process_does_not_block(tmp_path: Path) -> None:
    run = tmp_path / "run"
    holder = textwrap.dedent(
        f"""
        import sys, time
        from archtools.search.rundir import RunLock
        lock = RunLock({str(run)!r}).acquire()  # held while this process lives
        print("held", flush=True)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", holder], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    with pytest.raises(ArchtoolsError, match=f"in use by pid {proc.pid}"):
        RunLock(run).acquire()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (run / LOCK_NAME).read_text().startswith(f"pid {proc.pid} ")  # stale contents stay
    result = run_search(build_search_config({**TINY, "steps": 1}), run)
    assert result.summary["status"] == "complete"


@pytest.mark.slow
def test_two_concurrent_searches_on_one_directory(tmp_path: Path) -> None:
    run = tmp_path / "run"
    steps = 12
    args = ["search", "--out", str(run), "--steps", str(steps), "--format", "json", *_sets(TINY)]
    # two `archtools search` processes at once (warm forks: tests/warm.py)
    procs = [start_code(CLI, *args, env=ENV) for _ in range(2)]
    outs = [p.result(timeout=300) for p in procs]
    codes = sorted(o.returncode for o in outs)
    assert codes == [0, 2], outs
    refused = next(o.stderr for o in outs if o.returncode == 2)
    assert "in use by pid" in refused or "already holds a run" in refused, refused
    assert "Traceback" not in refused and len(refused.strip().splitlines()) == 1
    for name, per_step in (("gates.csv", 16 * 2 + 1), ("scalars.csv", 1)):
        counts = pd.read_csv(run / name).groupby("step").size()
        assert list(counts.index) == list(range(1, steps + 1)) and (counts == per_step).all()


def test_resume_of_a_finished_run_changes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    run_search(build_search_config({**TINY, "steps": 2}), run)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != LOCK_NAME}
    ck = last_checkpoint_path(run).read_bytes()
    capsys.readouterr()
    assert _main(["search", "--out", str(run), "--resume", "--format", "json"]) == 0
    captured = capsys.readouterr()
    assert "already complete" in captured.err and "nothing was changed" in captured.err
    assert json.loads(captured.out)["status"] == "complete"
    after = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != LOCK_NAME}
    assert after == before and last_checkpoint_path(run).read_bytes() == ck


def _crash_at(step: int) -> Hooks:
    def after(s: int) -> None:
        if s == step:
            raise KeyboardInterrupt  # a run that dies here, as a killed one would

    return Hooks(after_step=after)


def test_a_run_killed_before_its_first_checkpoint_restarts_with_the_named_flag(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    cfg = {**TINY, "checkpoint_every": 100, "log_every": 1}
    with pytest.raises(KeyboardInterrupt):
        run_search(build_search_config({**cfg, "steps": 4}), run, hooks=_crash_at(2))
    assert not last_checkpoint_path(run).exists() and (run / "scalars.csv").is_file()
    flags = ["--steps", "4", *_sets(cfg)]
    for extra in (["--resume"], []):
        capsys.readouterr()
        assert _main(["search", "--out", str(run), *extra, *flags]) == 2
        err = capsys.readouterr().err
        assert "--restart" in err and "Traceback" not in err, err
    assert _main(["search", "--out", str(run), "--restart", "--format", "json", *flags]) == 0
    assert _steps(run / "scalars.csv") == [1, 2, 3, 4]
    assert json.loads((run / "run.json").read_text())["resumed_from"] == []


def test_resume_removes_the_temporaries_of_killed_checkpoint_writes(tmp_path: Path) -> None:
    run = tmp_path / "run"
    last = {**TINY, "checkpoint_every": 1, "keep_checkpoint": "last"}  # extended below
    run_search(build_search_config({**last, "steps": 2}), run)
    # what a kill during torch.save leaves (atomic_open's temporary beside last.pt)
    left = [last_checkpoint_path(run).parent / ".last.pt.k1ll3d.tmp", run / ".run.json.x.tmp"]
    for p in left:
        p.write_bytes(b"\0" * 1024)
    run_search(build_search_config({**last, "steps": 3}), run, resume=True)
    assert not any(p.exists() for p in left)
    assert load_checkpoint(last_checkpoint_path(run))["step"] == 3


def test_prepare_run_dir_rules(tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert prepare_run_dir(run, resume=False) == "fresh"
    with pytest.raises(ArchtoolsError, match=r"nothing to resume.*--restart"):
        prepare_run_dir(run, resume=True)
    with pytest.raises(ArchtoolsError, match="not both"):
        prepare_run_dir(run, resume=True, restart=True)
    run.mkdir()
    (run / "notes.txt").write_text("mine")  # not a run file: kept by a restart
    (run / "gates.csv").write_text("step\n")
    with pytest.raises(ArchtoolsError, match=r"already holds a run.*--restart"):
        prepare_run_dir(run, resume=False)
    assert prepare_run_dir(run, resume=False, restart=True) == "restart"
    assert sorted(p.name for p in run.iterdir()) == ["notes.txt"]


def test_runinfo_reads_an_archtools_run_as_written(tmp_path: Path) -> None:
    import yaml

    from archtools.analysis.runinfo import run_info

    run = tmp_path / "run"
    result = run_search(build_search_config({**TINY, "steps": 2}), run)
    scalars = pd.read_csv(run / "scalars.csv")
    info = run_info(run, scalars=scalars)
    assert (info.height, info.width, info.keypoints, info.gate) == (32, 32, 9, "polarized")
    assert info.budget_gflops == result.summary["budget_gflops"]
    assert info.budget_source == info.resolution_source == "config (config.yaml)"
    assert info.notes == []
    # a config without its budget is an error naming the file, never a budget worked back
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    del cfg["budget_gflops"]
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(ArchtoolsError, match=r"config\.yaml: key 'budget_gflops' missing"):
        run_info(run, scalars=scalars)
    (run / "config.yaml").unlink()
    with pytest.raises(ArchtoolsError, match=r"run\.json\) without its config\.yaml"):
        run_info(run)


def test_runinfo_refuses_a_directory_that_is_no_run_and_keeps_foreign_traces(
    tmp_path: Path,
) -> None:
    from archtools.analysis.runinfo import run_info
    from archtools.analysis.synth import synth_run
    from archtools.analysis.trace import read_trace

    (tmp_path / "empty").mkdir()
    with pytest.raises(ArchtoolsError, match="not a run directory"):
        run_info(tmp_path / "empty")
    foreign = synth_run(tmp_path / "foreign", steps=40, height=64, width=64, config=False)
    trace = read_trace(foreign)  # SPEC section 8: the trace alone is enough
    assert trace.info.resolution_source.startswith("default")
    assert trace.info.budget_source.startswith("inferred from scalars")
