"""Guaranteed brackets on the number of architectures within a FLOPs window.

See :mod:`archtools.budget` for the method and its guarantee; this module holds
:func:`count_under_budget` and its :class:`BudgetCount`.

Example:
    >>> c = count_under_budget(None, 150_000_000, 64, 64)
    >>> c.count_lower <= c.count_upper and c.relative_width <= 1e-3
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np

from archtools.budget._certified import direct_chain, tilted_fft_chain
from archtools.budget.sums import PILOT_BINS, SpaceSums, ceil_div, saddle_theta, space_sums
from archtools.errors import ArchtoolsError
from archtools.flops.conventions import DEFAULT_CONVENTION
from archtools.flops.tables import DEFAULT_KEYPOINTS, SpaceCosts
from archtools.space.candidates import FUSION_NAMES
from archtools.space.macro import NUM_LAYERS
from archtools.space.searchspace import SearchSpace

EXACT_WORK = 2_000_000
"""Largest outer product (partial support x layer values) the exact integer path takes on."""


@dataclass(frozen=True)
class BudgetCount:
    """A guaranteed bracket on the number of architectures with ``min_flops <= F <= budget``.

    Attributes:
        count_lower, count_upper: exact integers, ``count_lower <= N <= count_upper``.
        space_size: size of the space counted in.
        budget_flops, min_flops: the window (``min_flops`` None: no lower end).
        height, width, keypoints, convention: where the FLOPs were computed.
        bin_flops: bin width of the final pass in FLOPs (the gcd unit when exact).
        method: ``trivial``, ``exact``, ``direct`` or ``fft``.
        per_fusion: ``(fusion name, lower, upper)`` per allowed fusion.
    """

    count_lower: int
    count_upper: int
    space_size: int
    budget_flops: int
    min_flops: int | None
    height: int
    width: int
    keypoints: int
    convention: str
    bin_flops: int
    method: str
    per_fusion: tuple[tuple[str, int, int], ...] = field(repr=False)

    @property
    def resolution(self) -> tuple[int, int]:
        """(height, width)."""
        return self.height, self.width

    @property
    def exact(self) -> bool:
        """True when the bracket is a single number."""
        return self.count_lower == self.count_upper

    @property
    def relative_width(self) -> float:
        """``(upper - lower) / upper`` (0 when both are 0)."""
        return (
            0.0
            if self.count_upper == 0
            else float(Fraction(self.count_upper - self.count_lower, self.count_upper))
        )

    @property
    def fraction_lower(self) -> float:
        """Lower bound on the fraction of the space."""
        return float(Fraction(self.count_lower, self.space_size))

    @property
    def fraction_upper(self) -> float:
        """Upper bound on the fraction of the space."""
        return float(Fraction(self.count_upper, self.space_size))

    @property
    def fraction(self) -> float:
        """Midpoint of the bracket as a fraction of the space."""
        return float(Fraction(self.count_lower + self.count_upper, 2 * self.space_size))

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: big integers as exact decimal strings."""
        return {
            "count_lower": str(self.count_lower),
            "count_upper": str(self.count_upper),
            "fraction": self.fraction,
            "fraction_lower": self.fraction_lower,
            "fraction_upper": self.fraction_upper,
            "relative_width": self.relative_width,
            "log10_count": math.log10(self.count_upper) if self.count_upper else None,
            "space_size": str(self.space_size),
            "budget_flops": self.budget_flops,
            "min_flops": self.min_flops,
            "input": {"height": self.height, "width": self.width},
            "keypoints": self.keypoints,
            "convention": self.convention,
            "bin_flops": self.bin_flops,
            "method": self.method,
            "per_fusion": [
                {"fusion": n, "count_lower": str(lo), "count_upper": str(hi)}
                for n, lo, hi in self.per_fusion
            ],
        }


def _windows(ss: SpaceSums, budget: int, min_flops: int | None) -> list[tuple[int, int]]:
    """Per allowed fusion, the window ``[a, b]`` of the 16-layer sum in units."""
    out = []
    for f in ss.fusion_flops:
        rest = ss.fixed_flops + int(f)
        b = (budget - rest) // ss.unit
        a = 0 if min_flops is None else ceil_div(min_flops - rest, ss.unit)
        out.append((a, b))
    return out


