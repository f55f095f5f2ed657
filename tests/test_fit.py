"""Fitting a discrete architecture to a budget (archtools.budget.fit), checked exactly."""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from archtools.budget.fit import BudgetFit, exact_flops, fit_to_budget, min_flops
from archtools.errors import ArchtoolsError
from archtools.flops import SpaceCosts, arch_cost, space_costs
from archtools.space.arch import Arch
from archtools.space.candidates import CANDIDATE_NAMES, FUSION_NAMES, NUM_CANDIDATES, NUM_FUSIONS
from archtools.space.macro import NUM_LAYERS
from archtools.space.searchspace import SearchSpace
from archtools.space.selection import fusion_choice, mask_ints, select

RESOLUTIONS = [(32, 32), (64, 64), (64, 96)]
DEMO = ["k3_e1_g3", "k3_e3_g5", "k5_e6_g3", "skip"]  # the demo's restricted space
SKIP = CANDIDATE_NAMES.index("skip")


def _held(space: SearchSpace) -> tuple[np.ndarray, np.ndarray]:
    held = np.array([[m >> j & 1 for j in range(NUM_CANDIDATES)] for m in space.allowed], bool)
    fh = np.array([k in space.fusions for k in range(NUM_FUSIONS)], bool)
    return held, fh


def _space(kind: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Held masks: the full space, the demo's 4 candidates, or a random non-empty mask per layer."""
    if kind == "full":
        return _held(SearchSpace.restricted(None, None))
    if kind == "demo":
        return _held(SearchSpace.restricted(DEMO, ["simple", "se"]))
    held = rng.random((NUM_LAYERS, NUM_CANDIDATES)) < rng.uniform(0.05, 0.6)
    held[np.arange(NUM_LAYERS), rng.integers(0, NUM_CANDIDATES, NUM_LAYERS)] = True
    fh = rng.random(NUM_FUSIONS) < 0.5
    fh[rng.integers(0, NUM_FUSIONS)] = True
    return held, fh


def _add_cost(costs: SpaceCosts, fit: BudgetFit, i: int, j: int) -> int:
    """What adding candidate j to layer i of the fitted architecture costs (whole-arch FLOPs)."""
    masks = list(fit.arch.masks)
    masks[i] |= 1 << j
    return int(exact_flops(costs, Arch(tuple(masks), fit.arch.fusion)) - fit.flops)


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    res=st.sampled_from(RESOLUTIONS),
    share=st.floats(0.0, 1.0),
    kind=st.sampled_from(["full", "demo", "random"]),
    sparse=st.booleans(),
    mode=st.sampled_from(["budget", "fill"]),
)
def test_fit_meets_the_budget_and_ends_within_5_percent(
    seed: int, res: tuple[int, int], share: float, kind: str, sparse: bool, mode: str
) -> None:
    """Random weights and a budget between the space's minimum and the thresholded FLOPs.

    The fit meets the budget exactly, removes nothing that saves nothing, and leaves no held
    candidate of its add-back pool that would still fit; so it ends within 5 % under the budget
    whenever the space holds a left-out candidate costing at most 5 % of it.
    """
    rng = np.random.default_rng(seed)
    costs = space_costs(*res, 9)
    held, fh = _space(kind, rng)
    if sparse:  # a trained search: few gates open per layer, the rest low
        w = rng.random((NUM_LAYERS, NUM_CANDIDATES)) * 0.4
        for i in range(NUM_LAYERS):
            open_ = rng.choice(NUM_CANDIDATES, rng.integers(1, 4), replace=False)
            w[i, open_] = rng.uniform(0.5, 1, len(open_))
    else:
        w = rng.random((NUM_LAYERS, NUM_CANDIDATES)) ** rng.uniform(0.2, 3.0)
    p = rng.dirichlet(np.ones(NUM_FUSIONS))
    arch = Arch(tuple(mask_ints(select(w, 0.5, "threshold", held))), int(fusion_choice(p, fh)))
    lo = min_flops(costs, held, fh)
    hi = exact_flops(costs, arch)
    budget = int(lo + share * max(0, hi - lo))
    fit = fit_to_budget(arch, w, p, budget, costs, held=held, fusion_held=fh, mode=mode)

    assert arch_cost(fit.arch, *res, 9).total_flops == fit.flops <= budget
    assert fit.min_flops == lo
    assert all(m > 0 for m in fit.arch.masks)
    assert all(held[i, j] for i, m in enumerate(fit.arch.masks) for j in range(19) if m >> j & 1)
    assert fh[fit.arch.fusion]
    if hi <= budget and mode == "budget":
        assert fit.arch == arch and not fit.moves
        return
    before = fit.thresholded_flops
    for m in fit.moves:  # every removal saves FLOPs; a skip that costs nothing stays
        if m.kind == "remove":
            assert m.flops < before
        before = m.flops
    taken = {
        (i, j)
        for i, m in enumerate(arch.masks)
        for j in range(NUM_CANDIDATES)
        if m >> j & 1 and not fit.arch.masks[i] >> j & 1
    }
    left_out = [
        _add_cost(costs, fit, i, j)
        for i in range(NUM_LAYERS)
        for j in range(NUM_CANDIDATES)
        if held[i, j]
        and not fit.arch.masks[i] >> j & 1
        and ((i, j) in taken or w[i, j] > 0)
    ]
    spare = budget - fit.flops
    assert all(c > spare for c in left_out if c > 0), "a left-out candidate still fits"
    cheapest = min((c for c in left_out if c > 0), default=None)
    if cheapest is not None and cheapest <= 0.05 * budget:
        assert fit.flops >= 0.95 * budget
    event(f"{kind}: within 5 %: {fit.flops >= 0.95 * budget}")


