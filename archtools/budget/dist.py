"""The FLOPs distribution of a uniformly random architecture, and where budgets bind.

Example:
    >>> d = flops_distribution(None, 64, 64, bins=512)
    >>> d.min_flops <= d.quantiles[0.5][0] <= d.quantiles[0.5][1] <= d.max_flops
    True
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np

from archtools.budget._certified import direct_chain
from archtools.budget.count import BudgetCount, count_under_budget
from archtools.budget.sums import ceil_div, space_sums
from archtools.flops.conventions import DEFAULT_CONVENTION
from archtools.flops.tables import DEFAULT_KEYPOINTS, space_costs
from archtools.space.candidates import NUM_CANDIDATES
from archtools.space.macro import MAX_SIZE, MIN_SIZE
from archtools.space.searchspace import SearchSpace

DIST_BINS = 16384
"""Bins of the distribution histogram (direct convolution over the whole FLOPs range)."""
DEFAULT_QUANTILES = (0.001, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99, 0.999)


@dataclass(frozen=True)
class BudgetBinding:
    """Where a budget starts to bind along resolutions of one aspect ratio (FLOPs grow with size).

    Attributes:
        budget_flops: the budget.
        aspect: width / height.
        binds_from: smallest (height, width) at which the largest architecture exceeds the
            budget (the budget excludes some), None if never up to 8192.
        excludes_all_from: smallest (height, width) at which even the smallest exceeds it.
    """

    budget_flops: int
    aspect: float
    binds_from: tuple[int, int] | None
    excludes_all_from: tuple[int, int] | None


def _range_at(
    space: SearchSpace, h: int, w: int, keypoints: int, convention: str
) -> tuple[int, int]:
    c = space_costs(h, w, keypoints, convention)
    lo = hi = c.fixed_flops
    for i, a in enumerate(space.allowed):
        row = [int(c.candidate_flops[i, j]) for j in range(NUM_CANDIDATES) if a >> j & 1]
        lo, hi = lo + min(row), hi + sum(row)
    fus = [int(c.fusion_flops[f]) for f in space.fusions]
    return lo + min(fus), hi + max(fus)


def budget_binding(
    budget_flops: int | float,
    space: SearchSpace | None = None,
    aspect: float = 1.0,
    keypoints: int = DEFAULT_KEYPOINTS,
    convention: str = DEFAULT_CONVENTION,
) -> BudgetBinding:
    """Bisect the resolution ``(s, round(aspect s))`` at which a budget starts to bind.

    FLOPs are non-decreasing in the resolution (every feature-map size is), so bisection on
    ``s`` is exact.

    Example:
        >>> b = budget_binding(5e9)
        >>> b.binds_from[0] < b.excludes_all_from[0]
        True
    """
    sp = SearchSpace.full() if space is None else space
    budget = math.floor(budget_flops)
    s_max = min(MAX_SIZE, int(MAX_SIZE / aspect))
    s_min = max(MIN_SIZE, math.ceil(MIN_SIZE / aspect))

    def res(s: int) -> tuple[int, int]:
        return s, max(MIN_SIZE, min(MAX_SIZE, round(aspect * s)))

    def first(pick: int) -> tuple[int, int] | None:
        if _range_at(sp, *res(s_max), keypoints, convention)[pick] <= budget:
            return None
        lo, hi = s_min, s_max
        while lo < hi:
            mid = (lo + hi) // 2
            if _range_at(sp, *res(mid), keypoints, convention)[pick] > budget:
                hi = mid
            else:
                lo = mid + 1
        return res(lo)

    return BudgetBinding(budget, aspect, first(1), first(0))


@dataclass(frozen=True)
class FlopsDistribution:
    """The FLOPs distribution of a uniformly random architecture of a space.

    Attributes:
        space_size, height, width, keypoints, convention: what it describes.
        min_flops, max_flops: exact range.
        mean_flops: exact mean (a Fraction); ``std_flops``: exact-variance square root.
        bin_flops: histogram bin width; ``slack_flops``: an architecture in bin ``k`` has FLOPs
            in ``[start_k, start_k + slack_flops]``.
        starts: (bins,) FLOPs at which each bin starts; ``counts``: (bins,) float64 counts
            (relative error below 1e-9 everywhere, far tails included).
        quantiles: q -> guaranteed (low, high) FLOPs bracket of the q-quantile.
        budgets: a :class:`BudgetCount` per requested budget.
        bindings: a :class:`BudgetBinding` per requested budget (same aspect ratio).
    """

    space_size: int
    height: int
    width: int
    keypoints: int
    convention: str
    min_flops: int
    max_flops: int
    mean_flops: Fraction
    std_flops: float
    bin_flops: int
    slack_flops: int
    starts: np.ndarray = field(repr=False)
    counts: np.ndarray = field(repr=False)
    quantiles: dict[float, tuple[int, int]]
    budgets: tuple[BudgetCount, ...] = ()
    bindings: tuple[BudgetBinding, ...] = ()

    def log10_counts(self) -> np.ndarray:
        """log10 of the counts (-inf for empty bins)."""
        with np.errstate(divide="ignore"):
            return np.log10(self.counts)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (without the histogram arrays)."""
        return {
            "space_size": str(self.space_size),
            "input": {"height": self.height, "width": self.width},
            "keypoints": self.keypoints,
            "convention": self.convention,
            "min_flops": self.min_flops,
            "max_flops": self.max_flops,
            "mean_flops": float(self.mean_flops),
            "std_flops": self.std_flops,
            "quantiles": {str(q): list(v) for q, v in self.quantiles.items()},
            "budgets": [b.as_dict() for b in self.budgets],
            "bindings": [
                {
                    "budget_flops": b.budget_flops,
                    "binds_from": b.binds_from,
                    "excludes_all_from": b.excludes_all_from,
                }
                for b in self.bindings
            ],
        }


