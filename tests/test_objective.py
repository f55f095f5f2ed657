"""The FLOPs term's unit and lambda defaults, and the budget-fitted discretisation of a supernet."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from archtools.flops import GFLOP, arch_cost, space_costs
from archtools.nn.supernet import Supernet
from archtools.search.config import build_search_config
from archtools.search.discretize import run_fields, supernet_discretization
from archtools.search.objective import flops_penalty, hinge_scale
from archtools.search.schedules import DEFAULT_LAMBDA, DEFAULT_LR_ARCH


def test_lambda_defaults_follow_the_unit() -> None:
    cfg = build_search_config({}).resolved()
    assert cfg.flops_unit == "budget" and cfg.fit == "budget"
    assert (cfg.lambda_start, cfg.lambda_end) == DEFAULT_LAMBDA["budget"]
    paper = build_search_config({"flops_unit": "gflops"}).resolved()
    assert (paper.lambda_start, paper.lambda_end) == DEFAULT_LAMBDA["gflops"]
    given = build_search_config({"flops_unit": "gflops"}, {"lambda_end": 3.0}).resolved()
    assert (given.lambda_start, given.lambda_end) == (DEFAULT_LAMBDA["gflops"][0], 3.0)


def test_architecture_lr_defaults_follow_the_unit() -> None:
    """The paper's unit keeps SPEC section 9's 1e-2 -> 1e-4; the budget unit a larger rate."""
    cfg = build_search_config({}).resolved()
    assert (cfg.lr_arch_start, cfg.lr_arch_end) == DEFAULT_LR_ARCH["budget"]
    paper = build_search_config({"flops_unit": "gflops"}).resolved()
    assert (paper.lr_arch_start, paper.lr_arch_end) == (1e-2, 1e-4)
    given = build_search_config({"flops_unit": "gflops"}, {"lr_arch_start": 0.3}).resolved()
    assert (given.lr_arch_start, given.lr_arch_end) == (0.3, 1e-4)


@pytest.mark.parametrize("size", [64, 128, 512])
def test_the_relative_hinge_has_one_strength_at_every_resolution(size: int) -> None:
    """At the same share of the supernet, F_li / budget is (nearly) resolution-free; the
    paper's F_li / 1 GFLOPs grows with the input area."""
    ref, costs = space_costs(64, 64, 9), space_costs(size, size, 9)
    share = 0.4
    rel_ref = hinge_scale(ref, share * ref.supernet_flops / GFLOP, "budget")
    rel = hinge_scale(costs, share * costs.supernet_flops / GFLOP, "budget")
    assert rel["median"] == pytest.approx(rel_ref["median"], rel=0.05)
    abs_ratio = hinge_scale(costs, 1.0, "gflops")["median"] / hinge_scale(ref, 1.0, "gflops")[
        "median"
    ]
    assert abs_ratio == pytest.approx((size / 64) ** 2, rel=0.15)


def test_penalty_units() -> None:
    f = torch.tensor(0.06, dtype=torch.float64)
    assert float(flops_penalty(f, 0.05, 10.0, "budget")) == pytest.approx(10 * 0.01 / 0.05)
    assert float(flops_penalty(f, 0.05, 10.0, "gflops")) == pytest.approx(10 * 0.01)
    assert float(flops_penalty(f, 0.07, 10.0, "budget")) == 0.0


@pytest.mark.parametrize("gate", ["polarized", "softmax", "sigmoid"])
def test_a_supernet_is_discretised_within_its_budget(gate: str) -> None:
    """All gates open: the thresholded architecture is the supernet; the fit meets the budget."""
    torch.manual_seed(0)
    held = ["k3_e1_g3", "k3_e3_g5", "k5_e6_g3", "skip"]
    sn = Supernet(9, held, gate=gate)
    with torch.no_grad():
        sn.alpha.normal_(1.0, 0.3)
    cfg = build_search_config({"gate": gate, "resolution": "32x32", "candidates": held})
    cfg = cfg.resolved()
    budget = float(cfg.budget_gflops)  # 40 % of this (restricted) supernet
    d = supernet_discretization(sn, height=32, width=32, budget_gflops=budget, meta={})
    exact = arch_cost(d.spec.to_arch(), 32, 32, 9).total_flops
    assert exact <= int(np.floor(budget * GFLOP))
    info = d.as_dict()
    assert info["fitted_gflops"] == pytest.approx(exact / GFLOP, abs=1e-6)
    assert info["meets_budget"] and info["fit"] == "budget"
    if gate != "softmax":  # threshold gates all open: over budget until the fit removes some
        assert info["thresholded_gap"] > 0 and info["removed"] > 0
    assert d.spec.meta["fit"]["thresholded_gflops"] == info["thresholded_gflops"]
    none = supernet_discretization(sn, height=32, width=32, budget_gflops=budget, fit="none")
    assert none.as_dict()["removed"] == 0
    fields = run_fields(d.spec, cfg)
    assert fields["objective"]["flops_unit"] == "budget"
    assert fields["discretization"]["fitted_gflops"] == info["fitted_gflops"]