def test_zero_cost_skips_stay_and_the_budget_is_used() -> None:
    """The committed run's case: cheap-weight free skips everywhere, one dear candidate over.

    Removal by increasing weight took every skip first (saving nothing) and then the dear
    candidate, ending far under; removal by weight per FLOP needed takes neither skip and ends
    within 5 % under the budget.
    """
    costs = space_costs(64, 64, 9)
    free = [i for i in range(NUM_LAYERS) if costs.candidate_flops[i, SKIP] == 0]
    assert free, "fvcore counts some skips as free"
    w = np.zeros((NUM_LAYERS, NUM_CANDIDATES))
    w[:, 0] = 0.9
    w[free, SKIP] = 0.5
    w[0, 17] = 0.6
    masks = [1 | (1 << SKIP if i in free else 0) for i in range(NUM_LAYERS)]
    masks[0] |= 1 << 17
    w[w == 0] = 0.2  # the unselected gates, open enough to be added back
    arch = Arch(tuple(masks), 0)
    budget = int(0.9 * exact_flops(costs, arch))
    fit = fit_to_budget(arch, w, np.array([1.0, 0, 0, 0]), budget, costs)
    assert fit.fits and fit.flops >= 0.95 * budget
    assert all(fit.arch.masks[i] >> SKIP & 1 for i in free)
    assert not any(m.kind == "remove" and m.candidate == "skip" for m in fit.moves)


def test_removal_by_weight_per_flop_needed() -> None:
    """A light cheap candidate and a heavier dear one, the budget needing four times what the
    cheap one saves: the dear one goes alone (less weight per FLOP needed; by increasing weight
    both went); when one removal suffices, the lightest that suffices goes."""
    costs = space_costs(64, 64, 9)
    w = np.zeros((NUM_LAYERS, NUM_CANDIDATES))
    w[:, 0] = 0.9
    w[1, 6], w[0, 17] = 0.6, 0.7
    masks = [1] * NUM_LAYERS
    masks[1] |= 1 << 6
    masks[0] |= 1 << 17
    arch = Arch(tuple(masks), 0)
    cf = costs.candidate_flops
    assert 4 * cf[1, 6] < cf[0, 17]
    over = 4 * int(cf[1, 6])
    fit = fit_to_budget(arch, w, np.array([1.0, 0, 0, 0]), exact_flops(costs, arch) - over, costs)
    assert [(m.kind, m.layer, m.candidate) for m in fit.moves] == [("remove", 0, "k7_e6_g5")]
    assert fit.arch.masks[1] == masks[1]
    one = fit_to_budget(arch, w, np.array([1.0, 0, 0, 0]), exact_flops(costs, arch) - 1, costs)
    assert [(m.kind, m.layer, m.candidate) for m in one.moves] == [("remove", 1, "k5_e1_g3")]
    assert one.arch.masks[0] == masks[0]


