"""What the CLI says agrees with itself (issue 28, item 4): --verify against the convention's
own tool, whether each tool imports here, sample --min-gflops, Markdown without HTML entities,
the trace summary rounded as the tables are."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from archtools.analysis.synth import synth_run
from archtools.cli.main import app, main
from archtools.flops import arch_cost
from archtools.space import SearchSpace
from archtools.spec import ArchSpec, parse_spec, save_spec

runner = CliRunner()


@pytest.fixture
def spec64(tmp_path: Path) -> Path:
    arch = SearchSpace.full().sample(1, rng=3)[0]
    path = tmp_path / "s64.json"
    save_spec(ArchSpec.from_arch(arch, name="s", height=64, width=64, keypoints=9), path)
    return path


def _json(args: list[str]) -> dict:  # type: ignore[type-arg]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    return dict(json.loads(r.stdout))


def test_verify_counts_with_the_named_conventions_own_tool(spec64: Path) -> None:
    pytest.importorskip("thop")
    got = _json(["flops", str(spec64), "--convention", "thop", "--verify", "-f", "json"])
    assert got["verify"] == {"ok": True, "against": "thop (thop)", "checks": 1, "mismatches": []}
    # a dialect without a tool of its own is verified in fvcore's convention, and says so
    r = runner.invoke(app, ["flops", str(spec64), "--convention", "torch-train-corrected",
                            "--verify"])  # fmt: skip
    assert r.exit_code == 0 and "no tool of its own" in r.stdout and "verified fvcore" in r.stdout
    fv = _json(["flops", str(spec64), "--verify", "-f", "json"])
    assert fv["verify"]["against"] == "fvcore" and fv["verify"]["checks"] > 1


def test_conventions_say_whether_each_tool_imports_here() -> None:
    r = runner.invoke(app, ["conventions", "-f", "json"])
    assert r.exit_code == 0, r.output
    rows = {d["name"]: d for d in json.loads(r.stdout)}
    assert all("tool_imports" in d for n, d in rows.items() if "alias_of" not in d)
    try:
        importlib.import_module("calflops")
        plain = None
    except Exception as exc:  # its __init__ needs transformers
        plain = exc
    status = rows["calflops"]["tool_status"]
    if plain is None:
        assert status == "imports here"
    else:
        assert status.startswith("`import calflops` fails") and str(plain) in status
    assert rows["fvcore"] == {**rows["fvcore"], "tool_imports": True, "tool_status": "imports here"}


def test_sample_min_gflops_bounds_every_sample(capsys: pytest.CaptureFixture[str]) -> None:
    r = runner.invoke(app, ["sample", "-n", "4", "-r", "64x64", "--budget-gflops", "0.3",
                            "--min-gflops", "0.25"])  # fmt: skip
    assert r.exit_code == 0, r.output
    specs = [parse_spec(json.loads(line)) for line in r.stdout.splitlines()]
    for s in specs:
        total = arch_cost(s.to_arch(), 64, 64, s.keypoints).total_flops
        assert 0.25e9 <= total <= 0.3e9 and s.meta["min_flops"] == 250_000_000
    for bad, why in ((["--budget-gflops", "0.3", "--min-gflops", "0.4"], "above the budget"),
                     (["--min-gflops", "0.4"], "needs --budget-gflops")):  # fmt: skip
        with pytest.raises(SystemExit) as info:
            main(["sample", "-r", "64x64", *bad])
        assert info.value.code == 2 and why in capsys.readouterr().err


def test_markdown_report_has_no_html_entities(tmp_path: Path) -> None:
    a = synth_run(tmp_path / "a", steps=20, height=64, width=64, seed=0)
    b = synth_run(tmp_path / "b", steps=20, height=64, width=64, seed=1)
    r = runner.invoke(app, ["report", str(a), "--compare", str(b), "-o", str(tmp_path / "r")])
    assert r.exit_code == 0, r.output
    md = (tmp_path / "r" / "report.md").read_text()
    assert "&gt;" not in md and "&lt;" not in md and "&amp;" not in md
    assert "-> " in md and ">= 0.5 keeps" in md  # the arrows and comparisons as written


def test_trace_summary_is_rounded_as_the_tables(tmp_path: Path) -> None:
    run = synth_run(tmp_path / "a", steps=20, height=64, width=64)
    r = runner.invoke(app, ["trace", str(run)])
    assert r.exit_code == 0, r.output
    data = _json(["trace", str(run), "-f", "json"])["summary"]
    shown = dict(line.split(None, 1) for line in r.stdout.split("\n\n")[0].splitlines())
    for key, value in data.items():
        if isinstance(value, float):
            assert shown[key].strip() == f"{value:.4g}", key  # 4 significant digits


def test_python_m_archtools_help_is_plain_off_a_terminal() -> None:
    out = subprocess.run([sys.executable, "-m", "archtools", "flops", "--help"],
                         capture_output=True, text=True, check=True, timeout=60).stdout  # fmt: skip
    assert "╭" not in out and max(len(line) for line in out.splitlines()) <= 80
