"""Plots of a gate trace (matplotlib, Agg, no pyplot state): gates, heatmap, FLOPs, polarisation.

Every function returns a :class:`matplotlib.figure.Figure`; :func:`save_figure` writes it as
PNG, SVG or PDF by the file's suffix, atomically. Long traces are drawn at no more than
``max_points`` points per line (every metric is still computed on every step: decision steps
and hinge spans come from the full trace; hinge spans are the maximum over each drawn bin, so
none is lost).

Example:
    >>> import tempfile, pathlib
    >>> from archtools.analysis.synth import synth_trace
    >>> t = synth_trace(steps=60, height=64, width=64)
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "flops.svg"
    >>> save_figure(plot_flops(t), p)
    >>> p.read_text()[:5] in ("<?xml", "<svg ")
    True
"""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Final

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from archtools.analysis.discrete import DEFAULT_THRESHOLD, fusion_choice, resolve_mode, select
from archtools.analysis.metrics import (
    DEFAULT_DELTA,
    TraceMetrics,
    flops_curve,
    gate_table,
    polarization,
    survivors,
)
from archtools.analysis.trace import Trace
from archtools.errors import ArchtoolsError
from archtools.io import atomic_write_bytes
from archtools.space.candidates import CANDIDATE_NAMES, FUSION_NAMES, NUM_CANDIDATES
from archtools.space.macro import LAYERS, NUM_LAYERS

FORMATS: Final = {".png": "png", ".svg": "svg", ".pdf": "pdf"}
"""File suffixes and the formats they write."""
MAX_POINTS: Final = 1200
PNG_DPI: Final = 110


def new_figure(width: float, height: float, **margins: float) -> Figure:
    """A figure on its own Agg canvas (no pyplot, no global state).

    Margins (``left``, ``right``, ``bottom``, ``top``, ``wspace``, ``hspace`` as for
    ``subplots_adjust``) are fixed rather than solved by a layout engine, which would cost
    more than the drawing itself.
    """
    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    fig.subplots_adjust(**{"left": 0.07, "right": 0.93, "bottom": 0.1, "top": 0.9, **margins})
    return fig