def test_fusion_and_swap_reach_the_minimum() -> None:
    """A budget equal to the space's minimum forces the cheapest fusion and candidates."""
    costs = space_costs(64, 64, 9)
    w = np.full((NUM_LAYERS, NUM_CANDIDATES), 0.9)
    w[np.arange(NUM_LAYERS), costs.candidate_flops.argmin(axis=1)] = 0.6
    arch = Arch(((1 << NUM_CANDIDATES) - 1,) * NUM_LAYERS, int(np.argmax(costs.fusion_flops)))
    lo = min_flops(costs)
    fit = fit_to_budget(arch, w, np.array([0.1, 0.2, 0.3, 0.4]), lo, costs)
    assert fit.flops == lo and fit.fits
    assert fit.count("fusion") == 1 and fit.count("swap") > 0
    d = fit.as_dict()
    assert d["meets_budget"] and d["fitted_gap"] <= 0 < d["thresholded_gap"]


def test_add_back_restores_the_fusion_after_swaps() -> None:
    """The fusion made cheap before the swaps freed room is made the most probable again."""
    costs = space_costs(64, 64, 9)
    ff = costs.fusion_flops
    dear = int(np.argmax(ff))
    w = np.zeros((NUM_LAYERS, NUM_CANDIDATES))
    w[:, 17] = 0.9
    w[0, 17] = 0.5  # layer 0 is swapped first
    p = np.full(NUM_FUSIONS, 0.1)
    p[dear] = 0.7
    arch = Arch((1 << 17,) * NUM_LAYERS, dear)
    cheap = int(np.argmin(ff))
    budget = exact_flops(costs, arch) - int(ff[dear]) + int(ff[cheap]) - 1  # the fusion alone: no
    fit = fit_to_budget(arch, w, p, budget, costs)
    kinds = [(m.kind, m.layer, m.candidate) for m in fit.moves]
    assert kinds[0] == ("fusion", None, FUSION_NAMES[cheap])
    assert kinds[1][:2] == ("swap", 0)
    assert kinds[2] == ("fusion", None, FUSION_NAMES[dear])
    assert fit.arch.fusion == dear and fit.fits


def test_fill_adds_by_weight_per_flop_and_none_keeps() -> None:
    """``fill`` adds to an architecture that fits, highest weight per FLOP first (free ones
    included); ``budget`` leaves it alone; ``none`` changes nothing."""
    costs = space_costs(64, 64, 9)
    cf = costs.candidate_flops
    w = np.zeros((NUM_LAYERS, NUM_CANDIDATES))
    w[:, 0] = 0.9
    w[2, 3] = 0.4
    w[2, 1] = 0.1
    w[3, SKIP] = 0.05  # free under fvcore
    arch = Arch((1,) * NUM_LAYERS, 0)
    budget = exact_flops(costs, arch) + int(cf[2, 3])
    p = np.array([1.0, 0, 0, 0])
    fill = fit_to_budget(arch, w, p, budget, costs, mode="fill")
    order = [(m.layer, CANDIDATE_NAMES.index(m.candidate)) for m in fill.moves]
    assert all(m.kind == "add" for m in fill.moves)
    ratio = [np.inf if cf[ij] == 0 else w[ij] / cf[ij] for ij in order]
    assert order[0] == (3, SKIP) and ratio == sorted(ratio, reverse=True)
    assert (2, 3) in order and fill.flops == budget
    keep = fit_to_budget(arch, w, p, budget, costs, mode="budget")
    assert keep.arch == arch and not keep.moves
    none = fit_to_budget(arch, w, p, exact_flops(costs, arch) - 1, costs, mode="none")
    assert none.arch == arch and not none.fits


