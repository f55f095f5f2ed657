"""``archtools study``: a tiny study at 32x32 (search, fit, train, eval), resuming, the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
import yaml

from archtools.errors import ArchtoolsError
from archtools.flops import GFLOP, arch_cost
from archtools.spec import load_spec
from archtools.study import load_study_config, run_study, write_report
from archtools.study.runner import RESULT_NAME, RUNS_DIR

TINY: dict[str, Any] = {
    "name": "tiny",
    "gates": ["polarized"],
    "budget_fractions": [0.3],
    "seeds": [0],
    "common": {
        "resolution": "32x32", "batch_size": 2, "train_size": 8, "val_size": 4, "num_threads": 1,
    },
    "search": {
        "candidates": ["k3_e1_g3", "k3_e3_g5", "k5_e6_g3", "skip"],
        "fusions": ["simple", "se"], "steps": 4, "checkpoint_every": 2,
    },
    "train": {"steps": 4, "checkpoint_every": 2},
    "eval": {"n": 4},
}  # fmt: skip


def _write(tmp: Path, **changes: Any) -> Path:
    path = tmp / "study.yaml"
    path.write_text(yaml.safe_dump({**TINY, **changes}))
    return path


def _meets_budget_exactly(study: Path, row: dict[str, Any]) -> None:
    """The fitted spec's FLOPs, recomputed with the analytic tables, are within the budget."""
    spec = load_spec(study / RUNS_DIR / row["run"] / "search" / "final_spec.json")
    flops = arch_cost(spec.to_arch(), spec.input.height, spec.input.width, spec.keypoints)
    assert flops.total_flops == row["fitted_flops"]
    assert flops.total_flops <= int(row["budget_gflops"] * GFLOP)
    assert row["meets_budget"] is True


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict[str, Any]]]:
    d = tmp_path_factory.mktemp("study")
    cfg = load_study_config(_write(d))
    return d, run_study(cfg, d)


def test_a_tiny_study_meets_its_budget_and_reports(tiny: tuple[Path, list[dict[str, Any]]]) -> None:
    d, rows = tiny
    (row,) = rows
    assert (row["gate"], row["seed"]) == ("polarized", 0)
    _meets_budget_exactly(d, row)
    assert row["expected_gflops"] > 0 and row["thresholded_gflops"] > 0
    assert 0 <= row["add_s_accuracy"] <= 1 and row["keypoint_error_px"] >= 0
    files = write_report(rows, d, "tiny")
    assert all(f.is_file() and f.stat().st_size > 0 for f in files)
    csv = pd.read_csv(d / "study.csv")
    assert list(csv["run"]) == [row["run"]]
    assert "Table 3" in (d / "report.md").read_text()


def test_a_finished_run_is_skipped_and_a_broken_stage_redone(
    tiny: tuple[Path, list[dict[str, Any]]],
) -> None:
    d, rows = tiny
    run_dir = d / RUNS_DIR / rows[0]["run"]
    cfg = load_study_config(d / "study.yaml")
    before = (run_dir / RESULT_NAME).stat().st_mtime_ns
    assert run_study(cfg, d) == rows
    assert (run_dir / RESULT_NAME).stat().st_mtime_ns == before
    # a run interrupted after its search: the search is kept, training and evaluation redone
    gates = (run_dir / "search" / "gates.csv").stat().st_mtime_ns
    (run_dir / RESULT_NAME).unlink()
    (run_dir / "train" / "run.json").unlink()
    (run_dir / "train" / "checkpoints" / "last.pt").unlink()
    (again,) = run_study(cfg, d)
    assert (run_dir / "search" / "gates.csv").stat().st_mtime_ns == gates
    assert again["compact_id"] == rows[0]["compact_id"]
    _meets_budget_exactly(d, again)


def test_bad_study_keys_are_named(tmp_path: Path) -> None:
    with pytest.raises(ArchtoolsError, match="gates"):
        load_study_config(_write(tmp_path, gates=["argmaxx"]))
    with pytest.raises(ArchtoolsError, match="stepz"):
        load_study_config(_write(tmp_path, search={"stepz": 3}))


@pytest.mark.slow
def test_cli_runs_gates_in_parallel_jobs(tmp_path: Path) -> None:
    """Two gates at once (--jobs 2): one row each, softmax one candidate per layer, both fit."""
    path = _write(tmp_path, gates=["polarized", "softmax"])
    env = {**os.environ, "ARCHTOOLS_DEBUG": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "archtools", "study", str(path), "--jobs", "2", "--format", "json"],
        capture_output=True, text=True, env=env, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads(proc.stdout)["rows"]
    assert [r["gate"] for r in rows] == ["polarized", "softmax"]
    for row in rows:
        _meets_budget_exactly(tmp_path, row)
    assert rows[1]["candidates"] == 16