def figure_bytes(fig: Figure, fmt: str = "png") -> bytes:
    """The figure rendered as ``png``, ``svg`` or ``pdf`` bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=PNG_DPI, metadata=_metadata(fmt))
    return buf.getvalue()


def _metadata(fmt: str) -> dict[str, str | None]:
    # no creation dates: the same trace gives the same file
    if fmt == "png":
        return {"Software": None}
    if fmt == "svg":
        return {"Date": None}
    return {"CreationDate": None}


def save_figure(fig: Figure, path: str | os.PathLike[str]) -> None:
    """Write a figure to ``path`` (PNG, SVG or PDF by suffix) atomically."""
    p = Path(path)
    fmt = FORMATS.get(p.suffix.lower())
    if fmt is None:
        raise ArchtoolsError(
            f"unknown image suffix {p.suffix!r} (expected {', '.join(FORMATS)})", where=str(p)
        )
    atomic_write_bytes(p, figure_bytes(fig, fmt))


def _draw_index(n: int, max_points: int) -> np.ndarray:
    """Rows to draw: at most ``max_points``, evenly spread, first and last included."""
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(np.int64))


def _lines(
    ax: Axes, x: np.ndarray, ys: np.ndarray, colors: Sequence[object], lw: float = 1.0
) -> None:
    """Draw the columns of ``ys`` against ``x`` as one LineCollection (fast for many lines)."""
    segs = np.stack([np.broadcast_to(x[:, None], ys.shape), ys], axis=-1).transpose(1, 0, 2)
    ax.add_collection(LineCollection(list(segs), colors=list(colors), linewidths=lw))


def _palette(n: int, name: str = "tab20") -> list[tuple[float, float, float, float]]:
    from matplotlib import colormaps

    cmap = colormaps[name]
    return [cmap(i % cmap.N) for i in range(n)]


def plot_gates(
    trace: Trace,
    threshold: float = DEFAULT_THRESHOLD,
    *,
    max_points: int = MAX_POINTS,
) -> Figure:
    """Gate trajectories, one small panel per layer and one for the fusion.

    Only the gates the trace holds are drawn and listed in the legend (a restricted search
    logs a few candidates). The threshold is a dashed line; a dot marks each gate's decision
    step (gates that never crossed the threshold are decided from the start and are not
    marked).
    """
    table = gate_table(trace, threshold)
    idx = _draw_index(trace.n_steps, max_points)
    x = trace.steps[idx].astype(np.float64)
    fig = new_figure(16, 13, left=0.04, right=0.99, bottom=0.05, top=0.94, wspace=0.06, hspace=0.28)
    axes = fig.subplots(5, 4, sharex=True, sharey=True).reshape(-1)
    colors = _palette(NUM_CANDIDATES)
    fcolors = _palette(len(FUSION_NAMES), "Dark2")
    for i in range(NUM_LAYERS + 1):
        ax = axes[i]
        fusion = i == NUM_LAYERS
        w = trace.fusion if fusion else trace.weights[:, i, :]
        held = trace.fusion_held if fusion else trace.held[i]  # a restricted search's gates only
        pal = fcolors if fusion else colors
        _lines(ax, x, w[idx][:, held], [pal[j] for j in np.flatnonzero(held)],
               lw=1.2 if fusion else 0.9)
        rows = table[table["layer"] == i]
        moved = rows[rows["decision_step"] > trace.steps[0]]
        for j, r in zip(moved.index - rows.index[0], moved.itertuples(), strict=True):
            k = int(np.searchsorted(trace.steps, r.decision_step))
            ax.plot(
                [r.decision_step],
                [w[k, j]],
                "o",
                ms=3.5,
                color=(fcolors if fusion else colors)[j],
                mec="black",
                mew=0.4,
            )
        ax.axhline(threshold, ls="--", lw=0.8, color="0.3")
        kept = int(rows["kept"].sum())
        title = (
            f"fusion ({FUSION_NAMES[int(np.argmax(w[-1]))]})"
            if fusion
            else f"layer {i} {LAYERS[i].stage}: {kept} kept"
        )
        ax.set_title(title, fontsize=9)
        ax.set_ylim(-0.03, 1.03)
        ax.set_xlim(x[0], max(x[-1], x[0] + 1))
        ax.tick_params(labelsize=7)
    legend_ax = axes[NUM_LAYERS + 1]
    for j in np.flatnonzero(trace.held.any(axis=0)):  # the candidates the trace holds
        legend_ax.plot([], [], color=colors[j], label=CANDIDATE_NAMES[j])
    for j in np.flatnonzero(trace.fusion_held):
        legend_ax.plot([], [], color=fcolors[j], lw=2, label=f"fusion {FUSION_NAMES[j]}")
    legend_ax.legend(loc="center", ncol=2, fontsize=7, frameon=False)
    for ax in axes[NUM_LAYERS + 1 :]:
        ax.set_axis_off()
    fig.suptitle(
        f"{trace.name}: gate weights over steps (threshold {threshold:g}; dots: decision "
        f"steps; {trace.gate} gates)",
        fontsize=11,
    )
    fig.supxlabel("step", fontsize=9)
    return fig


def plot_heatmap(
    trace: Trace, step: int | None = None, threshold: float = DEFAULT_THRESHOLD
) -> Figure:
    """Layer x candidate weights at one step (default the last); selected cells outlined."""
    i = trace.step_index(step)
    mode, _ = resolve_mode(trace)
    w = trace.weights[i]
    sel = select(w, threshold, mode, trace.held)
    fig = new_figure(11, 8.5, left=0.1, right=0.98, bottom=0.06, top=0.95, hspace=0.45)
    ax, fax = fig.subplots(2, 1, height_ratios=[16, 1.6])
    im = ax.imshow(w, vmin=0, vmax=1, cmap="viridis", aspect="auto")
    for r, c in zip(*np.nonzero(sel), strict=True):
        ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, fill=False, ec="red", lw=1.6))
    ax.set_xticks(range(NUM_CANDIDATES), CANDIDATE_NAMES, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(
        range(NUM_LAYERS), [f"{k} {LAYERS[k].stage}" for k in range(NUM_LAYERS)], fontsize=8
    )
    ax.set_xlabel("candidate")
    ax.set_ylabel("layer")
    fig.colorbar(im, ax=[ax, fax], label="weight")  # taken from both: the strip stays aligned
    f = trace.fusion[i][None, :]
    fax.imshow(f, vmin=0, vmax=1, cmap="viridis", aspect="auto")
    fax.add_patch(
        Rectangle(
            (int(fusion_choice(f, trace.fusion_held)[0]) - 0.5, -0.5),
            1,
            1,
            fill=False,
            ec="red",
            lw=1.6,
        )
    )
    fax.set_xticks(range(len(FUSION_NAMES)), FUSION_NAMES, fontsize=8)
    fax.set_yticks([0], ["fusion"], fontsize=8)
    rule = "argmax" if mode == "argmax" else f"weight >= {threshold:g}"
    ax.set_title(
        f"{trace.name}: weights at step {int(trace.steps[i])} (outlined: selected, {rule})"
    )
    return fig


def plot_flops(
    trace: Trace,
    metrics: TraceMetrics | None = None,
    *,
    threshold: float = DEFAULT_THRESHOLD,
    max_points: int = MAX_POINTS,
) -> Figure:
    """Expected GFLOPs over steps with the budget line, the discretised architecture's GFLOPs,
    the logged expected GFLOPs, the steps where the hinge is active (shaded) and eps."""
    curve = metrics.flops if metrics is not None else flops_curve(trace, threshold)
    idx = _draw_index(len(curve), max_points)
    x = curve["step"].to_numpy()[idx]
    fig = new_figure(11, 5.5, left=0.08, right=0.92, bottom=0.1)
    ax = fig.subplots()
    ax.plot(
        x,
        curve["expected_gflops"].to_numpy()[idx],
        color="C0",
        lw=1.6,
        label="expected (supernet, eq. 4)",
    )
    ax.plot(
        x,
        curve["discrete_gflops"].to_numpy()[idx],
        color="C2",
        lw=1.0,
        label="discretised at each step",
    )
    logged = curve["logged_gflops"].to_numpy()
    if np.isfinite(logged).any():
        ax.plot(x, logged[idx], color="C1", lw=1.0, ls=":", label="logged flops_expected")
    budget = trace.info.budget_gflops
    if budget is not None:
        ax.axhline(
            budget,
            color="red",
            lw=1.2,
            ls="--",
            label=f"budget {budget:g} G ({trace.info.budget_source})",
        )
    hinge = curve["hinge_active"].to_numpy()
    if hinge.any():
        # the maximum over each drawn bin [idx[k], idx[k+1]): no active span is lost
        binmax = np.maximum.reduceat(hinge.astype(np.int8), idx) > 0
        ax.fill_between(
            x,
            0,
            1,
            where=binmax,
            transform=ax.get_xaxis_transform(),
            color="red",
            alpha=0.12,
            step="post",
            lw=0,
            label="hinge active",
        )
    ax.set_xlabel("step")
    ax.set_ylabel(f"GFLOPs ({trace.info.convention}, {trace.info.height}x{trace.info.width})")
    ax2 = ax.twinx()
    ax2.semilogy(trace.steps[idx], np.maximum(trace.eps[idx], 1e-12), color="0.5", lw=0.8, ls="-.")
    ax2.set_ylabel("eps (grey, log)", color="0.4")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"{trace.name}: FLOPs over steps")
    return fig


def plot_polarization(
    trace: Trace,
    deltas: Sequence[float] = (0.01, DEFAULT_DELTA, 0.1),
    threshold: float = DEFAULT_THRESHOLD,
    *,
    max_points: int = MAX_POINTS,
) -> Figure:
    """Share of polarised gates over steps (one line per delta), and survivors per layer."""
    idx = _draw_index(trace.n_steps, max_points)
    x = trace.steps[idx]
    fig = new_figure(11, 7.5, top=0.94, bottom=0.08, hspace=0.25)
    ax, bx = fig.subplots(2, 1, sharex=True)
    for k, d in enumerate(deltas):
        pol = polarization(trace, d)
        ax.plot(x, pol["polarized"].to_numpy()[idx], color=f"C{k}", label=f"within {d:g} of 0 or 1")
    ax.set_ylim(0, 1.02)
    ax.set_ylabel("share of the 304 gates")
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(f"{trace.name}: polarisation")
    surv = survivors(trace, threshold).to_numpy()[idx]
    colors = _palette(NUM_LAYERS, "viridis")
    _lines(bx, x.astype(np.float64), surv.astype(np.float64), colors, lw=1.0)
    bx.set_ylim(0, NUM_CANDIDATES + 0.5)
    bx.set_xlim(x[0], max(x[-1], x[0] + 1))
    bx.set_ylabel(f"candidates >= {threshold:g}")
    bx.set_xlabel("step")
    bx.set_title("survivors per layer (dark: layer 0, light: layer 15)", fontsize=9)
    return fig


def plot_sensitivity(trace: Trace, metrics: TraceMetrics) -> Figure:
    """GFLOPs and selected candidates of the discrete architecture against the threshold."""
    s = metrics.sensitivity
    fig = new_figure(8, 4.5, left=0.1, right=0.88, bottom=0.12)
    ax = fig.subplots()
    ax.plot(s["threshold"], s["gflops"], "o-", color="C0", label="GFLOPs")
    if trace.info.budget_gflops is not None:
        ax.axhline(trace.info.budget_gflops, color="red", ls="--", lw=1, label="budget")
    ax.axvline(metrics.threshold, color="0.5", ls=":", lw=1)
    ax.set_xlabel("threshold")
    ax.set_ylabel("GFLOPs of the discrete architecture")
    bx = ax.twinx()
    bx.plot(s["threshold"], s["candidates"], "s--", color="C1", ms=3, label="candidates")
    bx.set_ylabel("selected candidates (all layers)", color="C1")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"{trace.name}: threshold sensitivity at step {int(trace.steps[-1])}")
    return fig


def plot_frequency(freq: pd.DataFrame, title: str = "selection frequency") -> Figure:
    """A (16 x 19) selection-frequency table as a heatmap, each cell labelled in percent."""
    fig = new_figure(11, 7, left=0.09, right=1.0, bottom=0.14, top=0.95)
    ax = fig.subplots()
    v = freq.to_numpy(dtype=float)
    im = ax.imshow(v, vmin=0, vmax=1, cmap="Blues", aspect="auto")
    for r, c in zip(*np.nonzero(v), strict=True):
        ax.text(
            c,
            r,
            f"{v[r, c]:.0%}",
            ha="center",
            va="center",
            fontsize=6,
            color="white" if v[r, c] > 0.6 else "black",
        )
    ax.set_xticks(range(v.shape[1]), list(freq.columns), rotation=60, ha="right", fontsize=8)
    ax.set_yticks(
        range(v.shape[0]), [f"{k} {LAYERS[k].stage}" for k in range(v.shape[0])], fontsize=8
    )
    fig.colorbar(im, ax=ax, label="share of inputs")
    ax.set_title(title)
    return fig