def flops_distribution(
    space: SearchSpace | None,
    height: int,
    width: int,
    keypoints: int = DEFAULT_KEYPOINTS,
    budgets: Sequence[float] = (),
    quantiles: tuple[float, ...] = DEFAULT_QUANTILES,
    bins: int = DIST_BINS,
    rel_width: float = 1e-3,
    convention: str = DEFAULT_CONVENTION,
) -> FlopsDistribution:
    """Mean, quantiles, histogram, budget counts and binding resolutions of the FLOPs.

    The histogram is a direct float64 convolution of the 16 layers and the fusion binned at
    ``ceil(span / bins)``: non-negative terms only, so every bin is accurate to relative ~1e-12
    even 90 orders of magnitude below the peak.

    Example:
        >>> d = flops_distribution(None, 64, 64, bins=512)
        >>> d.min_flops <= d.quantiles[0.5][0] <= d.quantiles[0.5][1] <= d.max_flops
        True
    """
    sp = SearchSpace.full() if space is None else space
    ss = space_sums(sp, height, width, keypoints, convention)
    hi_u = ss.layers_range()[1]
    w = max(1, ceil_div(hi_u + 1, bins))
    hists, slack = ss.histograms(w)
    wf = w * ss.unit
    fq, fr = np.divmod(ss.fusion_flops, wf)
    hists.append(np.bincount(fq).astype(np.float64))
    prod = direct_chain(hists, sum(len(h) for h in hists))
    nz = np.flatnonzero(prod.values)
    first, last = int(nz[0]), int(nz[-1])
    counts = prod.values[first : last + 1]
    bins_at = prod.offset + np.arange(first, last + 1, dtype=np.int64)
    starts = ss.fixed_flops + wf * bins_at
    slack_f = slack * ss.unit + int(fr.max())
    size = sp.size()
    cum = np.cumsum(counts)
    rho = prod.rel_err + 1e-9
    qs: dict[float, tuple[int, int]] = {}
    for q in quantiles:
        k_lo = int(np.searchsorted(cum * (1 + rho), q * size))
        k_hi = int(np.searchsorted(cum * (1 - rho), q * size))
        qs[q] = (
            int(starts[min(k_lo, len(starts) - 1)]),
            int(starts[min(k_hi, len(starts) - 1)]) + slack_f,
        )
    tmin, tmax = ss.total_range()
    counted = tuple(
        count_under_budget(
            sp, b, height, width, keypoints, rel_width=rel_width, convention=convention
        )
        for b in budgets
    )
    binds = tuple(budget_binding(b, sp, width / height, keypoints, convention) for b in budgets)
    return FlopsDistribution(
        size,
        height,
        width,
        keypoints,
        ss.costs.convention,
        tmin,
        tmax,
        ss.mean_flops(),
        math.sqrt(ss.var_flops()),
        wf,
        slack_f,
        starts,
        counts,
        qs,
        counted,
        binds,
    )

