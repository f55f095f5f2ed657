"""A latency-budgeted search at 32x32: the hinge on the table's expected latency, the fit against
the table, expected / thresholded / fitted ms in run.json and the final spec; config errors;
``discretize RUN`` of such a search gives its final spec (the same latency fit)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from archtools.deploy.latency import Protocol
from archtools.deploy.table import build_table
from archtools.errors import ArchtoolsError
from archtools.flops.latency_table import ForeignTableWarning, LatencyTable
from archtools.search.config import build_search_config
from archtools.search.latency import LatencyBudget
from archtools.search.trainer import run_search
from archtools.space.arch import Arch
from archtools.space.candidates import CANDIDATE_NAMES
from archtools.spec import load_spec, parse_spec

HELD = ["k3_e1_g3", "k5_e6_g5", "skip"]
TINY: dict[str, Any] = {
    "height": 32, "width": 32, "batch_size": 2, "train_size": 8, "val_size": 4,
    "num_threads": 1, "progress": False, "candidates": HELD, "fusions": ["simple"],
    "impl": "naive", "steps": 12, "checkpoint_every": 12, "flops_unit": "budget",
    "lambda_start": 10.0, "lambda_end": 100.0, "lr_arch_start": 0.05, "lr_arch_end": 0.002,
}  # fmt: skip


def _mask(names: list[str]) -> int:
    return sum(1 << CANDIDATE_NAMES.index(n) for n in names)


@pytest.fixture(scope="module")
def lut(tmp_path_factory: pytest.TempPathFactory) -> Path:
    t = build_table(32, 32, 9, "torch", protocol=Protocol(0, 1, 2, 0.01), additivity=0)
    path = tmp_path_factory.mktemp("lut") / "lut.json"
    t.save(str(path))
    return path


def test_latency_budgeted_search(lut: Path, tmp_path: Path) -> None:
    table = LatencyTable.load(str(lut))
    lo = table.predict_ms(Arch((_mask(["skip"]),) * 16, 0))
    hi = table.predict_ms(Arch((_mask(HELD),) * 16, 0))
    budget = lo + 0.3 * (hi - lo)
    run = tmp_path / "run"
    res = run_search(build_search_config({**TINY, "budget_ms": budget,
                                          "latency_table": str(lut)}), run)  # fmt: skip
    summary = json.loads((run / "run.json").read_text())
    lat = summary["latency"]
    assert lat["unit"] == "ms" and lat["budget_ms"] == budget
    assert {"expected_ms", "thresholded_ms", "fitted_ms"} <= set(lat)
    spec = load_spec(run / "final_spec.json")
    assert spec == res.spec and spec.meta["fit"]["fitted_ms"] == lat["fitted_ms"]
    fitted = table.predict_ms(spec.to_arch())
    assert fitted == pytest.approx(lat["fitted_ms"], abs=1e-4)
    assert fitted <= budget and lat["meets_budget"]


def test_expected_latency_is_the_weighted_table_sum(lut: Path) -> None:
    table = LatencyTable.load(str(lut))
    lb = LatencyBudget(table, 1.0)
    arch = Arch((_mask(["k3_e1_g3", "skip"]),) * 16, 0)
    w = np.zeros((16, 19))
    w[:, CANDIDATE_NAMES.index("k3_e1_g3")] = w[:, CANDIDATE_NAMES.index("skip")] = 1.0
    p = np.array([1.0, 0, 0, 0])
    assert lb.expected_ms(w, p) == pytest.approx(table.predict_ms(arch), abs=1e-6)
    import torch

    wt = torch.tensor(w, requires_grad=True)
    lb.term(wt, torch.tensor(p)).backward()
    assert wt.grad is not None and float(wt.grad.abs().sum()) > 0


@pytest.mark.parametrize("over", [{"budget_ms": 1.0}, {"latency_table": "lut.json"}])
def test_latency_budget_needs_both(over: dict[str, Any]) -> None:
    cfg = build_search_config({**TINY, **over})
    with pytest.raises(ArchtoolsError, match=r"budget_ms .* and latency_table"):
        LatencyBudget.from_config(cfg)


def test_latency_table_of_another_resolution_refused(lut: Path) -> None:
    cfg = build_search_config({**TINY, "height": 64, "width": 64, "budget_ms": 1.0,
                               "latency_table": str(lut)})  # fmt: skip
    with pytest.raises(ArchtoolsError, match="32x32"):
        LatencyBudget.from_config(cfg)


def test_count_and_sample_under_a_latency_budget(lut: Path) -> None:
    from archtools.budget import count_under_budget, sample_specs_under_budget
    from archtools.flops import space_costs

    # one code path: a cost table given explicitly counts as the convention's own
    fl = space_costs(32, 32, 9)
    b = fl.min_max_flops()[0] * 3
    assert count_under_budget(None, b, 32, 32, 9, costs=fl) == count_under_budget(None, b, 32,
                                                                                  32, 9)
    table = LatencyTable.load(str(lut))
    costs = table.to_costs()
    lo, hi = costs.min_max_flops()
    budget = lo + (hi - lo) // 5
    c = count_under_budget(None, budget, 32, 32, 9, costs=costs)
    assert 0 < c.count_lower <= c.count_upper < c.space_size
    specs = sample_specs_under_budget(4, 0, 32, 32, 9, budget, costs=costs)
    for s in specs:
        assert table.predict_ns(s.to_arch()) == s.meta["ns"] <= budget == s.meta["budget_ns"]


def test_cli_count_and_sample_budget_ms(lut: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from archtools.cli.main import main

    table = LatencyTable.load(str(lut))
    lo, hi = table.to_costs().min_max_flops()
    ms = (lo + (hi - lo) / 5) / 1e6
    for argv in (["space", "count", "--budget-ms", str(ms), "--latency-table", str(lut), "-r",
                  "32x32", "--format", "json"],
                 ["sample", "--n", "2", "--budget-ms", str(ms), "--latency-table", str(lut),
                  "-r", "32x32"]):  # fmt: skip
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0
    out = capsys.readouterr().out.splitlines()
    count = json.loads("\n".join(out[:-2]))
    assert count["unit"] == "ns" and count["budget_ms"] == ms
    for line in out[-2:]:
        assert table.predict_ms(parse_spec(json.loads(line)).to_arch()) <= ms
    with pytest.raises(SystemExit) as exc:
        main(["space", "count", "--budget-ms", "1", "-r", "32x32"])
    assert exc.value.code == 2 and "--latency-table" in capsys.readouterr().err


@pytest.fixture(scope="module")
def synthetic_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2-step latency-budgeted search on a synthetic table, its budget low enough to fit."""
    root = tmp_path_factory.mktemp("latrun")
    table = LatencyTable.synthetic(32, 32, 9)
    table.save(str(root / "lut.json"))
    lo = table.predict_ms(Arch((_mask(["skip"]),) * 16, 0))
    hi = table.predict_ms(Arch((_mask(HELD),) * 16, 0))
    cfg = {**TINY, "steps": 2, "checkpoint_every": 2, "budget_ms": lo + 0.3 * (hi - lo),
           "latency_table": str(root / "lut.json")}  # fmt: skip
    with pytest.warns(ForeignTableWarning):  # a synthetic table is nobody's machine
        run_search(build_search_config(cfg), root / "run")
    return root / "run"


