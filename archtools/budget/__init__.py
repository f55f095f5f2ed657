"""FLOPs budgets over the whole space: guaranteed counts, uniform sampling, the distribution.

The total FLOPs of an architecture is ``fixed + fusion + sum_l s_l``, with ``s_l`` the sum of the
FLOPs of layer ``l``'s candidates (SPEC section 5); the 16 terms are independent, so the number
of architectures under a budget is read off the convolution of the 16 per-layer subset-sum
distributions (:mod:`archtools.budget.sums`, each exact over its ``2**19 - 1`` subsets).

**Counting** (:func:`count_under_budget`). Every subset sum (in units of the gcd of all
candidate FLOPs) is binned by ``k = floor(s / w)``, with remainder ``r = s - w k`` in
``[0, w)``. For an architecture with binned sum ``S = sum_l k_l``, its layer FLOPs lie in
``[w S, w S + R]`` where ``R`` = the sum over layers of the largest remainder (``< 16 w``).
So, for the layer window ``[a, b]`` of one fusion: every architecture with
``ceil(a / w) <= S <= floor((b - R) / w)`` surely fits (a *lower* bound on the count), and only
those with ``ceil((a - R) / w) <= S <= floor(b / w)`` can fit (an *upper* bound). The fusion is
exact (each allowed fusion shifts the window by its own FLOPs). The counts per ``S`` come from
a certified convolution with a proven error bound (:mod:`~archtools.budget._certified`),
folded into the bracket, so ``count_lower <= exact count <= count_upper`` always holds. The bin
width is refined until ``(upper - lower) / upper <= rel_width``: a pilot at ~4096 bins by direct
convolution (relative error ~1e-12, accurate far into the tails) measures the width, then an
exponentially tilted FFT product at the bin width that width calls for (a window above the
mean is counted on the reflected sums ``max_l - s_l``, turning it into a lower tail); small
restricted spaces are counted exactly with Python integers. The bracket bounds the exact count
under the one stated assumption that numpy's FFT stays within 100x the textbook radix-2 error
bound; the tests check every bracket against exact integer convolutions and brute force.

**Sampling** (:class:`BudgetSampler`). Backward sampling through binned count tables would
only be uniform over a binned set and costs ``O(bins)`` per sample and layer. Instead the fusion
and 15 layers are proposed independently with probability ``exp(-theta s)`` per subset (the
same saddle-point tilt), the last layer is drawn exactly (its fitting subsets are counted in its
sorted sums), and the proposal is kept with a probability that makes every architecture of the
window equally likely. The output is *exactly* uniform over ``{min_flops <= F <= budget}``, with
no binning at all, every sample fits by construction (and is checked in integers); the only
deviation is the float64 rounding of the proposal tables (total variation below ~1e-6, see
:class:`BudgetSampler`). 30-80 % of the proposals are kept at the paper's budgets, where plain
rejection from the uniform space would keep one in 1e12 at 5 GFLOPs.

Example:
    >>> from archtools.space import SearchSpace
    >>> sp = SearchSpace.restricted(allowed=["k3_e1_g3", "k5_e6_g5"])
    >>> c = count_under_budget(sp, 12_000_000, 64, 64)
    >>> c.exact, c.count_lower == c.count_upper, 0 < c.fraction < 1
    (True, True, True)
    >>> m, f = sample_under_budget(sp, 12_000_000, 5, 64, 64, rng=0)
    >>> m.shape
    (5, 16)
"""

from __future__ import annotations

from archtools.budget.count import BudgetCount, count_under_budget
from archtools.budget.dist import (
    BudgetBinding,
    FlopsDistribution,
    budget_binding,
    flops_distribution,
)
from archtools.budget.fit import BudgetFit, exact_flops, fit_spec, fit_to_budget, min_flops
from archtools.budget.report import PAPER_BUDGETS_GFLOPS, budget_report_section, histogram_png
from archtools.budget.sampler import (
    BudgetSample,
    BudgetSampler,
    SampleStats,
    sample_specs_under_budget,
    sample_under_budget,
)

__all__ = [
    "PAPER_BUDGETS_GFLOPS",
    "BudgetBinding",
    "BudgetCount",
    "BudgetFit",
    "BudgetSample",
    "BudgetSampler",
    "FlopsDistribution",
    "SampleStats",
    "budget_binding",
    "budget_report_section",
    "count_under_budget",
    "exact_flops",
    "fit_spec",
    "fit_to_budget",
    "flops_distribution",
    "histogram_png",
    "min_flops",
    "sample_specs_under_budget",
    "sample_under_budget",
]
