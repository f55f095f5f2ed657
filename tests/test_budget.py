"""FLOPs budgets: exact subset sums, guaranteed count brackets, uniform sampling, distribution.

Small restricted spaces are enumerated outright (every architecture, FLOPs from the cost table
with plain Python sums); on the full space the certified convolutions are checked against an
exact Python-integer convolution, and the counts against Monte Carlo estimates.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from scipy.stats import chisquare

from archtools.budget import (
    BudgetSampler,
    budget_binding,
    budget_report_section,
    count_under_budget,
    flops_distribution,
    sample_specs_under_budget,
    sample_under_budget,
)
from archtools.budget._certified import direct_chain, tilted_fft_chain
from archtools.budget.sums import space_sums, subset_masks, subset_sums
from archtools.errors import ArchtoolsError
from archtools.flops import arch_cost, space_costs
from archtools.space import CANDIDATE_NAMES, Arch, SearchSpace

H = W = 64  # tiny input: the cost table is cheap; FLOPs still span two decades


def _small_space() -> SearchSpace:
    """3 * 3 * 7 * 3 * 3 layer choices x 2 fusions = 1134 architectures (enumerable)."""
    n = CANDIDATE_NAMES
    allowed = [[n[0]] for _ in range(16)]
    allowed[0] = [n[0], n[5]]  # 3 subsets
    allowed[3] = [n[2], n[18]]
    allowed[7] = [n[4], n[9], n[13]]  # 7 subsets
    allowed[12] = [n[1], n[11]]
    allowed[15] = [n[6], n[16]]
    return SearchSpace.restricted(allowed=allowed, fusions=["simple", "dilated"])


SMALL = _small_space()


def _flops(arch: Arch, h: int = H, w: int = W) -> int:
    """Total FLOPs straight from the cost table (independent of the subset-sum code)."""
    sc = space_costs(h, w)
    total = sc.fixed_flops + int(sc.fusion_flops[arch.fusion])
    for layer, mask in enumerate(arch.masks):
        total += sum(int(sc.candidate_flops[layer, j]) for j in range(19) if mask >> j & 1)
    return total


def _table_flops(masks: np.ndarray, fusions: np.ndarray, h: int = H, w: int = W) -> np.ndarray:
    """Vectorised total FLOPs of many architectures from the cost table."""
    sc = space_costs(h, w)
    bits = (masks[:, :, None] >> np.arange(19)) & 1
    return sc.fixed_flops + sc.fusion_flops[fusions] + (bits * sc.candidate_flops[None]).sum((1, 2))


@pytest.fixture(scope="module")
def small_flops() -> np.ndarray:
    return np.array([_flops(SMALL.unrank(r)) for r in range(SMALL.size())])


def test_subset_sums_and_masks_by_doubling() -> None:
    vals = [3, 50, 700, 9000]
    expect = [sum(v for j, v in enumerate(vals) if c >> j & 1) for c in range(16)]
    assert subset_sums(vals).tolist() == expect
    allowed = 0b1010010
    got = subset_masks(allowed).tolist()
    bits = [1 << j for j in range(19) if allowed >> j & 1]
    assert got == [sum(b for j, b in enumerate(bits) if c >> j & 1) for c in range(8)]


def test_exact_moments_match_enumeration(small_flops: np.ndarray) -> None:
    ss = space_sums(SMALL, H, W)
    assert ss.mean_flops() == Fraction(sum(int(f) for f in small_flops), len(small_flops))
    assert math.isclose(
        float(ss.var_flops()), float(np.var(small_flops.astype(float))), rel_tol=1e-9
    )
    assert ss.total_range() == (int(small_flops.min()), int(small_flops.max()))


@pytest.mark.parametrize("q", [0.0, 0.02, 0.3, 0.5, 0.9, 1.0])
@pytest.mark.parametrize("method", ["exact", "direct", "fft"])
def test_bracket_contains_bruteforce(small_flops: np.ndarray, q: float, method: str) -> None:
    budget = int(np.quantile(small_flops, q))
    low = int(np.quantile(small_flops, q / 3))
    truth = int((small_flops <= budget).sum())
    truth_range = int(((small_flops >= low) & (small_flops <= budget)).sum())
    c = count_under_budget(SMALL, budget, H, W, method=method, rel_width=0.02)
    assert c.count_lower <= truth <= c.count_upper
    assert c.space_size == SMALL.size() == len(small_flops)
    r = count_under_budget(SMALL, budget, H, W, min_flops=low, method=method, rel_width=0.02)
    assert r.count_lower <= truth_range <= r.count_upper
    if method == "exact":
        assert c.exact and r.exact
    elif c.method != "trivial":
        assert c.relative_width <= 0.02 and c.method == method


@pytest.mark.parametrize("window", [(0.8, 1.0), (0.6, 0.95), (0.9, 0.99)])
@pytest.mark.parametrize("method", ["direct", "fft"])
def test_upper_tail_windows_contain_bruteforce(
    small_flops: np.ndarray, window: tuple[float, float], method: str
) -> None:
    low, budget = (int(np.quantile(small_flops, q)) for q in window)
    truth = int(((small_flops >= low) & (small_flops <= budget)).sum())
    c = count_under_budget(SMALL, budget, H, W, min_flops=low, method=method, rel_width=0.02)
    assert c.count_lower <= truth <= c.count_upper and c.relative_width <= 0.02


def test_full_space_upper_tail_agrees_with_the_sampler() -> None:
    lo, hi = space_sums(None, H, W).total_range()
    low = int(lo + 0.8 * (hi - lo))  # far above the mean: counted on reflected sums
    c = count_under_budget(None, hi, H, W, min_flops=low)
    assert 0 < c.fraction < 1e-6 and c.relative_width <= 1e-3
    s = BudgetSampler(None, hi, H, W, min_flops=low)
    out = s.sample(20_000, rng=5)
    assert s.theta < 0 and (out.flops >= low).all()
    assert (_table_flops(out.masks, out.fusions) == out.flops).all()
    est, se = s.count_estimate()
    assert c.count_lower - 5 * se <= est <= c.count_upper + 5 * se


def test_trivial_windows() -> None:
    lo, hi = space_sums(None, H, W).total_range()
    full = SearchSpace.full().size()
    assert count_under_budget(None, lo - 1, H, W).count_upper == 0
    c = count_under_budget(None, hi, H, W)
    assert c.count_lower == c.count_upper == full and c.method == "trivial"
    one = count_under_budget(None, lo, H, W)  # only the cheapest subset everywhere, cheapest fusion
    assert one.count_lower <= 1 <= one.count_upper
    assert count_under_budget(None, hi, H, W, min_flops=hi + 1).count_upper == 0


@pytest.mark.parametrize("theta", [0.0, 0.02, -0.01, 0.5])
def test_certified_chains_contain_exact_integer_convolution(theta: float) -> None:
    # full space, coarse bins: the exact per-bin counts by Python-int convolution
    ss = space_sums(None, H, W)
    width = ss.layers_range()[1] // 300
    hists, _ = ss.histograms(width)
    exact = np.array([1], dtype=object)
    for h in hists:
        exact = np.convolve(exact, h.astype(np.int64).astype(object))
    cap = len(exact) // 3
    products = [tilted_fft_chain(hists, theta, cap), direct_chain(hists, cap)]
    for lo, hi in [(0, cap), (cap // 2, cap), (cap - 5, cap), (cap // 3, cap // 3 + 40), (0, 10)]:
        truth = sum(exact[lo : hi + 1].tolist())
        for p in products:
            low, up = p.window(lo, hi)
            assert low <= truth <= up, (type(p).__name__, lo, hi)
    # and the accuracy is what the module promises where the tilt puts the mass
    low, up = products[0].window(0, cap)
    assert (up - low) / up < 1e-6


def test_full_space_fft_meets_width_and_agrees_with_monte_carlo() -> None:
    sp = SearchSpace.full()
    mean = float(space_sums(sp, H, W).mean_flops())
    c = count_under_budget(sp, mean, H, W)
    assert c.method == "fft" and c.relative_width <= 1e-3
    # Monte Carlo: uniform architectures, exact FLOPs through the cost table
    n = 20_000
    masks, fus = sp.sample_masks(n, np.random.default_rng(7))
    flops = _table_flops(masks, fus)
    p = float((flops <= mean).mean())
    se = math.sqrt(p * (1 - p) / n)
    assert c.fraction_lower - 5 * se <= p <= c.fraction_upper + 5 * se


@pytest.mark.parametrize("window", [(None, 0.1), (None, 0.6), (0.7, 0.95), (0.2, 0.4)])
def test_sampler_is_uniform_chi_square(small_flops: np.ndarray, window: tuple) -> None:
    lo_q, hi_q = window
    budget = int(np.quantile(small_flops, hi_q))
    low = None if lo_q is None else int(np.quantile(small_flops, lo_q))
    inside = (small_flops <= budget) & (True if low is None else small_flops >= low)
    s = BudgetSampler(SMALL, budget, H, W, min_flops=low)
    out = s.sample(int(25 * inside.sum()), rng=11)
    archs = zip(out.masks, out.fusions, strict=True)
    ranks = [SMALL.rank(Arch(tuple(int(x) for x in m), int(f))) for m, f in archs]
    counts = np.bincount(ranks, minlength=SMALL.size())
    assert counts[~inside].sum() == 0  # every sample truly in the window
    assert chisquare(counts[inside]).pvalue > 1e-4
    assert (out.flops == [_flops(SMALL.unrank(r)) for r in ranks]).all()
    if low is not None and low > float(space_sums(SMALL, H, W).mean_flops()):
        assert s.theta < 0  # the window above the mean exercises the negative tilt


def test_samples_under_budget_full_space_and_count_estimate() -> None:
    sp = SearchSpace.full()
    lo, _ = space_sums(sp, H, W).total_range()
    mean = float(space_sums(sp, H, W).mean_flops())
    budget = int(lo + 0.35 * (mean - lo))  # deep in the lower tail: ~1e-10 of the space
    c = count_under_budget(sp, budget, H, W)
    assert c.fraction < 1e-6
    s = BudgetSampler(sp, budget, H, W)
    out = s.sample(20_000, rng=3)
    flops = _table_flops(out.masks, out.fusions)
    assert (flops == out.flops).all() and (flops <= budget).all()
    assert s.stats.acceptance > 0.05
    est, se = s.count_estimate()
    assert c.count_lower - 5 * se <= est <= c.count_upper + 5 * se
    masks, fusions = sample_under_budget(sp, budget, 3, H, W, rng=0)
    assert masks.shape == (3, 16) and set(fusions.tolist()) <= {0, 1, 2, 3}


def test_sampler_rejects_empty_windows_and_bad_input() -> None:
    lo, hi = space_sums(None, H, W).total_range()
    with pytest.raises(ArchtoolsError):
        BudgetSampler(None, lo - 1, H, W)
    with pytest.raises(ArchtoolsError):
        BudgetSampler(None, hi, H, W, min_flops=hi + 1)
    with pytest.raises(ArchtoolsError):
        BudgetSampler(SMALL, hi, H, W).sample(-1)
    with pytest.raises(ArchtoolsError):
        count_under_budget(None, hi, H, W, method="magic")
    with pytest.raises(ArchtoolsError):
        count_under_budget(None, lo + 10**6, H, W, method="exact")  # far too big to enumerate


def test_distribution_quantiles_and_histogram(small_flops: np.ndarray) -> None:
    d = flops_distribution(SMALL, H, W, bins=256, budgets=[int(np.median(small_flops))])
    assert math.isclose(sum(d.counts.tolist()), SMALL.size(), rel_tol=1e-9)
    for q, (lo, hi) in d.quantiles.items():
        k = max(0, math.ceil(q * len(small_flops)) - 1)
        assert lo <= int(np.sort(small_flops)[k]) <= hi
    assert d.min_flops == small_flops.min() and d.max_flops == small_flops.max()
    truth = int((small_flops <= np.median(small_flops)).sum())
    assert d.budgets[0].count_lower == d.budgets[0].count_upper == truth
    assert "quantiles" in d.as_dict()


def test_budget_binding_is_the_first_resolution_that_binds() -> None:
    budget = 1e9
    b = budget_binding(budget)
    assert b.binds_from is not None and b.excludes_all_from is not None
    for at, pick in ((b.binds_from, 1), (b.excludes_all_from, 0)):  # max FLOPs, then min FLOPs
        s = at[0]
        assert space_costs(s, s).min_max_flops()[pick] > budget
        assert space_costs(s - 1, s - 1).min_max_flops()[pick] <= budget


def test_report_section_states_the_counts() -> None:
    text = budget_report_section(64, 64)
    c = count_under_budget(None, 5 * 10**9, 64, 64)
    assert f"{c.count_lower:.6e}" in text and "| 10 |" in text


def test_report_section_takes_its_budgets() -> None:
    budgets = [0.015, 0.02]
    text = budget_report_section(64, 64, budgets_gflops=budgets, title="Two budgets")
    assert text.startswith("## Two budgets\n") and "| 5 |" not in text
    for g in budgets:
        c = count_under_budget(None, g * 10**9, 64, 64)
        assert f"| {g:g} | {c.count_lower:.6e} .. {c.count_upper:.6e} |" in text


def test_sampled_specs_fit_their_budget_and_depend_on_seed_and_index_only() -> None:
    budget = 20e6
    specs = sample_specs_under_budget(3, 5, 64, 64, 9, budget_flops=budget)
    assert [s.meta["index"] for s in specs] == [0, 1, 2]
    for s in specs:
        flops = arch_cost(s.to_arch(), 64, 64, 9).total_flops
        assert flops == s.meta["flops"] <= budget
    again = sample_specs_under_budget(2, 5, 64, 64, 9, budget_flops=budget)
    assert [s.compact_id() for s in again] == [s.compact_id() for s in specs[:2]]
    with pytest.raises(ArchtoolsError, match="must be >= 0"):
        sample_specs_under_budget(1, -1, 64, 64, 9, budget_flops=budget)


def test_restricted_space_counts_only_its_own_architectures() -> None:
    sp = SearchSpace.restricted(allowed=["k3_e1_g3", "skip"], fusions=["simple"])
    c = count_under_budget(sp, 10**12, H, W)
    assert c.count_lower == c.count_upper == sp.size() == 3**16
    # 3**16 architectures: enumerate the per-layer sums and count a mid budget directly
    ss = space_sums(sp, H, W)
    per_layer = [ss.layer_sums[i][1:] * ss.unit for i in range(16)]
    totals = np.zeros(1, dtype=np.int64)
    for s in per_layer[:8]:
        totals = (totals[:, None] + s[None, :]).ravel()
    rest = np.zeros(1, dtype=np.int64)
    for s in per_layer[8:]:
        rest = (rest[:, None] + s[None, :]).ravel()
    rest.sort()
    budget = int(np.median(totals) + np.median(rest)) + ss.fixed_flops + int(ss.fusion_flops[0])
    room = budget - ss.fixed_flops - int(ss.fusion_flops[0])
    truth = int(np.searchsorted(rest, room - totals, side="right").sum())
    got = count_under_budget(sp, budget, H, W)
    assert got.count_lower <= truth <= got.count_upper and got.relative_width <= 1e-3