def test_any_table_of_the_same_shape() -> None:
    """A table in other units (floats, its own addition cost) is fitted by the same rules."""
    costs = space_costs(64, 64, 9)
    rng = np.random.default_rng(3)
    w = rng.random((NUM_LAYERS, NUM_CANDIDATES))
    p = rng.dirichlet(np.ones(NUM_FUSIONS))
    arch = Arch(tuple(mask_ints(select(w, 0.5))), int(np.argmax(p)))
    budget = int(0.5 * exact_flops(costs, arch))
    ref = fit_to_budget(arch, w, p, budget, costs)
    scale = 1e-6  # "milliseconds": every cost and the budget scaled alike
    ms = types.SimpleNamespace(
        candidate_flops=costs.candidate_flops * scale,
        fusion_flops=costs.fusion_flops * scale,
        stem_flops=costs.stem_flops * scale,
        head_flops=costs.head_flops * scale,
        add_flops=np.zeros(NUM_LAYERS),
    )
    fit = fit_to_budget(arch, w, p, budget * scale, ms)  # type: ignore[arg-type]
    assert fit.arch == ref.arch and fit.flops == pytest.approx(ref.flops * scale)
    add = np.arange(1, NUM_LAYERS + 1) * 1000
    dear = dataclasses.replace(costs)
    object.__setattr__(dear, "add_flops", add)
    n = np.array([bin(m).count("1") for m in arch.masks])
    sel = select(w, 0.5)
    direct = (
        costs.fixed_flops
        + costs.fusion_flops[arch.fusion]
        + (costs.candidate_flops * sel).sum()
        + ((n - 1) * add).sum()
    )
    assert exact_flops(dear, arch) == direct


def test_bad_mode_is_refused() -> None:
    costs = space_costs(32, 32, 9)
    arch = Arch((1,) * NUM_LAYERS, 0)
    with pytest.raises(ArchtoolsError, match="fit mode"):
        fit_to_budget(arch, np.ones((16, 19)), np.ones(4), 1, costs, mode="tight")


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), share=st.floats(0.05, 0.95))
def test_argmax_architectures_keep_one_candidate_per_layer(seed: int, share: float) -> None:
    """The softmax (DARTS) rule keeps one candidate per layer: the fit swaps back, never adds."""
    rng = np.random.default_rng(seed)
    costs = space_costs(64, 64, 9)
    held = SearchSpace.restricted(["k3_e1_g3", "k3_e3_g5", "k5_e6_g3", "skip"]).allowed
    hmask = np.array([[m >> j & 1 for j in range(NUM_CANDIDATES)] for m in held], bool)
    w = np.where(hmask, rng.dirichlet(np.ones(NUM_CANDIDATES), NUM_LAYERS), 0.0)
    p = rng.dirichlet(np.ones(NUM_FUSIONS))
    arch = Arch(tuple(mask_ints(select(w, 0.5, "argmax", hmask))), int(np.argmax(p)))
    lo, hi = min_flops(costs, hmask), exact_flops(costs, arch)
    budget = int(lo + share * max(0, hi - lo))
    fit = fit_to_budget(arch, w, p, budget, costs, held=hmask, keep_one=True)
    assert fit.fits and fit.flops <= budget
    assert fit.flops == arch_cost(fit.arch, 64, 64, 9).total_flops
    assert all(bin(m).count("1") == 1 for m in fit.arch.masks)
    assert not any(mv.kind == "add" for mv in fit.moves)
    # maximal: no layer left on a swapped-in candidate could take its own one back
    for i, (was, now) in enumerate(zip(arch.masks, fit.arch.masks, strict=True)):
        if was != now:
            back = list(fit.arch.masks)
            back[i] = was
            assert exact_flops(costs, Arch(tuple(back), fit.arch.fusion)) > budget
