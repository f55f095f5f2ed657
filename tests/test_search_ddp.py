"""Multi-process search on the CPU: ``torchrun --nproc_per_node 2 -m archtools search`` (gloo)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest

from archtools.search.checkpoint import last_checkpoint_path, load_checkpoint

pytestmark = pytest.mark.slow

STEPS = 6
SETTINGS = {
    "candidates": ["k3_e1_g3", "skip"], "fusions": ["simple"], "train_size": 8, "val_size": 4,
    "num_threads": 1, "checkpoint_every": 3, "sync_check_every": 2,
}  # fmt: skip


def _torchrun(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [*cmd, *args], capture_output=True, text=True, timeout=240, env=env, cwd=cwd
    )


def test_two_processes_search_in_sync_and_rank0_writes(tmp_path: Path) -> None:
    run = tmp_path / "run"
    sets = [x for k, v in SETTINGS.items() for x in ("--set", f"{k}={json.dumps(v)}")]
    res = _torchrun(
        "-m", "archtools", "search", "--out", str(run), "--resolution", "32x32",
        "--steps", str(STEPS), "--batch-size", "2", "--no-progress", "--format", "json", *sets,
        cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((run / "run.json").read_text())
    assert summary["status"] == "complete" and summary["world_size"] == 2
    # alphas were compared across the ranks at steps 2, 4 and the checkpoints 3, 6 and were
    # equal: the ranks saw different batches, so only averaged gradients keep them so
    assert summary["alpha_sync"]["checks"] == 4
    assert summary["steps_per_epoch"] == 8 // (2 * 2)
    # rank 0 alone wrote: one row per step (two writers would double them), one JSON on stdout
    for name, per_step in (("gates.csv", 16 * 2 + 1), ("scalars.csv", 1)):
        counts = pd.read_csv(run / name).groupby("step").size()
        assert list(counts.index) == list(range(1, STEPS + 1)) and (counts == per_step).all()
    assert res.stdout.count('"format": "archtools.run/1"') == 1
    assert sorted(p.name for p in run.iterdir()) == sorted(
        [".lock", "checkpoints", "config.yaml", "final_selection.json", "final_spec.json",
         "gates.csv", "run.json", "scalars.csv"]
    )  # fmt: skip
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["last.pt"]
    assert load_checkpoint(last_checkpoint_path(run))["step"] == STEPS


def test_alpha_check_fails_loudly_when_ranks_differ(tmp_path: Path) -> None:
    script = tmp_path / "diverge.py"
    script.write_text(
        textwrap.dedent(
            """
            import sys, torch
            from archtools.errors import ArchtoolsFailure
            from archtools.search.runtime import Runtime
            rt = Runtime.create("cpu", "off")
            same = rt.check_same([torch.ones(4)], "alphas")
            try:
                rt.check_same([torch.ones(4) * (1 + rt.rank)], "alphas")
            except ArchtoolsFailure as exc:
                print(f"rank {rt.rank}: same={same} failure={exc}")
            rt.close()
            """
        )
    )
    res = _torchrun(str(script), cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    for rank in (0, 1):
        assert f"rank {rank}: same=0.0 failure=alphas differ across the 2 ranks" in res.stdout


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_srun_tasks_without_torchrun_form_one_run(tmp_path: Path) -> None:
    """Two tasks as ``srun --ntasks 2`` starts them (Slurm variables only, no torchrun)."""
    run = tmp_path / "run"
    sets = [x for k, v in SETTINGS.items() for x in ("--set", f"{k}={json.dumps(v)}")]
    cmd = [sys.executable, "-m", "archtools", "search", "--out", str(run), "--resolution",
           "32x32", "--steps", str(STEPS), "--batch-size", "2", "--no-progress", *sets]  # fmt: skip
    base = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    port = str(_free_port())
    slurm = {"OMP_NUM_THREADS": "1", "SLURM_NTASKS": "2", "MASTER_ADDR": "127.0.0.1",
             "MASTER_PORT": port}  # fmt: skip
    procs = [
        subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=tmp_path,
            env={**base, **slurm, "SLURM_PROCID": str(r), "SLURM_LOCALID": str(r)},
        )
        for r in range(2)
    ]
    outs = [p.communicate(timeout=240) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [err[-2000:] for _, err in outs]
    summary = json.loads((run / "run.json").read_text())
    assert summary["world_size"] == 2 and summary["steps_per_epoch"] == 8 // (2 * 2)
    counts = pd.read_csv(run / "scalars.csv").groupby("step").size()
    assert list(counts.index) == list(range(1, STEPS + 1)) and (counts == 1).all()
