"""`archtools bench latency` at 32x32: a real ONNX Runtime table, real searches, real timings."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("onnxruntime")

from archtools.bench.latency import markdown, run_latency_budget_bench
from archtools.deploy.latency import Protocol
from archtools.flops.latency_table import LatencyTable
from archtools.spec import load_spec

QUICK = Protocol(0, 1, 2, 0.01)
SMALL = {"train_size": 4, "val_size": 2, "checkpoint_every": 2, "impl": "naive"}


def test_latency_budget_bench_mechanics(tmp_path: Path) -> None:
    report = tmp_path / "latency-budget.md"
    d = run_latency_budget_bench(
        32, 32, (0.5,), steps=2, n_error=4, runs=str(tmp_path / "runs"), report=str(report),
        progress=False, table_protocol=QUICK, protocol=QUICK, search_overrides=SMALL,
    )  # fmt: skip
    table = LatencyTable.load(d["table"])
    assert table.backend == "onnxruntime" and (table.height, table.width) == (32, 32)
    assert len(d["errors"]) == 4
    for r in d["errors"]:  # the error is the measured one against the table's prediction
        m, p = r["measured_ms"], r["predicted_ms"]  # each rounded to 1e-4 ms, as the error
        bound = 0.5e-4 * (1 + m / p) / (p - 0.5e-4) + 0.5e-4  # what the roundings can move
        assert r["error"] == pytest.approx((m - p) / p, abs=bound)
    (r,) = d["results"]
    assert r["budget_ms"] == pytest.approx(0.5 * d["dearest_ms"], abs=1e-4)
    spec = load_spec(Path(r["run"]) / "final_spec.json")
    assert spec.compact_id() == r["compact_id"]
    assert r["fitted_ms"] == spec.meta["fit"]["fitted_ms"]
    assert r["predicted_ms"] == pytest.approx(table.predict_ms(spec.to_arch()), abs=1e-4)
    assert r["bound_ms"] == pytest.approx(r["budget_ms"] * (1 + max(0.0, d["e95"])), rel=1e-3)
    assert r["within_bound"] == (r["measured_ms"] <= r["bound_ms"])
    assert r["measured_ms"] > 0
    text = report.read_text()
    assert text == markdown(d) and "| budget ms |" in text and d["machine_line"] in text
    assert json.loads(report.with_suffix(".json").read_text())["results"][0] == r


def test_bench_latency_bad_budgets(tmp_path: Path) -> None:
    out = tmp_path / "r.md"
    cmd = [sys.executable, "-m", "archtools", "bench", "latency", "--budgets", "a,b", "-o",
           str(out)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--budgets" in proc.stderr
    assert "Traceback" not in proc.stderr and not out.exists()
