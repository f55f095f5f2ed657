"""Fitting a discrete architecture to a budget (archtools.budget.fit), checked exactly."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from archtools.budget.fit import exact_flops, fit_to_budget, min_flops
from archtools.errors import ArchtoolsError
from archtools.flops import arch_cost, space_costs
from archtools.space.arch import Arch
from archtools.space.candidates import CANDIDATE_NAMES, NUM_CANDIDATES, NUM_FUSIONS
from archtools.space.macro import NUM_LAYERS
from archtools.space.searchspace import SearchSpace
from archtools.space.selection import fusion_choice, mask_ints, select

RESOLUTIONS = [(32, 32), (64, 64), (64, 96)]


def _held(space: SearchSpace) -> tuple[np.ndarray, np.ndarray]:
    held = np.array([[m >> j & 1 for j in range(NUM_CANDIDATES)] for m in space.allowed], bool)
    fh = np.array([k in space.fusions for k in range(NUM_FUSIONS)], bool)
    return held, fh


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    res=st.sampled_from(RESOLUTIONS),
    share=st.floats(0.0, 1.0),
    restricted=st.booleans(),
    mode=st.sampled_from(["budget", "fill"]),
)
def test_fitted_flops_never_exceed_a_reachable_budget(
    seed: int, res: tuple[int, int], share: float, restricted: bool, mode: str
) -> None:
    """Random weights, a budget between the space's minimum and its maximum: the fit fits."""
    rng = np.random.default_rng(seed)
    costs = space_costs(*res, 9)
    space = (
        SearchSpace.restricted(["k3_e1_g3", "k3_e3_g5", "k5_e6_g3", "skip"], ["simple", "se"])
        if restricted
        else SearchSpace.restricted(None, None)
    )
    held, fh = _held(space)
    w = rng.random((NUM_LAYERS, NUM_CANDIDATES)) ** rng.uniform(0.2, 3.0)
    p = rng.dirichlet(np.ones(NUM_FUSIONS))
    arch = Arch(
        tuple(mask_ints(select(w, 0.5, "threshold", held))),
        int(fusion_choice(p, fh)),
    )
    lo = min_flops(costs, held, fh)
    hi = exact_flops(costs, arch)
    budget = int(lo + share * max(0, hi - lo))
    fit = fit_to_budget(arch, w, p, budget, costs, held=held, fusion_held=fh, mode=mode)
    exact = arch_cost(fit.arch, *res, 9).total_flops
    assert exact == fit.flops <= budget
    assert all(m > 0 for m in fit.arch.masks)
    assert all(m & ~a == 0 for m, a in zip(fit.arch.masks, space.allowed, strict=True))
    assert fit.arch.fusion in space.fusions
    if hi <= budget and mode == "budget":
        assert fit.arch == arch and not fit.moves


def test_removal_follows_the_weights() -> None:
    """Over budget by one candidate's worth: the lowest-weight candidate goes, nothing else."""
    costs = space_costs(64, 64, 9)
    w = np.full((NUM_LAYERS, NUM_CANDIDATES), 0.9)
    w[5, 7] = 0.55
    masks = [(1 << 0) | (1 << 7)] * NUM_LAYERS
    arch = Arch(tuple(masks), 0)
    budget = exact_flops(costs, arch) - 1
    fit = fit_to_budget(arch, w, np.array([1.0, 0, 0, 0]), budget, costs)
    moves = [(m.kind, m.layer, m.candidate) for m in fit.moves]
    assert moves == [("remove", 5, CANDIDATE_NAMES[7])]
    assert fit.arch.masks[5] == 1 and fit.arch.masks[4] == masks[4]


def test_fusion_and_swap_reach_the_minimum() -> None:
    """A budget equal to the space's minimum forces the cheapest fusion and candidates."""
    costs = space_costs(64, 64, 9)
    w = np.full((NUM_LAYERS, NUM_CANDIDATES), 0.9)
    w[np.arange(NUM_LAYERS), costs.candidate_flops.argmin(axis=1)] = 0.6  # removed first
    arch = Arch(((1 << NUM_CANDIDATES) - 1,) * NUM_LAYERS, int(np.argmax(costs.fusion_flops)))
    lo = min_flops(costs)
    fit = fit_to_budget(arch, w, np.array([0.1, 0.2, 0.3, 0.4]), lo, costs)
    assert fit.flops == lo and fit.fits
    assert fit.count("fusion") == 1 and fit.count("swap") > 0
    d = fit.as_dict()
    assert d["meets_budget"] and d["fitted_gap"] <= 0 < d["thresholded_gap"]


def test_fill_adds_back_and_none_keeps() -> None:
    """``fill`` adds the highest-weight unselected candidate that fits; ``none`` changes nothing."""
    costs = space_costs(64, 64, 9)
    w = np.full((NUM_LAYERS, NUM_CANDIDATES), 0.1)
    w[:, 0] = 0.9
    w[2, 3] = 0.4
    arch = Arch((1,) * NUM_LAYERS, 0)
    budget = exact_flops(costs, arch) + int(costs.candidate_flops[2, 3])
    p = np.array([1.0, 0, 0, 0])
    fill = fit_to_budget(arch, w, p, budget, costs, mode="fill")
    first = fill.moves[0]
    assert (first.kind, first.layer, first.candidate) == ("add", 2, CANDIDATE_NAMES[3])
    assert fill.arch.masks[2] & (1 << 3) and fill.flops <= budget
    none = fit_to_budget(arch, w, p, exact_flops(costs, arch) - 1, costs, mode="none")
    assert none.arch == arch and not none.fits


def test_bad_mode_is_refused() -> None:
    costs = space_costs(32, 32, 9)
    arch = Arch((1,) * NUM_LAYERS, 0)
    with pytest.raises(ArchtoolsError, match="fit mode"):
        fit_to_budget(arch, np.ones((16, 19)), np.ones(4), 1, costs, mode="tight")
