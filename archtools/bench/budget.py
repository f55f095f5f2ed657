"""Benchmark: budget counting and sampling over the whole space, against a straightforward way.

In one run, at one preset: (1) the exact subset sums of all 16 layers (cold); (2) a count under
each budget with relative width <= ``rel_width`` (``count_under_budget``, warm: the subset
sums cached, as every later count finds them); (3) the straightforward way:
bin every layer at 1 MFLOP and convolve float64 histograms with ``np.convolve``, read the same
floor-binning bracket; it is timed at 1 and 0.25 MFLOP, and its time to reach ``rel_width`` is
extrapolated from its ``O(1 / bin**2)`` cost (stated as an extrapolation); (4) uniform samples
per second under the first budget (:class:`~archtools.budget.BudgetSampler`); (5) peak
memory (tracemalloc peak of a cold count, and the process's max RSS). Figures go to
``reports/bench-budget.md``.

Example:
    >>> lo, hi = straightforward_count(64, 64, 9, 150_000_000, bin_flops=10**6)
    >>> 0 < lo <= hi
    True
"""

from __future__ import annotations

import math
import os
import resource
import statistics
import sys
import time
import tracemalloc
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import numpy as np

from archtools.bench.flops import machine_line
from archtools.budget import BudgetSampler, count_under_budget
from archtools.budget.sums import _space_sums, space_sums
from archtools.io import atomic_write_text
from archtools.space.macro import get_preset


