"""CLI: `space count`, `space histogram`, `sample --budget-gflops` and `bench budget`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from archtools.budget import count_under_budget
from archtools.cli.main import app, main
from archtools.flops import arch_cost
from archtools.spec import parse_spec

RUNNER = CliRunner()
RES = "64x64"
BUDGET_G = 0.15  # in the lower tail at 64x64 (mean ~0.2 GFLOPs)


def _run(*args: str) -> str:
    result = RUNNER.invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return result.stdout


def test_count_json_has_exact_decimal_strings() -> None:
    data = json.loads(
        _run("space", "count", "--budget-gflops", str(BUDGET_G), "-r", RES, "-f", "json")
    )
    lower, upper = int(data["count_lower"]), int(data["count_upper"])
    ref = count_under_budget(None, BUDGET_G * 1e9, 64, 64)
    assert (lower, upper) == (ref.count_lower, ref.count_upper)
    assert lower <= upper and data["relative_width"] <= 1e-3
    assert 0 < data["fraction"] < 1 and data["budget_flops"] == 150_000_000
    assert [f["fusion"] for f in data["per_fusion"]] == ["simple", "dilated", "se", "attention"]


def test_count_range_and_text_formats() -> None:
    args = ["space", "count", "-b", "0.25", "--min-gflops", "0.2", "-r", RES]
    data = json.loads(_run(*args, "-f", "json"))
    assert data["min_flops"] == 200_000_000
    ref = count_under_budget(None, 0.25e9, 64, 64, min_flops=0.2e9)
    assert int(data["count_lower"]) == ref.count_lower
    table = _run(*args)
    assert "count lower" in table and "0.2 <= FLOPs <= 0.25 G" in table
    assert "| fusion | count lower | count upper |" in _run(*args, "-f", "md")


def test_count_bad_input_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (
        ["space", "count", "-b", "-1", "-r", RES],
        ["space", "count", "-b", "0.1", "--min-gflops", "0.2", "-r", RES],
        ["space", "count", "-b", "0.1", "--rel-width", "2", "-r", RES],
    ):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert capsys.readouterr().err.startswith("archtools: error:")


def test_histogram_writes_a_png(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "hist.png"
    data = json.loads(
        _run(
            "space",
            "histogram",
            "-o",
            str(out),
            "-b",
            "0.15",
            "-b",
            "0.25",
            "-r",
            RES,
            "-f",
            "json",
        )
    )
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert data["path"] == str(out) and len(data["budgets"]) == 2
    assert [p.name for p in out.parent.iterdir()] == ["hist.png"]  # no temporary left behind


def test_sample_under_budget_specs_fit_and_repeat() -> None:
    args = ["sample", "-n", "3", "--seed", "4", "--budget-gflops", str(BUDGET_G), "-r", RES]
    lines = _run(*args).strip().splitlines()
    assert len(lines) == 3 and _run(*args).strip().splitlines() == lines
    for line in lines:
        spec = parse_spec(json.loads(line))
        flops = arch_cost(spec.to_arch(), 64, 64, spec.keypoints).total_flops
        assert flops <= BUDGET_G * 1e9 and spec.meta["flops"] == flops
        assert spec.meta["sampler"] == "budget"


def test_bench_budget_writes_report(tmp_path: Path) -> None:
    from archtools.bench.budget import run_budget_bench, write_budget_report

    res = run_budget_bench(resolution=(64, 64), budgets_gflops=(0.15,), n_samples=2000, repeats=1)
    path = tmp_path / "bench-budget.md"
    write_budget_report(res, path)
    text = path.read_text()
    assert "# Benchmark: counting and sampling under a FLOPs budget" in text
    assert f"{res['samples_per_s']:,.0f} /s" in text
    assert res["counts"][0]["baseline_1mflop_contains"]


def test_sample_under_budget_counts_in_the_named_convention() -> None:
    """``--convention torch``: the budget holds in FlopCounterMode's count (2 per multiply-add)."""
    budget = 2 * BUDGET_G  # the torch dialect counts about twice fvcore's figure
    args = ["sample", "-n", "2", "--budget-gflops", str(budget), "-r", RES, "--convention", "torch"]
    for line in _run(*args).strip().splitlines():
        spec = parse_spec(json.loads(line))
        torch_flops = arch_cost(spec.to_arch(), 64, 64, spec.keypoints, "torch").total_flops
        assert torch_flops <= budget * 1e9 and spec.meta["flops"] == torch_flops
