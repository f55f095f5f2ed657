"""What a study's numbers can say: per-arm intervals and paired differences (torch-free).

A study has few seeds per arm (3 in the committed one), so a table of means ranks noise unless
it says how sure each number is. Here, per arm (the ``gate`` column of ``study.csv``: the gates
and the ``random`` control), for the keypoint error (px) and the ADD(-S) accuracy:

- mean, standard deviation (``ddof=1``) and a **95 % percentile bootstrap interval of the mean**
  (:func:`bootstrap_interval`: :data:`RESAMPLES` resamples of the runs with replacement, from
  ``numpy.random.default_rng(SEED)``; fewer than 2 runs: no interval);
- for :data:`REFERENCE_ARM` against each other arm, the **paired difference** ``reference -
  other`` over the (budget, seed) pairs both arms ran (the same seed draws the same data and
  initialisation, so pairing removes that shared noise), with the bootstrap interval of its
  mean over pairs; a difference is **resolved** when its interval excludes 0
  (:attr:`PairedDifference.resolved`), and :meth:`PairedDifference.sentence` says so in words.

With ``n`` pairs the percentile interval lies within the smallest and largest difference; for
``n = 3`` it is exactly that range (a resample that repeats one pair three times has probability
1/27 > 2.5 %), so it excludes 0 exactly when all three differences share one sign.

Example:
    >>> import pandas as pd
    >>> df = pd.DataFrame({
    ...     "gate": ["polarized"] * 3 + ["softmax"] * 3, "budget_gflops": [0.03] * 6,
    ...     "seed": [0, 1, 2] * 2, "keypoint_error_px": [4.0, 5.0, 4.5, 6.0, 6.5, 7.0],
    ... })
    >>> (d,) = paired_differences(df, "keypoint_error_px")
    >>> d.n_pairs, round(d.mean, 3), (d.ci_low, d.ci_high), d.resolved
    (3, -2.0, (-2.5, -1.5), True)
    >>> d.sentence()
    'polarized - softmax, keypoint error: -2.00 px (95 % interval -2.50 to -1.50, 3 pairs): resolved, polarized lower (better)'
"""  # noqa: E501

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pandas as pd

RESAMPLES = 10_000
"""Bootstrap resamples per interval."""
SEED = 0
"""Seed of ``numpy.random.default_rng`` for every interval (each interval starts afresh)."""
CONFIDENCE = 0.95
REFERENCE_ARM = "polarized"
"""The arm every other arm is compared with (the paper's proposal)."""
STAT_METRICS: dict[str, tuple[str, str, bool]] = {
    "keypoint_error_px": ("keypoint error", "px", True),
    "add_s_accuracy": ("ADD(-S) accuracy", "", False),
}
"""Metric column -> (words, unit, lower is better)."""
PAIR_KEYS = ("budget_gflops", "seed")


def _finite(values: Any) -> np.ndarray:
    x = pd.to_numeric(pd.Series(values, dtype=object), errors="coerce").to_numpy(np.float64)
    return x[np.isfinite(x)]


