"""``archtools space count`` and ``archtools space histogram``: FLOPs budgets over the space.

Attached to the ``space`` group of :mod:`archtools.cli.commands_space`. Thin commands over
:mod:`archtools.budget`; also the adapter :func:`sample_specs_under_budget` that
``archtools sample --budget-gflops`` calls.

Example:
    >>> specs = sample_specs_under_budget(2, 0, 64, 64, 9, budget_flops=20e6)
    >>> [s.name for s in specs], specs[0].meta["sampler"]
    (['sample_0000', 'sample_0001'], 'budget')
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import typer

from archtools.cli.common import (
    FORMAT_OPTION,
    PRESET_HELP,
    RESOLUTION_HELP,
    gflops,
    resolve_resolution,
)
from archtools.cli.output import Format, Output, Table, emit
from archtools.errors import ArchtoolsError
from archtools.flops.conventions import GFLOP

if TYPE_CHECKING:
    from archtools.budget import FlopsDistribution
    from archtools.spec import ArchSpec

def to_flops(value: float, where: str) -> int:
    """A GFLOPs flag as an integer number of FLOPs (> 0).

    Example:
        >>> to_flops(4.37, "--budget-gflops")
        4370000000
    """
    if not value > 0:
        raise ArchtoolsError(f"must be > 0 GFLOPs, got {value}", where=where)
    return round(value * GFLOP)


def sample_specs_under_budget(
    n: int,
    seed: int,
    height: int,
    width: int,
    keypoints: int,
    budget_flops: float,
    min_flops: float | None = None,
    convention: str = "fvcore",
) -> list[ArchSpec]:
    """``n`` specs drawn uniformly among the architectures within a FLOPs budget.

    Like :func:`archtools.spec.sample_specs`, sample ``i`` depends only on ``(seed, i)``: it is
    the first architecture the budget sampler accepts from ``numpy.random.default_rng([seed, i])``.
    """
    from archtools.space import Arch
    from archtools.budget import BudgetSampler
    from archtools.spec import SAMPLE_NAME_FORMAT, ArchSpec

    if n < 0 or seed < 0:
        raise ArchtoolsError(f"n and seed must be >= 0, got {n}, {seed}")
    sampler = BudgetSampler(
        None, budget_flops, height, width, keypoints, min_flops, convention=convention
    )
    out = []
    for i in range(n):
        s = sampler.sample(1, np.random.default_rng([seed, i]))
        arch = Arch(tuple(int(x) for x in s.masks[0]), int(s.fusions[0]))
        meta = {
            "sampler": "budget",
            "seed": seed,
            "index": i,
            "budget_flops": int(budget_flops),
            "flops": int(s.flops[0]),
        }
        if min_flops is not None:
            meta["min_flops"] = int(min_flops)
        name = SAMPLE_NAME_FORMAT.format(index=i)
        out.append(
            ArchSpec.from_arch(
                arch, name=name, height=height, width=width, keypoints=keypoints, meta=meta
            )
        )
    return out


def count_output(
    budget_gflops: float,
    min_gflops: float | None,
    height: int,
    width: int,
    keypoints: int,
    rel_width: float,
    convention: str = "fvcore",
) -> Output:
    """The ``archtools space count`` output."""
    from archtools.budget import count_under_budget

    budget = to_flops(budget_gflops, "--budget-gflops")
    low = None if min_gflops is None else to_flops(min_gflops, "--min-gflops")
    if low is not None and low > budget:
        raise ArchtoolsError(
            f"{min_gflops} is above the budget {budget_gflops}", where="--min-gflops"
        )
    c = count_under_budget(
        None,
        budget,
        height,
        width,
        keypoints,
        min_flops=low,
        rel_width=rel_width,
        convention=convention,
    )
    window = f"{'' if low is None else f'{gflops(low):g} <= '}FLOPs <= {gflops(budget):g} G"
    summary = [
        ("window", window),
        ("input", f"{height}x{width} (HxW), K={keypoints}"),
        ("count lower", f"{c.count_lower:.6e}"),
        ("count upper", f"{c.count_upper:.6e}"),
        ("fraction of the space", f"{c.fraction:.6e}"),
        ("relative width", f"{c.relative_width:.2e} ({c.method}, bins of {c.bin_flops} FLOPs)"),
    ]
    rows: list[list[Any]] = [[n, f"{lo:.6e}", f"{hi:.6e}"] for n, lo, hi in c.per_fusion]
    table = Table(["fusion", "count lower", "count upper"], rows)
    return Output(data=c.as_dict(), tables=[table], summary=summary)


def plot_histogram(dist: FlopsDistribution, budgets: list[int], bins: int) -> bytes:
    """PNG bytes: log10 of the number of architectures per FLOPs bin, with budget lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    group = max(1, -(-len(dist.counts) // bins))
    n = -(-len(dist.counts) // group) * group
    counts = np.zeros(n)
    counts[: len(dist.counts)] = dist.counts
    summed = counts.reshape(-1, group).sum(axis=1)
    x = gflops(dist.starts[0] + dist.bin_flops * group * np.arange(len(summed)))
    with np.errstate(divide="ignore"):
        y = np.log10(summed)
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    ax.step(x, y, where="post", color="C0")
    top = float(np.max(y[np.isfinite(y)]))
    for j, b in enumerate(budgets):
        ax.axvline(gflops(b), color="C3", linestyle="--", linewidth=1)
        label = f" {gflops(b):g} G"
        if j < len(dist.budgets):
            label += f": {dist.budgets[j].count_upper:.2e} ({dist.budgets[j].fraction:.1e})"
        ax.text(gflops(b), top - 6 * j, label, color="C3", va="top", ha="left", fontsize=8)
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


def register(app: typer.Typer) -> None:
    """Attach ``count`` and ``histogram`` to the ``space`` group."""
    from archtools.cli.commands_space import space_app

    @space_app.command("count")
    def count(
        budget_gflops: float = typer.Option(
            ..., "--budget-gflops", "-b", help="Budget (inclusive)."
        ),
        min_gflops: float | None = typer.Option(
            None, "--min-gflops", help="Lower end (inclusive)."
        ),
        preset: str = typer.Option("linemod", "--preset", help=PRESET_HELP),
        resolution: str | None = typer.Option(None, "--resolution", "-r", help=RESOLUTION_HELP),
        rel_width: float = typer.Option(1e-3, "--rel-width", help="Target (upper-lower)/upper."),
        convention: str = typer.Option(
            "fvcore", "--convention", "-c", help="FLOPs convention (`archtools conventions`)."
        ),
        fmt: Format = FORMAT_OPTION,
    ) -> None:
        """Count the architectures within a FLOPs budget: a guaranteed [lower, upper] bracket."""
        h, w, k = resolve_resolution(resolution, preset)
        emit(count_output(budget_gflops, min_gflops, h, w, k, rel_width, convention), fmt)

    @space_app.command("histogram")
    def histogram(
        out: Path = typer.Option(..., "--out", "-o", help="PNG file to write."),
        budget_gflops: list[float] = typer.Option(
            [], "--budget-gflops", "-b", help="Budget line (repeatable)."
        ),
        preset: str = typer.Option("linemod", "--preset", help=PRESET_HELP),
        resolution: str | None = typer.Option(None, "--resolution", "-r", help=RESOLUTION_HELP),
        bins: int = typer.Option(200, "--bins", help="Bars in the plot."),
        fmt: Format = FORMAT_OPTION,
    ) -> None:
        """Plot log10(number of architectures) against GFLOPs, with budget lines."""
        from archtools.io import atomic_write_bytes
        from archtools.budget import flops_distribution

        if bins < 1:
            raise ArchtoolsError(f"must be >= 1, got {bins}", where="--bins")
        budgets = [to_flops(b, "--budget-gflops") for b in budget_gflops]
        h, w, k = resolve_resolution(resolution, preset)
        dist = flops_distribution(None, h, w, k, budgets=budgets)
        atomic_write_bytes(out, plot_histogram(dist, budgets, bins))
        data = {"path": str(out), **dist.as_dict()}
        rows = [
            [f"{gflops(c.budget_flops):g}", f"{c.count_upper:.4e}", c.fraction]
            for c in dist.budgets
        ]
        summary = [
            ("wrote", str(out)),
            (
                "mean GFLOPs",
                f"{gflops(float(dist.mean_flops)):.4f} (std {gflops(dist.std_flops):.4f})",
            ),
            ("median GFLOPs", " .. ".join(f"{gflops(v):.4f}" for v in dist.quantiles[0.5])),
        ]
        tables = [Table(["budget GFLOPs", "count (upper)", "fraction"], rows)] if rows else []
        emit(Output(data=data, tables=tables, summary=summary), fmt)
