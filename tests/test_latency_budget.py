"""A latency-budgeted search at 32x32: the hinge on the table's expected latency, the fit against
the table, expected / thresholded / fitted ms in run.json and the final spec; config errors."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from archtools.deploy.latency import Protocol
from archtools.deploy.table import build_table
from archtools.errors import ArchtoolsError
from archtools.flops.latency_table import LatencyTable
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
