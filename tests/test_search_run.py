"""Real searches at tiny sizes: budget, polarisation, DARTS argmax, reproducibility, resume, NaN."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
import torch
from typer.testing import CliRunner
from warm import CLI, start_code

from archtools.cli.main import app, main
from archtools.errors import ArchtoolsFailure
from archtools.nn import build_network
from archtools.search.checkpoint import last_checkpoint_path, load_checkpoint
from archtools.search.config import build_search_config
from archtools.search.loop import Hooks
from archtools.search.trainer import run_search
from archtools.spec import load_spec

# 32 x 32, two candidates and one fusion: a step takes a fraction of a second on one core.
TINY: dict[str, Any] = {
    "height": 32, "width": 32, "batch_size": 2, "train_size": 8, "val_size": 4,
    "num_threads": 1, "progress": False, "candidates": ["k3_e1_g3", "skip"], "fusions": ["simple"],
}  # fmt: skip
# The budget test: the hinge in units of the budget with a large lambda and arch lr (at 32 x 32
# the paper's absolute-GFLOPs hinge would be ~250 times weaker than at 512 x 512). 150 steps:
# at 32 x 32, batch 2, layers 10-15 are 1 x 1 and their batch norms see two values, so the
# float32 summation order of the kernels steers the trajectory; with 100 steps one order ended
# 5% above the budget, still converging (150 steps: within 0.3%; the previous kernels: 0.8%).
BUDGET: dict[str, Any] = {
    **TINY, "steps": 150, "checkpoint_every": 50, "flops_unit": "budget", "lambda_start": 10.0,
    "lambda_end": 100.0, "lr_arch_start": 0.05, "lr_arch_end": 0.002, "eps_end": 0.01,
    "impl": "fused",  # the kernels' order, named: auto would time both and may take either
}  # fmt: skip
REPRO: dict[str, Any] = {**TINY, "steps": 24, "checkpoint_every": 3}


def _set_flags(cfg: dict[str, Any]) -> list[str]:
    out = []
    for k, v in cfg.items():
        out += ["--set", f"{k}={json.dumps(v)}"]
    return out


@pytest.fixture(scope="module")
def budget_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("budget") / "run"
    run_search(build_search_config(BUDGET), run)
    return run


def test_expected_flops_reach_the_budget(budget_run: Path) -> None:
    summary = json.loads((budget_run / "run.json").read_text())
    budget = summary["budget_gflops"]
    assert summary["supernet_gflops"] > 2 * budget  # the budget is well below the supernet
    scalars = pd.read_csv(budget_run / "scalars.csv")
    assert scalars["flops_mean"].iloc[0] > 1.5 * budget  # it starts far above
    final = summary["final"]["flops_expected_gflops"]
    # reached: at most 1 % over (the hinge binds) and at most 2 % under (it holds a search at
    # the budget, it does not push back up from below)
    assert -0.02 * budget <= final - budget <= 0.01 * budget, (final, budget)
    # row by row the logged hinge is the loss's (SPEC section 8; unit: the budget here)
    hinge = scalars["lambda"] * (scalars["flops_expected"] - budget).clip(lower=0) / budget
    assert (hinge - scalars["loss_flops"]).abs().max() < 1e-6


def test_polarized_gates_keep_several_candidates(budget_run: Path) -> None:
    spec = load_spec(budget_run / "final_spec.json")
    sizes = [len(lay) for lay in spec.layers]
    assert max(sizes) > 1 and min(sizes) >= 1
    assert spec.meta["gate"] == "polarized" and spec.meta["step"] == BUDGET["steps"]
    assert (
        spec.meta["budget_gflops"]
        == json.loads((budget_run / "run.json").read_text())["budget_gflops"]
    )


def test_analysis_reads_the_run(budget_run: Path) -> None:
    from archtools.analysis.trace import read_trace

    trace = read_trace(budget_run)
    assert trace.weights.shape == (BUDGET["steps"], 16, 19) and not trace.damage
    assert trace.gate == "polarized" and trace.info.height == 32
    assert trace.info.budget_gflops == pytest.approx(
        json.loads((budget_run / "run.json").read_text())["budget_gflops"]
    )
    gates = pd.read_csv(budget_run / "gates.csv")
    assert list(gates.columns) == ["step", "epoch", "layer", "candidate", "alpha", "weight", "eps"]
    assert gates.groupby("step").size().eq(16 * 2 + 1).all()


@pytest.mark.parametrize("gate", ["softmax", "sigmoid"])
def test_baseline_gates_through_the_cli(tmp_path: Path, gate: str) -> None:
    run = tmp_path / "run"
    # one epoch: 8 train scenes / batch 2 = 4 steps
    args = ["search", "--out", str(run), "--gate", gate, "--epochs", "1", "--format", "json"]
    res = CliRunner().invoke(app, args + _set_flags({k: v for k, v in TINY.items()}))
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["status"] == "complete" and summary["gate"] == gate
    assert summary["steps_total"] == 4 and summary["steps_per_epoch"] == 4
    spec = load_spec(run / "final_spec.json")
    gates = pd.read_csv(run / "gates.csv")
    per_layer = gates[gates.layer < 16].groupby(["step", "layer"])["weight"].sum()
    if gate == "softmax":
        assert all(len(lay) == 1 for lay in spec.layers)
        assert (per_layer - 1).abs().max() < 1e-6 and (gates["eps"] == 1.0).all()
    else:  # DNAL: eps is 1 / scale, decaying from 1 to 0.01 (scale growing 1 -> 100)
        eps = gates.groupby("step")["eps"].first()
        assert eps.iloc[0] == pytest.approx(1.0) and eps.iloc[-1] == pytest.approx(0.01)
        a = gates[(gates.step == 1) & (gates.layer < 16)]
        want = torch.sigmoid(torch.tensor(a["alpha"].to_numpy())).numpy()
        assert (a["weight"] - want).abs().max() < 1e-6


def _straight(tmp: Path, name: str, **over: Any) -> Path:
    run = tmp / name
    run_search(build_search_config(REPRO, over), run)
    return run


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _straight(tmp_path_factory.mktemp("straight"), "run")


def test_reproducible_from_the_seed(straight_run: Path, tmp_path: Path) -> None:
    again = _straight(tmp_path, "again")
    for name in ("gates.csv", "scalars.csv"):
        assert (again / name).read_bytes() == (straight_run / name).read_bytes()
    other = _straight(tmp_path, "other", seed=1, steps=3)  # another seed: other init and data
    losses = ["loss_task", "loss_train"]
    first = pd.read_csv(straight_run / "scalars.csv")[losses].head(3)
    assert (pd.read_csv(other / "scalars.csv")[losses] != first).all().all()


def _rows_per_step(path: Path) -> pd.Series:
    return pd.read_csv(path).groupby("step").size()


def test_sigkill_and_resume_log_every_step_once(straight_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "killed"
    # `archtools search` in a real process (a warm fork: tests/warm.py)
    proc = start_code(CLI, "search", "--out", str(run), *_set_flags(REPRO),
                      env={"OMP_NUM_THREADS": "1"})  # fmt: skip
    scalars, ck = run / "scalars.csv", last_checkpoint_path(run)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        rows = len(scalars.read_text().splitlines()) - 1 if scalars.is_file() else 0
        if ck.is_file() and rows >= 8:
            break
        time.sleep(0.02)
    assert proc.poll() is None, f"the search ended before it could be killed: {proc.stderr_text()}"
    os.kill(proc.pid, signal.SIGKILL)
    proc.result(timeout=120)
    killed_at = load_checkpoint(ck)["step"]
    logged = _rows_per_step(scalars).index.max()
    assert 0 < killed_at < REPRO["steps"] and logged >= killed_at
    with pytest.raises(SystemExit) as exit_info:
        main(["search", "--out", str(run), "--resume", "--format", "json"])
    assert exit_info.value.code == 0
    for name, per_step in (("gates.csv", 16 * 2 + 1), ("scalars.csv", 1)):
        counts = _rows_per_step(run / name)
        assert list(counts.index) == list(range(1, REPRO["steps"] + 1))
        assert (counts == per_step).all()
    summary = json.loads((run / "run.json").read_text())
    assert summary["status"] == "complete" and summary["resumed_from"] == [killed_at]
    # the resumed run is the very run that was never stopped
    for name in ("gates.csv", "scalars.csv"):
        assert (run / name).read_bytes() == (straight_run / name).read_bytes()


def nan_images_at(step: int) -> Hooks:
    """The test-only fault: NaN images in the weights step of ``step``."""
    return Hooks(
        on_batch=lambda s, phase, x: x * float("nan") if (s, phase) == (step, "weights") else x
    )


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path: Path) -> None:
    run = tmp_path / "nan"
    cfg = build_search_config({**TINY, "steps": 8, "checkpoint_every": 3})
    with pytest.raises(ArchtoolsFailure, match=r"non-finite loss \(nan\).* step 5.*last good"):
        run_search(cfg, run, hooks=nan_images_at(5))
    assert load_checkpoint(last_checkpoint_path(run))["step"] == 3
    summary = json.loads((run / "run.json").read_text())
    assert summary["status"] == "failed" and "step 5" in summary["failure"]
    assert not (run / "final_spec.json").exists()
    # the kept checkpoint resumes (without the fault) to a complete, step-unique trace
    run_search(cfg, run, resume=True)
    assert list(_rows_per_step(run / "scalars.csv").index) == list(range(1, 9))


def test_nan_exit_code_through_main(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # a real divergence: AdamW with lr 1e30 overflows the weights after the first step
    flags = _set_flags({**TINY, "lr_weights": 1e30})
    with pytest.raises(SystemExit) as exit_info:
        main(["search", "--out", str(tmp_path / "r"), "--steps", "2", *flags])
    assert exit_info.value.code == 1
    assert "non-finite loss" in capsys.readouterr().err


def test_train_a_discrete_network_from_a_spec(budget_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "train"
    flags = _set_flags({"train_size": 8, "val_size": 4, "num_threads": 1, "progress": False})
    spec_path = budget_run / "final_spec.json"
    with pytest.raises(SystemExit) as exit_info:
        main(["train", str(spec_path), "--out", str(out), "--steps", "3", "--batch-size", "2",
              "--format", "json", *flags])  # fmt: skip
    assert exit_info.value.code == 0
    ck = torch.load(out / "model.pt", weights_only=True)
    spec = load_spec(spec_path)
    assert ck["spec"]["layers"] == spec.layers and ck["step"] == 3
    net = build_network(spec)
    net.load_state_dict(ck["state_dict"])
    with torch.no_grad():
        assert net.eval()(torch.zeros(1, 3, 32, 32)).shape == (1, 9, 8, 8)
    rows = pd.read_csv(out / "scalars.csv")
    assert list(rows["step"]) == [1, 2, 3] and rows["loss_val"].notna().iloc[-1]


def test_demo_search_runs_and_replaces_its_previous_run(tmp_path: Path) -> None:
    from archtools.search import run_demo_search

    run = tmp_path / "demo"
    for _ in range(2):  # the second run replaces the first instead of refusing
        result = run_demo_search(run, steps=1, progress=False, train_size=4, val_size=2)
    assert result.summary["status"] == "complete" and result.summary["steps_done"] == 1
    assert (run / "final_spec.json").is_file() and len(pd.read_csv(run / "scalars.csv")) == 1