def _exact_distribution(ss: SpaceSums, cap: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Exact (values, Python-int counts) of the 16-layer sum up to ``cap``, or None if too big."""
    radices = sorted(range(NUM_LAYERS), key=ss.radix)
    support = 1
    for i in radices:  # cheap pre-check: the support never exceeds cap + 1 distinct values
        if support * ss.radix(i) > EXACT_WORK:
            return None
        support = min(support * ss.radix(i), cap + 1)
    mins = [ss.layer_range(i)[0] for i in radices]
    vals, cnts = np.zeros(1, dtype=np.int64), np.ones(1, dtype=object)
    for j, i in enumerate(radices):
        u, c = np.unique(ss.layer_sums[i][1:], return_counts=True)
        s = (vals[:, None] + u[None, :]).ravel()
        p = np.multiply.outer(cnts, c.astype(object)).ravel()
        keep = s <= cap - sum(mins[j + 1 :])
        s, p = s[keep], p[keep]
        if s.size == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=object)
        order = np.argsort(s, kind="stable")
        s, p = s[order], p[order]
        vals, start = np.unique(s, return_index=True)
        cnts = np.add.reduceat(p, start)
    return vals, cnts


def _bracket(
    product: Any, w: int, slack: int, windows: list[tuple[int, int]]
) -> list[tuple[int, int]]:
    """Per window, (lower, upper) integers from a product with a ``window(lo, hi)`` bracket."""
    out = []
    for a, b in windows:
        lo_v, _ = product.window(ceil_div(a, w), (b - slack) // w)
        _, hi_v = product.window(ceil_div(a - slack, w), b // w)
        out.append((max(0, math.ceil(lo_v)), math.floor(hi_v)))  # counts are integers
    return out


def _width(brackets: list[tuple[int, int]], fixed: list[tuple[int, int]]) -> float:
    lo = sum(x for x, _ in brackets) + sum(x for x, _ in fixed)
    hi = sum(y for _, y in brackets) + sum(y for _, y in fixed)
    return 0.0 if hi == 0 else (hi - lo) / hi


def count_under_budget(
    space: SearchSpace | None,
    budget_flops: int | float,
    height: int,
    width: int,
    keypoints: int = DEFAULT_KEYPOINTS,
    min_flops: int | float | None = None,
    rel_width: float = 1e-3,
    convention: str = DEFAULT_CONVENTION,
    method: str = "auto",
    costs: SpaceCosts | None = None,
) -> BudgetCount:
    """A guaranteed bracket on the number of architectures with ``min_flops <= F <= budget``.

    Args:
        space: the space (None: the full ``fpgnas-v1``); restricted spaces count over their own
            allowed candidates and fusions.
        budget_flops: the budget in FLOPs (inclusive).
        height, width: input resolution.
        keypoints: heatmap count K.
        min_flops: optional lower end of the window (inclusive).
        rel_width: target ``(upper - lower) / upper``.
        convention: FLOPs convention.
        method: ``auto`` (exact when small, else direct pilot then tilted FFT), or force
            ``exact``, ``direct`` or ``fft`` (for tests and benchmarks).
        costs: a cost table to count over instead (e.g. a latency table's, in ns: then the
            budget and ``min_flops`` are in ns too).

    Returns:
        The :class:`BudgetCount`.

    Raises:
        ArchtoolsError: bad arguments, or ``method="exact"`` on a space too big for it.
    """
    if method not in ("auto", "exact", "direct", "fft"):
        raise ArchtoolsError(f"method must be auto, exact, direct or fft, got {method!r}")
    if not 0 < rel_width < 1:
        raise ArchtoolsError(f"rel_width must be in (0, 1), got {rel_width}")
    budget = math.floor(budget_flops)
    lo_f = None if min_flops is None else math.ceil(min_flops)
    sp = SearchSpace.full() if space is None else space
    ss = space_sums(sp, height, width, keypoints, convention, costs)
    lo_u, hi_u = ss.layers_range()
    full = math.prod(ss.radix(i) for i in range(NUM_LAYERS))
    windows = _windows(ss, budget, lo_f)
    names = [FUSION_NAMES[f] for f in sp.fusions]
    res: dict[int, tuple[int, int]] = {}
    for j, (a, b) in enumerate(windows):
        if b < max(a, lo_u) or a > hi_u:
            res[j] = (0, 0)
        elif a <= lo_u and b >= hi_u:
            res[j] = (full, full)
    open_ = [j for j in range(len(windows)) if j not in res]
    used, bin_units = "trivial", 1
    if open_:
        cap = max(windows[j][1] for j in open_)
        mean = ss.mean_flops()
        target = budget if budget < mean else (lo_f if lo_f is not None and lo_f > mean else None)
        exact = _exact_distribution(ss, cap) if method in ("auto", "exact") else None
        if exact is not None:
            vals, cnts = exact
            for j in open_:
                a, b = windows[j]
                sel = cnts[(vals >= a) & (vals <= b)]
                n = int(sum(sel.tolist()))
                res[j] = (n, n)
            used = "exact"
        elif method == "exact":
            raise ArchtoolsError("this space is too large to count exactly; use method='auto'")
        else:
            used, bin_units = _binned(ss, windows, open_, res, rel_width, method, target)
    per = tuple((names[j], *res[j]) for j in range(len(windows)))
    lower = sum(x for _, x, _ in per)
    upper = min(sum(y for _, _, y in per), full * len(windows))
    return BudgetCount(
        lower,
        upper,
        sp.size(),
        budget,
        lo_f,
        height,
        width,
        keypoints,
        ss.costs.convention,
        bin_units * ss.unit,
        used,
        per,
    )


def _binned(
    ss: SpaceSums,
    windows: list[tuple[int, int]],
    open_: list[int],
    res: dict[int, tuple[int, int]],
    rel_width: float,
    method: str,
    target_flops: int | None,
) -> tuple[str, int]:
    """Fill ``res`` for the open windows by binned passes; returns (method used, bin width).

    A window above the mean is counted on the reflected sums ``max_l - s_l`` (layer window
    ``[a, b]`` becomes ``[S - b, S - a]``), so that the tilt is positive and only the bins up
    to the distance from the top are computed.
    """
    mean_u = float(ss.mean_flops() - ss.fixed_flops) / ss.unit
    reflect = target_flops is not None and (target_flops - ss.fixed_flops) / ss.unit > mean_u
    top = ss.layers_range()[1]
    wins = [(top - b, top - a) if reflect else (a, b) for a, b in (windows[j] for j in open_)]
    fixed = [res[j] for j in res]
    cap = max(b for _, b in wins)
    w0 = max(1, ceil_div(cap + 1, PILOT_BINS))
    pilot = ss.histograms(w0, reflect=reflect)
    theta = 0.0
    if target_flops is not None and method != "direct":
        theta = saddle_theta(ss, w0, (target_flops - ss.fixed_flops) / ss.unit)
        theta = -theta if reflect else theta

    def run(w: int, kind: str) -> tuple[list[tuple[int, int]], float]:
        if w == w0:
            hists, slack = [h[: cap // w + 1] for h in pilot[0]], pilot[1]
        else:
            hists, slack = ss.histograms(w, cap=cap // w, reflect=reflect)
        prod: Any = (
            direct_chain(hists, cap // w)
            if kind == "direct"
            else tilted_fft_chain(hists, theta * w, cap // w)
        )
        br = _bracket(prod, w, slack, wins)
        return br, _width(br, fixed)

    w, used = w0, "direct"
    br, width_now = run(w, used)
    for _ in range(5):
        if width_now <= rel_width and (method != "fft" or used == "fft"):
            break
        new_w = max(1, int(w * 0.7 * rel_width / width_now)) if width_now > rel_width else w
        if width_now > rel_width and new_w >= w:
            break  # already at one unit per bin
        w, used = new_w, ("direct" if method == "direct" else "fft")
        br, width_now = run(w, used)
    for j, b in zip(open_, br, strict=True):
        res[j] = b
    return used, w