def bootstrap_interval(
    values: Any,
    *,
    resamples: int = RESAMPLES,
    seed: int = SEED,
    confidence: float = CONFIDENCE,
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` (NaN and None dropped).

    ``resamples`` means of ``n`` values drawn with replacement (indices from
    ``default_rng(seed).integers(0, n, (resamples, n))``); the interval is their
    ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles (numpy's default, linear).

    Returns:
        ``(low, high)``; ``(nan, nan)`` with fewer than 2 values.
    """
    x = _finite(values)
    if len(x) < 2:
        return (math.nan, math.nan)
    idx = np.random.default_rng(seed).integers(0, len(x), size=(resamples, len(x)))
    means = x[idx].mean(axis=1)
    a = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [a, 1.0 - a])
    return (float(lo), float(hi))


@dataclass(frozen=True)
class Described:
    """n, mean, std (``ddof=1``) and the bootstrap interval of the mean of one arm's metric."""

    n: int
    mean: float
    std: float
    ci_low: float
    ci_high: float


def describe(values: Any, **bootstrap: Any) -> Described:
    """:class:`Described` of ``values`` (NaN and None dropped; keywords: :func:`bootstrap_interval`)."""  # noqa: E501
    x = _finite(values)
    lo, hi = bootstrap_interval(x, **bootstrap)
    return Described(
        len(x),
        float(x.mean()) if len(x) else math.nan,
        float(x.std(ddof=1)) if len(x) > 1 else math.nan,
        lo,
        hi,
    )


@dataclass(frozen=True)
class PairedDifference:
    """``arm - other`` on one metric over the (budget, seed) pairs both ran.

    Attributes:
        metric: the metric column.
        arm, other: the two arms (``arm`` is the reference).
        budget: the budget (GFLOPs) the pairs are restricted to; None: every budget.
        n_pairs: the pairs (both values finite).
        mean: mean difference.
        ci_low, ci_high: its bootstrap interval (NaN with fewer than 2 pairs).
    """

    metric: str
    arm: str
    other: str
    budget: float | None
    n_pairs: int
    mean: float
    ci_low: float
    ci_high: float

    @property
    def resolved(self) -> bool:
        """Whether the interval excludes 0 (never with fewer than 2 pairs)."""
        return bool(self.n_pairs >= 2 and (self.ci_low > 0 or self.ci_high < 0))

    def sentence(self) -> str:
        """The difference in words: its size, its interval and whether it is resolved."""
        words, unit, lower_better = STAT_METRICS.get(self.metric, (self.metric, "", True))
        u = f" {unit}" if unit else ""
        d = 2 if unit else 3
        head = f"{self.arm} - {self.other}, {words}: {self.mean:+.{d}f}{u}"
        if self.n_pairs < 2:
            return f"{head} ({self.n_pairs} pair): not resolved (fewer than 2 pairs)"
        ci = f"95 % interval {self.ci_low:+.{d}f} to {self.ci_high:+.{d}f}, {self.n_pairs} pairs"
        if not self.resolved:
            return f"{head} ({ci}): not resolved (the interval includes 0)"
        lower = self.ci_high < 0
        better = "better" if lower == lower_better else "worse"
        return f"{head} ({ci}): resolved, {self.arm} {'lower' if lower else 'higher'} ({better})"

    def as_row(self) -> dict[str, Any]:
        """A row of ``differences.csv`` (``budget`` ``all`` for every budget pooled)."""
        row = asdict(self)
        row["budget"] = "all" if self.budget is None else self.budget
        row["resolved"] = self.resolved
        return row


def paired_differences(
    df: pd.DataFrame,
    metric: str,
    *,
    arm: str = REFERENCE_ARM,
    budget: float | None = None,
    **bootstrap: Any,
) -> list[PairedDifference]:
    """``arm - other`` for every other arm of ``df`` (in order of appearance).

    Args:
        df: the study's rows (columns ``gate``, ``budget_gflops``, ``seed`` and ``metric``).
        metric: the metric column.
        arm: the reference arm; none of it in ``df``: no differences.
        budget: only the rows at this budget (None: every budget, pairs by budget and seed).
        bootstrap: keywords of :func:`bootstrap_interval`.
    """
    if budget is not None:
        df = df[df["budget_gflops"] == budget]
    cols = [*PAIR_KEYS, metric]
    ref = df[df["gate"] == arm][cols].drop_duplicates(list(PAIR_KEYS))
    if ref.empty:
        return []
    out = []
    for other in dict.fromkeys(df["gate"]):
        if other == arm:
            continue
        oth = df[df["gate"] == other][cols].drop_duplicates(list(PAIR_KEYS))
        both = ref.merge(oth, on=list(PAIR_KEYS), suffixes=("_a", "_b"))
        a = pd.to_numeric(both[f"{metric}_a"], errors="coerce").to_numpy(np.float64)
        b = pd.to_numeric(both[f"{metric}_b"], errors="coerce").to_numpy(np.float64)
        d = (a - b)[np.isfinite(a) & np.isfinite(b)]
        lo, hi = bootstrap_interval(d, **bootstrap)
        mean = float(d.mean()) if len(d) else math.nan
        out.append(PairedDifference(metric, arm, str(other), budget, len(d), mean, lo, hi))
    return out


def all_differences(df: pd.DataFrame, **bootstrap: Any) -> list[PairedDifference]:
    """:func:`paired_differences` for every :data:`STAT_METRICS` metric in ``df``: pooled over
    budgets, and per budget when there are several."""
    budgets = list(dict.fromkeys(df["budget_gflops"])) if "budget_gflops" in df else []
    scopes: list[float | None] = [None, *budgets] if len(budgets) > 1 else [None]
    return [
        d
        for metric in STAT_METRICS
        if metric in df
        for scope in scopes
        for d in paired_differences(df, metric, budget=scope, **bootstrap)
    ]
