"""One rule for "the architecture of a run", and ``discretize RUN`` equal to ``final_spec.json``.

Two real 2-step 32x32 searches (budget 0.01 GFLOPs, so that the fit to the budget changes the
thresholded architecture) stand in for the issue's runs ``c`` and ``a``. Every command that
takes a run directory must use its ``final_spec.json`` and say so; ``--step``/``--threshold``
ask for a trace step and say it is unfitted; ``discretize RUN`` decides again from the recorded
inputs and reproduces ``final_spec.json``, fusion and fit included.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from archtools.analysis.diff import diff_specs
from archtools.analysis.discrete import discretize
from archtools.analysis.final import FINAL_SELECTION_NAME, read_selection
from archtools.analysis.sources import run_architecture
from archtools.analysis.trace import read_trace
from archtools.cli.main import app, main
from archtools.errors import ArchtoolsError
from archtools.flops import arch_cost
from archtools.search.config import build_search_config
from archtools.search.trainer import run_search
from archtools.spec import load_spec, parse_spec

runner = CliRunner()
TINY: dict[str, Any] = {
    "height": 32, "width": 32, "batch_size": 2, "train_size": 8, "val_size": 4,
    "num_threads": 1, "progress": False, "steps": 2, "budget_gflops": 0.01,
    "candidates": ["k3_e1_g3", "k3_e6_g5", "k5_e3_g3", "k7_e6_g3", "skip"],
}  # fmt: skip


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("runs")
    for name, seed in (("c", 0), ("a", 1)):
        run_search(build_search_config({**TINY, "seed": seed}), root / name)
    return root / "c", root / "a"


def _ok(args: list[str]) -> Any:
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    return r


def test_every_run_command_uses_the_final_spec_and_says_so(runs: tuple[Path, Path]) -> None:
    c, a = runs
    final_c, final_a = load_spec(c / "final_spec.json"), load_spec(a / "final_spec.json")
    trace_c = discretize(read_trace(c), 0.5)
    assert trace_c.compact_id() != final_c.compact_id()  # the fit matters here
    spec, what = run_architecture(c)
    assert spec.compact_id() == final_c.compact_id() and "final_spec.json" in what
    # diff: the two final specs, not the trace's last steps
    r = _ok(["diff", str(c), str(a), "--format", "json"])
    got = json.loads(r.stdout)
    want = diff_specs(final_c, final_a)
    assert got["identical"] == want["identical"] and got["a"] == want["a"] and got["b"] == want["b"]
    assert r.stderr.count("final_spec.json") == 2
    # flops: the final spec's total
    r = _ok(["flops", str(c), "--format", "json"])
    total = arch_cost(final_c.to_arch(), 32, 32, final_c.keypoints).total_flops
    assert json.loads(r.stdout)["total_flops"] == total and "final_spec.json" in r.stderr
    # graph and plot arch
    r = _ok(["graph", str(c), "-o", str(c.parent / "g.json"), "--format", "json"])
    assert "final_spec.json" in r.stderr
    r = _ok(["plot", "arch", str(c), "-o", str(c.parent / "arch.png")])
    assert "final_spec.json" in r.stderr
    # report: the final spec's architecture, the provenance says which
    out = c.parent / "report"
    _ok(["report", str(c), "-o", str(out)])
    md = (out / "report.md").read_text()
    assert final_c.compact_id() in md and "final_spec.json (the trainer's architecture" in md


def test_step_and_threshold_ask_for_the_trace_unfitted(runs: tuple[Path, Path]) -> None:
    c, a = runs
    r = _ok(["diff", str(c), str(a), "--step", "2", "--format", "json"])
    got = json.loads(r.stdout)
    assert got["a"]["compact_id"] == discretize(read_trace(c), 0.5, 2).compact_id()
    assert r.stderr.count("trace step 2") == 2 and "not fitted to the budget" in r.stderr
    r = _ok(["flops", str(c), "--threshold", "0.3", "--format", "json"])
    assert "weight >= 0.3, not fitted" in r.stderr and "--threshold" in r.stderr
    with pytest.raises(ArchtoolsError, match="--step applies to a run directory"):
        run_architecture(c / "final_spec.json", step=1)


def test_a_run_without_final_spec_says_it_is_the_trace(
    runs: tuple[Path, Path], tmp_path: Path
) -> None:
    c, _ = runs
    copy = tmp_path / "running"
    shutil.copytree(c, copy, ignore=shutil.ignore_patterns("checkpoints"))
    (copy / "final_spec.json").unlink()
    spec, what = run_architecture(copy)
    assert "trace step 2" in what and "no final_spec.json" in what
    assert spec.compact_id() == discretize(read_trace(copy), 0.5).compact_id()


def test_train_and_eval_take_a_run_directory(runs: tuple[Path, Path], tmp_path: Path) -> None:
    from archtools.data.synthetic import write_descriptor

    c, _ = runs
    final = load_spec(c / "final_spec.json")
    args = ["train", str(c), "--out", str(tmp_path / "t"), "--steps", "1", "--batch-size", "2",
            "--set", "train_size=4", "--set", "val_size=2", "--set", "progress=false"]  # fmt: skip
    r = _ok([*args, "--format", "json"])
    assert "final_spec.json" in r.stderr
    assert load_spec(tmp_path / "t" / "spec.json").compact_id() == final.compact_id()
    write_descriptor(tmp_path / "syn", n=2, height=32, width=32)
    r = _ok(["eval", str(c), "--random-init", "-d", str(tmp_path / "syn"), "--format", "json"])
    assert json.loads(r.stdout)["settings"]["compact_id"] == final.compact_id()
    assert "final_spec.json" in r.stderr
    # a training run directory is not a search's: refused as eval and flops refuse it (no trace)
    r = runner.invoke(app, ["export", str(tmp_path / "t"), "-o", str(tmp_path / "t.pt")])
    assert isinstance(r.exception, ArchtoolsError)  # exit code 2 from main
    assert "no gates.parquet or gates.csv" in str(r.exception)
    assert not (tmp_path / "t.pt").exists()


def test_export_and_latency_measure_take_a_run_directory(
    runs: tuple[Path, Path], tmp_path: Path
) -> None:
    """export and latency measure read a run as every other command does (issue 25)."""
    c, _ = runs
    final = load_spec(c / "final_spec.json")
    step2 = discretize(read_trace(c), 0.5, 2).compact_id()
    assert step2 != final.compact_id()  # the fit matters: --step is seen to be honoured
    for extra, want, said in (([], final.compact_id(), "final_spec.json"),
                              (["--step", "2"], step2, "trace step 2")):  # fmt: skip
        out = tmp_path / f"net{len(extra)}.pt"  # TorchScript: checked against eager, no onnx
        r = _ok(["export", str(c), "-o", str(out), *extra, "--format", "json"])
        assert json.loads(r.stdout)["metadata"]["archtools.compact_id"] == want
        assert said in r.stderr and out.is_file()
        r = _ok(["latency", "measure", str(c), "--backend", "torch", "--warmup", "0", "--runs",
                 "2", "--min-runs", "1", "--max-seconds", "0.01", *extra, "--format", "json"])
        assert json.loads(r.stdout)["compact_id"] == want and said in r.stderr


def test_discretize_run_reproduces_the_final_spec(runs: tuple[Path, Path]) -> None:
    for run in runs:
        final = load_spec(run / "final_spec.json")
        sel = read_selection(run)
        assert sel is not None and sel.step == 2
        r = _ok(["discretize", str(run), "--format", "json"])
        got = json.loads(r.stdout)
        assert parse_spec(got).compact_id() == final.compact_id(), run.name
        assert got["name"] == final.name and got["fusion"] == final.fusion
        assert got["meta"]["fit"] == final.meta["fit"]  # the same numbers, the same decision
        r = _ok(["discretize", str(run)])
        assert FINAL_SELECTION_NAME in r.stdout
    # --step asks for the trace's row (the weights before that step's update)
    r = _ok(["discretize", str(runs[0]), "--step", "2", "--format", "json"])
    assert json.loads(r.stdout)["meta"]["generator"].endswith(".discretize")


def test_a_malformed_final_selection_is_refused(
    runs: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    c, _ = runs
    copy = tmp_path / "bad"
    shutil.copytree(c, copy, ignore=shutil.ignore_patterns("checkpoints"))
    d = json.loads((copy / FINAL_SELECTION_NAME).read_text())
    d["weights"] = d["weights"][:3]
    (copy / FINAL_SELECTION_NAME).write_text(json.dumps(d))
    with pytest.raises(SystemExit) as info:
        main(["discretize", str(copy)])
    err = capsys.readouterr().err
    assert info.value.code == 2 and f"{FINAL_SELECTION_NAME}: weights: expected shape" in err
    assert len(err.strip().splitlines()) == 1  # one line, no traceback
