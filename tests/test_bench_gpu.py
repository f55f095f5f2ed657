"""`archtools bench gpu`: its note without CUDA, and its CPU dry mode end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from warm import CLI, Completed, run_code

from archtools.bench import gpu
from archtools.deploy.correlate import spearman
from archtools.flops.conventions import CONVENTIONS


def _bench_gpu(*args: str) -> Completed:
    """``archtools bench gpu ARGS`` in its own process (a warm fork, tests/warm.py)."""
    return run_code(CLI, "bench", "gpu", *args, timeout=900)


@pytest.mark.skipif(torch.cuda.is_available(), reason="the note is for machines without CUDA")
def test_without_cuda_one_line_and_exit_0(tmp_path: Path) -> None:
    out = tmp_path / "bench-gpu.md"
    proc = _bench_gpu("--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "no CUDA device" in proc.stdout and len(proc.stdout.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.slow
def test_dry_run_every_part(tmp_path: Path) -> None:
    out = tmp_path / "bench-gpu.md"
    proc = _bench_gpu("--dry-run", "--out", str(out), "--format", "json")
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["dry_run"] is True and res["size"] == gpu.DRY.size
    impls = {r["impl"] for r in res["steps"]}
    assert impls == {"naive", "fused"} and res["default_choice"]["impl"] in impls
    for r in res["steps"]:
        assert r["error"] is None and r["step_s"] > 0 and len(r["steps_s"]) == 1
        assert r["estimate_bytes"] > 0
    rr = res["resume"]
    # killed once step 1 was logged, resumed, and every step is in the trace once
    assert rr["logged_at_kill"] >= gpu.DRY.kill_at and rr["resume_rc"] == 0
    assert rr["logged_steps"] == list(range(1, gpu.DRY.steps + 1)) and rr["every_step_once"]
    text = out.read_text()
    assert "dry run on the CPU" in text and gpu.DRY_NOTE in text
    assert "every step logged exactly once: **True**" in text
    # part 4: the sampled networks measured, every dialect and params ranked against them
    lat = res["latency"]
    assert lat["n"] == gpu.DRY.latency_n and lat["clock"] == "wall"
    assert {r["kind"] for r in lat["rows"]} == {"uniform", "budget"}
    assert all(r["measured_ms"] > 0 for r in lat["rows"])
    assert [s["predictor"] for s in lat["stats"]] == [f"flops.{c}" for c in CONVENTIONS] + [
        "params"
    ]
    fv = next(s for s in lat["stats"] if s["predictor"] == "flops.fvcore")
    ms = np.array([r["measured_ms"] for r in lat["rows"]])
    assert fv["spearman"] == spearman(np.array([r["flops.fvcore"] for r in lat["rows"]]), ms)
    assert "## Latency: FLOPs and params against measured milliseconds" in text
    assert f"| flops.fvcore | {fv['spearman']:.3f} |" in text


def test_logged_steps_reads_the_trace(tmp_path: Path) -> None:
    assert gpu.logged_steps(tmp_path) == []
    (tmp_path / "scalars.csv").write_text("step,epoch,loss\n1,0,0.5\n2,0,0.4\n")
    assert gpu.logged_steps(tmp_path) == [1, 2]