def _median_time(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def straightforward_count(
    height: int, width: int, keypoints: int, budget: int, bin_flops: int
) -> tuple[int, int]:
    """The baseline: floor-bin each layer at ``bin_flops``, ``np.convolve`` float64 histograms.

    Returns the (lower, upper) bracket of the count under ``budget`` read like the real one
    (the bins' remainders give the gap), without any error accounting beyond rounding outward.
    """
    ss = space_sums(None, height, width, keypoints)
    w = max(1, bin_flops // ss.unit)
    hists, slack = ss.histograms(w)
    acc = np.ones(1)
    for h in hists:
        acc = np.convolve(acc, h)
    cum = np.cumsum(acc)
    lower = upper = 0.0
    for f in ss.fusion_flops:
        b = (budget - ss.fixed_flops - int(f)) // ss.unit
        hi, lo = min(b // w, len(cum) - 1), min((b - slack) // w, len(cum) - 1)
        upper += cum[hi] if hi >= 0 else 0.0
        lower += cum[lo] if lo >= 0 else 0.0
    return math.floor(lower), math.ceil(upper)


def run_budget_bench(
    preset: str = "linemod",
    resolution: tuple[int, int] | None = None,
    budgets_gflops: Sequence[float] = (5.0, 10.0),
    rel_width: float = 1e-3,
    n_samples: int = 50_000,
    repeats: int = 3,
) -> dict[str, Any]:
    """Measure everything listed in the module docstring; returns a JSON-ready dict."""
    p = get_preset(preset)
    h, w = resolution or (p.height, p.width)
    k = p.keypoints
    _space_sums.cache_clear()
    t = time.perf_counter()
    space_sums(None, h, w, k)
    sums_s = time.perf_counter() - t
    counts = []
    for g in budgets_gflops:
        budget = round(g * 1e9)
        count = partial(count_under_budget, None, budget, h, w, k, rel_width=rel_width)
        secs, c = _median_time(count, repeats)
        base_s, (blo, bhi) = _median_time(
            partial(straightforward_count, h, w, k, budget, 10**6), repeats
        )
        fine_s, (flo, fhi) = _median_time(
            partial(straightforward_count, h, w, k, budget, 250_000), 1
        )
        base_width = (bhi - blo) / bhi if bhi else 0.0
        # the baseline's width shrinks like its bin; its time is a fixed part (binning) plus a
        # convolution growing like 1 / bin**2: fitted through the two measured bin widths
        need_bin = 10**6 * rel_width / base_width if base_width > 0 else 10**6
        quad = max(fine_s - base_s, 0.0) / 15  # (1e6 / 250e3)**2 - 1 = 15
        extrap_s = max(base_s - quad, 0.0) + quad * (10**6 / need_bin) ** 2
        counts.append(
            {
                "budget_gflops": g,
                "count_s": secs,
                "count_lower": str(c.count_lower),
                "count_upper": str(c.count_upper),
                "relative_width": c.relative_width,
                "fraction": c.fraction,
                "method": c.method,
                "bin_flops": c.bin_flops,
                "baseline_1mflop_s": base_s,
                "baseline_1mflop_width": base_width,
                "baseline_1mflop_contains": blo <= c.count_upper and c.count_lower <= bhi,
                "baseline_250kflop_s": fine_s,
                "baseline_250kflop_width": (fhi - flo) / fhi if fhi else 0.0,
                "baseline_needed_bin_flops": need_bin,
                "baseline_extrapolated_s": extrap_s,
                "speedup_at_equal_width": extrap_s / secs,
            }
        )
    g0 = round(budgets_gflops[0] * 1e9)
    build_s, sampler = _median_time(lambda: BudgetSampler(None, g0, h, w, k), 1)
    sampler.sample(1000, rng=0)
    sample_s, out = _median_time(lambda: sampler.sample(n_samples, rng=1), repeats)
    assert int(out.flops.max()) <= g0
    _space_sums.cache_clear()
    tracemalloc.start()
    count_under_budget(None, g0, h, w, k, rel_width=rel_width)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * (
        1 if sys.platform == "darwin" else 1024
    )
    return {
        "machine": machine_line(),
        "cpus": os.cpu_count(),
        "load_average": os.getloadavg()[0],
        "resolution": f"{h}x{w}",
        "keypoints": k,
        "rel_width": rel_width,
        "subset_sums_s": sums_s,
        "counts": counts,
        "sampler_build_s": build_s,
        "samples": n_samples,
        "samples_per_s": n_samples / sample_s,
        "sample_budget_gflops": budgets_gflops[0],
        "acceptance": sampler.stats.acceptance,
        "cold_count_peak_mib": peak / 2**20,
        "max_rss_mib": rss / 2**20,
        "goals": {
            "count <= 2 s": all(c["count_s"] <= 2.0 for c in counts),
            "width <= rel_width": all(c["relative_width"] <= rel_width for c in counts),
            ">= 1e4 samples/s": n_samples / sample_s >= 1e4,
        },
    }


def write_budget_report(res: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """Write the figures as Markdown (atomically)."""
    met = {True: "met", False: "NOT met"}
    g = res["goals"]
    lines = [
        "# Benchmark: counting and sampling under a FLOPs budget",
        "",
        f"Generated by `archtools bench budget` on {res['machine']} (1-minute load average "
        f"{res['load_average']:.1f} while it ran: other jobs shared the machine). Input "
        f"{res['resolution']}, K={res['keypoints']}, fvcore FLOPs, the full space "
        "(1.3e92 architectures). Times are medians of several runs.",
        "",
        "Exact subset sums of all 16 layers (16 x 2**19 int64), cold: "
        f"{res['subset_sums_s']:.3f} s (once per resolution; cached after).",
        "",
        "| budget | count (guaranteed bracket) | relative width | time "
        "| straightforward at 1 MFLOP | its width "
        "| its time to reach the same width (extrapolated) | ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in res["counts"]:
        lines.append(
            f"| {c['budget_gflops']:g} GFLOPs | {float(c['count_lower']):.6e} .. "
            f"{float(c['count_upper']):.6e} | {c['relative_width']:.1e} | {c['count_s']:.3f} s "
            f"| {c['baseline_1mflop_s']:.3f} s | {c['baseline_1mflop_width']:.1e} "
            f"| {c['baseline_extrapolated_s']:,.0f} s (bins of "
            f"{c['baseline_needed_bin_flops']:,.0f} FLOPs) | {c['speedup_at_equal_width']:,.0f}x |"
        )
    lines += [
        "",
        "The straightforward way (bin at 1 MFLOP, `np.convolve` on float64 histograms) was also "
        "timed at 250 kFLOP bins: "
        + "; ".join(
            f"{c['budget_gflops']:g} G: {c['baseline_250kflop_s']:.2f} s, width "
            f"{c['baseline_250kflop_width']:.1e}"
            for c in res["counts"]
        )
        + ". Its width shrinks like its bin; its time is a fixed part plus a convolution that "
        "grows like 1/bin**2, fitted through these two measurements to give the extrapolated "
        "column (an extrapolation, not a measurement). Measured side by side in this run: "
        + "; ".join(
            f"{c['budget_gflops']:g} G: the 1 MFLOP pass takes "
            f"{c['baseline_1mflop_s'] / c['count_s']:.2f}x the time of the count and its "
            f"bracket is {c['baseline_1mflop_width'] / max(c['relative_width'], 1e-300):,.0f}x "
            "wider"
            for c in res["counts"]
        )
        + ". The archtools count truncates at the budget, tilts every histogram at the saddle "
        "point and convolves by one FFT product with a proven error bound "
        "(`archtools/space/certified_conv.py`).",
        "",
        "| figure | value | goal |",
        "|---|---|---|",
        f"| count with relative width <= {res['rel_width']:g} | "
        + ", ".join(f"{c['count_s']:.3f} s" for c in res["counts"])
        + f" | <= 2 s: {met[g['count <= 2 s'] and g['width <= rel_width']]} |",
        f"| uniform samples per second under {res['sample_budget_gflops']:g} GFLOPs "
        f"({res['samples']:,} samples, {res['acceptance']:.0%} of proposals kept) | "
        f"{res['samples_per_s']:,.0f} /s | >= 1e4 /s: {met[g['>= 1e4 samples/s']]} |",
        f"| sampler set-up (once per budget) | {res['sampler_build_s']:.3f} s | |",
        "| peak traced memory of a cold count (tracemalloc) | "
        f"{res['cold_count_peak_mib']:.0f} MiB | |",
        f"| max RSS of the whole benchmark process | {res['max_rss_mib']:.0f} MiB | |",
        "",
    ]
    atomic_write_text(path, "\n".join(lines))
