"""Resume is exact at every moment: a search killed at each phase the loop's hooks reach.

A real child process (a warm fork, :mod:`warm`: the interpreter's imports done once) runs a
2-step 32x32 search (restricted candidates, a checkpoint every step)
and sends itself SIGTERM or SIGKILL from a hook at one phase: inside a step (its weights batch),
between the weights and the architecture step, after the last step, during the final
discretisation and between ``final_spec.json`` and ``run.json``. ``archtools search --resume``
then finishes it, and its ``gates.csv``, ``scalars.csv`` and ``final_spec.json`` must be the
bytes of the one uninterrupted run (a module fixture, run the same way). Every run directory
is named ``run`` so that the spec's provenance (the run's name) is the same.
"""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import Any

import pytest
from warm import Completed, run_code

from archtools.cli.main import main

TINY: dict[str, Any] = {
    "height": 32, "width": 32, "batch_size": 2, "train_size": 8, "val_size": 4,
    "num_threads": 1, "progress": False, "steps": 2, "checkpoint_every": 1,
    "budget_gflops": 0.01, "candidates": ["k3_e1_g3", "k5_e3_g3", "skip"],
    "fusions": ["simple", "se"],
}  # fmt: skip
COMPARED = ("gates.csv", "scalars.csv", "final_spec.json")

# the child: a search whose hook, at PHASE, sends SIGNAL to its own process
CHILD = """
import json, os, signal, sys
from archtools.search.config import build_search_config
from archtools.search.loop import Hooks
from archtools.search.trainer import run_search

out, phase, sig, cfg = sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4])
kind, _, at = phase.partition("@")

def fire(now):
    if now == phase:
        os.kill(os.getpid(), getattr(signal, sig))

hooks = Hooks(
    on_batch=lambda s, p, x: (fire(f"{p}@{s}"), x)[1],
    after_step=lambda s: fire(f"after@{s}"),
    on_phase=lambda p, s: fire(p),
)
run_search(build_search_config(cfg), out, hooks=hooks)
"""

PHASES = [
    "weights@2",  # inside a step (step 1 checkpointed), before its weights step
    "arch@2",  # between the weights and the architecture step (the reported SIGTERM moment)
    "after@2",  # after the last step (its checkpoint written)
    "discretize",  # the final discretisation
    "report",  # final_spec.json written, run.json not yet
]


def _run_child(out: Path, phase: str, sig: str) -> Completed:
    return run_code(CHILD, str(out), phase, sig, json.dumps(TINY), env={"OMP_NUM_THREADS": "1"})


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    out = tmp_path_factory.mktemp("reference") / "run"
    done = _run_child(out, "never", "SIGTERM")
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads((out / "run.json").read_text())["status"] == "complete"
    return {name: (out / name).read_bytes() for name in COMPARED}


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGKILL"])
@pytest.mark.parametrize("phase", PHASES)
def test_resume_after_a_kill_ends_as_the_uninterrupted_run(
    tmp_path: Path, reference: dict[str, bytes], phase: str, sig: str
) -> None:
    out = tmp_path / "run"
    killed = _run_child(out, phase, sig)
    err = killed.stderr
    if sig == "SIGKILL":
        assert killed.returncode == -signal.SIGKILL, err[-2000:]
    elif phase in ("discretize", "report"):  # after the loop: the default action, no handler
        assert killed.returncode == -signal.SIGTERM, err[-2000:]
    elif phase == "after@2":  # past the loop's last look at the flag: the run completes
        assert killed.returncode == 0, err[-2000:]
    else:  # the step in progress ends, a checkpoint, then the stop
        assert killed.returncode == 1 and "stopped by SIGTERM" in err, err[-2000:]
    status = json.loads((out / "run.json").read_text())["status"]
    with pytest.raises(SystemExit) as info:
        main(["search", "--out", str(out), "--resume", "--format", "json"])
    assert info.value.code == 0
    for name in COMPARED:
        assert (out / name).read_bytes() == reference[name], f"{name} after {sig} at {phase}"
    assert json.loads((out / "run.json").read_text())["status"] == "complete", status
