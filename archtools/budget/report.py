"""Reports of the FLOPs budgets: the Markdown section of the space report, the histogram plot,
and the summary lines and tables of a count and of a distribution.

What the commands print (``archtools space count``, ``archtools space histogram``) and what
``archtools demo`` writes into ``reports/fpgnas-v1.md`` is built here, from the results of
:mod:`archtools.budget.count` and :mod:`archtools.budget.dist`; budgets are arguments, the
paper's two (:data:`PAPER_BUDGETS_GFLOPS`) the default of the Markdown section.

Example:
    >>> c = count_under_budget(None, 20e6, 64, 64)
    >>> [k for k, _ in count_summary(c, 64, 64, 9)][:2]
    ['window', 'input']
    >>> count_table(c)[0]
    ['fusion', 'count lower', 'count upper']
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from typing import Any, Final

import numpy as np

from archtools.budget.count import BudgetCount, count_under_budget
from archtools.budget.dist import FlopsDistribution, budget_binding
from archtools.budget.sums import space_sums
from archtools.flops.conventions import GFLOP
from archtools.flops.tables import DEFAULT_KEYPOINTS
from archtools.space.searchspace import SearchSpace

PAPER_BUDGETS_GFLOPS: Final = (5, 10)
"""The paper's FLOPs budgets (GFLOPs at 512 x 512): the default of :func:`budget_report_section`."""

Rows = list[list[Any]]
Summary = list[tuple[str, str]]


def budget_report_section(
    height: int = 512,
    width: int = 512,
    keypoints: int = DEFAULT_KEYPOINTS,
    budgets_gflops: Sequence[float] = PAPER_BUDGETS_GFLOPS,
    title: str = "Architectures under the paper's budgets",
) -> str:
    """Markdown: how many architectures fit under each budget, and where each starts to bind.

    Example:
        >>> "| 5 |" in budget_report_section(64, 64)
        True
        >>> "| 0.02 |" in budget_report_section(64, 64, budgets_gflops=[0.02], title="Budgets")
        True
    """
    sp = SearchSpace.full()
    ss = space_sums(sp, height, width, keypoints)
    lines = [
        f"## {title}",
        "",
        f"Input {height}x{width} (HxW), K={keypoints}, fvcore FLOPs. Space size {sp.size():.4e}; "
        f"a uniformly random architecture has {float(ss.mean_flops()) / GFLOP:.3f} GFLOPs on "
        f"average (std {math.sqrt(ss.var_flops()) / GFLOP:.3f}). Counts are guaranteed brackets "
        "(`archtools space count`).",
        "",
        "| budget GFLOPs | architectures (lower .. upper) | fraction of the space "
        "| relative width | binds from (HxW) |",
        "|---|---|---|---|---|",
    ]
    for g in budgets_gflops:
        c = count_under_budget(sp, g * GFLOP, height, width, keypoints)
        b = budget_binding(g * GFLOP, sp, width / height, keypoints)
        at = "x".join(map(str, b.binds_from)) if b.binds_from else "never"
        lines.append(
            f"| {g:g} | {c.count_lower:.6e} .. {c.count_upper:.6e} | {c.fraction:.4e} | "
            f"{c.relative_width:.1e} | {at} |"
        )
    return "\n".join(lines) + "\n"


def count_summary(c: BudgetCount, height: int, width: int, keypoints: int) -> Summary:
    """The summary lines of a count (``archtools space count``): window, bracket, width."""
    low = "" if c.min_flops is None else f"{c.min_flops / GFLOP:g} <= "
    return [
        ("window", f"{low}FLOPs <= {c.budget_flops / GFLOP:g} G"),
        ("input", f"{height}x{width} (HxW), K={keypoints}"),
        ("count lower", f"{c.count_lower:.6e}"),
        ("count upper", f"{c.count_upper:.6e}"),
        ("fraction of the space", f"{c.fraction:.6e}"),
        ("relative width", f"{c.relative_width:.2e} ({c.method}, bins of {c.bin_flops} FLOPs)"),
    ]


def count_table(c: BudgetCount) -> tuple[list[str], Rows]:
    """(columns, rows): the bracket of the count per fusion."""
    rows: Rows = [[n, f"{lo:.6e}", f"{hi:.6e}"] for n, lo, hi in c.per_fusion]
    return ["fusion", "count lower", "count upper"], rows


def distribution_summary(dist: FlopsDistribution) -> Summary:
    """The summary lines of a distribution: mean (std) and the median's bracket, in GFLOPs."""
    mean, std = float(dist.mean_flops) / GFLOP, dist.std_flops / GFLOP
    return [
        ("mean GFLOPs", f"{mean:.4f} (std {std:.4f})"),
        ("median GFLOPs", " .. ".join(f"{v / GFLOP:.4f}" for v in dist.quantiles[0.5])),
    ]


def distribution_table(dist: FlopsDistribution) -> tuple[list[str], Rows]:
    """(columns, rows): the count (upper end) and share of the space under each budget."""
    rows: Rows = [
        [f"{c.budget_flops / GFLOP:g}", f"{c.count_upper:.4e}", c.fraction] for c in dist.budgets
    ]
    return ["budget GFLOPs", "count (upper)", "fraction"], rows


def histogram_png(dist: FlopsDistribution, budgets: Sequence[float], bins: int) -> bytes:
    """PNG bytes: log10 of the number of architectures per FLOPs bin, with budget lines.

    Args:
        dist: the distribution (:func:`~archtools.budget.dist.flops_distribution`).
        budgets: FLOPs of the budget lines; those counted in ``dist.budgets`` are labelled
            with their count and share.
        bins: bars of the plot (the histogram's bins are summed in groups).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    group = max(1, -(-len(dist.counts) // bins))
    n = -(-len(dist.counts) // group) * group
    counts = np.zeros(n)
    counts[: len(dist.counts)] = dist.counts
    summed = counts.reshape(-1, group).sum(axis=1)
    x = (dist.starts[0] + dist.bin_flops * group * np.arange(len(summed))) / GFLOP
    with np.errstate(divide="ignore"):
        y = np.log10(summed)
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    ax.step(x, y, where="post", color="C0")
    for j, b in enumerate(budgets):
        label = f"budget {b / GFLOP:g} G"
        if j < len(dist.budgets):
            label += f": {dist.budgets[j].count_upper:.2e} ({dist.budgets[j].fraction:.1e})"
        ax.axvline(b / GFLOP, color=f"C{3 + j}", linestyle="--", linewidth=1, label=label)
    if budgets:  # in a legend under the arch of the curve, never across it
        ax.legend(loc="lower center", fontsize=8)
    width_m = dist.bin_flops * group / 1e6
    ax.set_xlabel(
        "GFLOPs (fvcore)" if dist.convention == "fvcore" else f"GFLOPs ({dist.convention})"
    )
    ax.set_ylabel(f"log10 architectures per {width_m:.3g} MFLOPs")
    ax.set_title(f"fpgnas-v1 at {dist.height}x{dist.width}: {dist.space_size:.3e} architectures")
    ax.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
