"""The search's memory plan: refused before the first step, recorded, recomputation exact."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import torch

from archtools.errors import ArchtoolsError
from archtools.nn.network import Network
from archtools.search.config import build_search_config
from archtools.search.trainer import run_search

TINY = {"resolution": "32x32", "batch_size": 2, "steps": 2, "impl": "naive", "progress": False,
        "candidates": ["k3_e1_g3", "k5_e3_g5", "skip"], "fusions": ["simple"]}  # fmt: skip


def test_a_batch_that_cannot_fit_is_refused_before_the_first_step(tmp_path: Path) -> None:
    cfg = build_search_config({**TINY, "memory_limit_gb": 0.001})
    with pytest.raises(ArchtoolsError, match=r"needs about .* GiB even recomputing every layer"):
        run_search(cfg, tmp_path / "r")
    assert not (tmp_path / "r" / "gates.csv").exists() or (
        (tmp_path / "r" / "gates.csv").read_text().count("\n") <= 1
    )


def test_the_plan_is_in_run_json_and_recomputes_what_it_says(tmp_path: Path) -> None:
    # a limit just above the plan that recomputes layer 0 only: find it from the model
    from archtools.search.memory import plan_for_run

    cfg = build_search_config({**TINY, "memory_limit_gb": 64.0}).resolved()
    free = plan_for_run(cfg, torch.device("cpu"), "off", "naive")
    assert free is not None and free["recompute"] == []
    limit = (free["planned_total_bytes"] - 1) / free["usable"] / 2**30
    res = run_search(build_search_config({**TINY, "memory_limit_gb": limit}), tmp_path / "r")
    plan = json.loads((tmp_path / "r" / "run.json").read_text())["memory_plan"]
    assert plan["modelled"] and plan["fits"] and plan["recompute"]
    assert plan == res.summary["memory_plan"]


def test_recomputed_layers_give_the_same_gradients_and_statistics() -> None:
    torch.manual_seed(0)
    a = Network(None, 9, layer_names=[["k3_e1_g3", "k5_e3_g5", "skip"]] * 16).double()
    b = copy.deepcopy(a)
    b.recompute = {0, 1, 5}
    x = torch.randn(2, 3, 64, 64, dtype=torch.float64)
    for net in (a, b):
        net.train()
        net(x).square().sum().backward()
    for (name, p), q in zip(a.named_parameters(), b.parameters(), strict=True):
        assert p.grad is not None and q.grad is not None
        assert torch.equal(p.grad, q.grad), name
    for (name, u), v in zip(a.named_buffers(), b.buffers(), strict=True):
        assert torch.equal(u, v), name  # running statistics updated once, not twice