def test_discretize_of_a_latency_budgeted_search_is_its_final_spec(synthetic_run: Path) -> None:
    from typer.testing import CliRunner

    from archtools.analysis.final import read_selection
    from archtools.cli.main import app

    run = synthetic_run
    final = load_spec(run / "final_spec.json")
    fit = final.meta["fit"]
    assert fit["unit"] == "ms" and fit["removed"] > 0  # the latency fit changed the architecture
    sel = read_selection(run)
    assert sel is not None and sel.budget_ms == fit["budget_ms"] == final.meta["budget_ms"]
    assert sel.latency_table == fit["latency_table"] == str(run.parent / "lut.json")
    r = CliRunner().invoke(app, ["discretize", str(run), "--format", "json"])
    assert r.exit_code == 0, r.output
    got = parse_spec(json.loads(r.stdout))
    assert got.compact_id() == final.compact_id() and got.meta["fit"] == fit
    r = CliRunner().invoke(app, ["discretize", str(run)])
    assert r.exit_code == 0, r.output
    for row in ("budget ms", "expected ms", "thresholded ms", "fitted ms"):
        assert row in r.stdout
    assert f"{fit['fitted_ms']:.4f}" in r.stdout and "GFLOPs" in r.stdout


def test_discretize_a_trace_step_of_a_latency_budgeted_search(synthetic_run: Path) -> None:
    # a trace step is fitted to the search's latency budget too, not to a GFLOPs default
    from typer.testing import CliRunner

    from archtools.cli.main import app

    budget = load_spec(synthetic_run / "final_spec.json").meta["budget_ms"]
    r = CliRunner().invoke(app, ["discretize", str(synthetic_run), "--step", "1", "-f", "json"])
    assert r.exit_code == 0, r.output
    got = parse_spec(json.loads(r.stdout))
    fit = got.meta["fit"]
    assert fit["unit"] == "ms" and fit["budget_ms"] == budget == got.meta["budget_ms"]
    table = LatencyTable.load(fit["latency_table"])
    assert table.predict_ms(got.to_arch()) == pytest.approx(fit["fitted_ms"], abs=1e-3)
    assert fit["meets_budget"] == (fit["fitted_ms"] <= budget)


@pytest.mark.parametrize("damage", ["missing", "garbage"])
def test_discretize_names_an_unreadable_latency_table(
    synthetic_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], damage: str
) -> None:
    import shutil

    from archtools.analysis.final import FINAL_SELECTION_NAME
    from archtools.cli.main import main

    run = tmp_path / "run"
    shutil.copytree(synthetic_run, run, ignore=shutil.ignore_patterns("checkpoints"))
    lut = tmp_path / "gone.json"
    if damage == "garbage":
        lut.write_text("{not json")
    d = json.loads((run / FINAL_SELECTION_NAME).read_text())
    d["latency_table"] = str(lut)
    (run / FINAL_SELECTION_NAME).write_text(json.dumps(d))
    with pytest.raises(SystemExit) as exc:
        main(["discretize", str(run)])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and str(lut) in err and "latency table" in err
    assert len(err.strip().splitlines()) == 1, err  # one line, no traceback


def test_a_final_selection_without_latency_keys_still_loads(synthetic_run: Path) -> None:
    from archtools.analysis.final import FINAL_SELECTION_NAME, SelectionInputs

    d = json.loads((synthetic_run / FINAL_SELECTION_NAME).read_text())
    old = {k: v for k, v in d.items() if k not in ("budget_ms", "latency_table")}
    sel = SelectionInputs.from_dict(old)
    assert sel.budget_ms is None and sel.latency_table is None
    with pytest.raises(ArchtoolsError, match="latency_table"):
        SelectionInputs.from_dict({**old, "budget_ms": 1.0})
