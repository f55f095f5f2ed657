"""A drawing of one discrete architecture, in the spirit of the paper's figure 3.

Layers run left to right (stem, the 16 searchable layers grouped by stage, fusion, head); each
layer's selected blocks are stacked in its column, coloured by their FLOPs (log scale, the
colour bar in MFLOPs; labels black or white by the box's luminance) and widened with them; a
circle under each column is the layer's sum; curved arrows carry the four fusion taps (the last
layers of S1, S2, S4 and S6) into the fusion.

Example:
    >>> from archtools.spec import spec_from_id
    >>> s = spec_from_id("fpgnas-v1:2:" + ".".join(["40001"] * 16), height=64, width=64)
    >>> fig = plot_arch(s)
    >>> fig.axes[0].get_title().startswith("unnamed")
    True
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.patches import Circle, FancyArrowPatch, Rectangle

from archtools.analysis.plots import new_figure
from archtools.flops import DEFAULT_CONVENTION, arch_cost
from archtools.space.candidates import get_candidate
from archtools.space.macro import FUSION_TAPS, LAYERS, NUM_LAYERS, STAGES
from archtools.spec import ArchSpec

BOX_H = 0.8
COL = 1.0


def _short(name: str) -> str:
    c = get_candidate(name)
    return "skip" if c.is_skip else f"k{c.kernel} e{c.expansion}\ng{c.ghost_kernel}"


def _flops(f: float) -> str:
    return f"{f / 1e9:.3g}G" if f >= 1e9 else f"{f / 1e6:.3g}M"


def text_color(fill: Any) -> str:
    """Black or white, whichever contrasts more with ``fill`` (WCAG relative luminance).

    Example:
        >>> text_color("#800026"), text_color("#ffffcc"), text_color("white")
        ('white', 'black', 'black')
    """
    from matplotlib.colors import to_rgb

    lin = [c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4 for c in to_rgb(fill)]
    lum = 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2]
    # contrast (L1 + 0.05) / (L2 + 0.05): white wins below L = sqrt(1.05 * 0.05) - 0.05
    return "white" if lum < (1.05 * 0.05) ** 0.5 - 0.05 else "black"


def _box(
    ax: Axes, x: float, y: float, w: float, h: float, color: object, text: str, fs: float = 6.5
) -> None:
    ax.add_patch(Rectangle((x - w / 2, y - h / 2), w, h, fc=color, ec="0.25", lw=0.6))
    ax.text(x, y, text, ha="center", va="center", fontsize=fs, color=text_color(color))


def _arrow(
    ax: Axes,
    a: tuple[float, float],
    b: tuple[float, float],
    rad: float = 0.0,
    color: str = "0.35",
) -> None:
    ax.add_patch(
        FancyArrowPatch(
            a,
            b,
            arrowstyle="-|>",
            mutation_scale=8,
            lw=0.8,
            color=color,
            connectionstyle=f"arc3,rad={rad}",
            shrinkA=4,
            shrinkB=4,
        )
    )


def plot_arch(spec: ArchSpec, convention: str = DEFAULT_CONVENTION) -> Figure:
    """Draw a discrete architecture: stacked blocks per layer, coloured by FLOPs, the fusion."""
    from matplotlib import colormaps

    h, w, k = spec.input.height, spec.input.width, spec.keypoints
    cost = arch_cost(spec.to_arch(), h, w, k, convention)
    by_layer = cost.by_layer()
    tallest = max(len(x) for x in spec.layers)
    flops = [f for layer in by_layer for f in layer.values() if f > 0]
    lo, hi = (min(flops), max(flops)) if flops else (1, 10)
    norm = LogNorm(vmin=lo / 1e6, vmax=max(hi, lo * 1.01) / 1e6)
    cmap = colormaps["YlOrRd"]
    fig = new_figure(17, 2.8 + 0.5 * tallest, left=0.01, right=0.93, bottom=0.01, top=0.92)
    ax = fig.subplots()
    xs = {i: 1.5 + i * COL for i in range(NUM_LAYERS)}
    base = -0.9  # the row of the layer sums
    # stage bands
    for s_i, st in enumerate(STAGES):
        idx = [lay.index for lay in LAYERS if lay.stage == st.name]
        x0, x1 = xs[idx[0]] - COL / 2, xs[idx[-1]] + COL / 2
        ax.axvspan(x0, x1, color="0.93" if s_i % 2 else "0.97", zorder=0)
        ax.text((x0 + x1) / 2, tallest + 0.75, st.name, ha="center", fontsize=9, weight="bold")
    _box(ax, 0.0, base, 0.9, 0.6, "0.85", "stem\n3x3 s2", 7)
    prev = (0.0, base)
    for i in range(NUM_LAYERS):
        x = xs[i]
        names = list(by_layer[i])
        for j, name in enumerate(names):
            f = by_layer[i][name]
            width = 0.45 + 0.45 * (np.log(max(f, lo)) - np.log(lo)) / max(
                np.log(hi) - np.log(lo), 1e-9
            )
            color = cmap(norm(max(f, lo) / 1e6)) if f > 0 else "white"
            _box(ax, x, j + 0.9, width * COL, BOX_H, color, _short(name))
        ax.add_patch(Circle((x, base), 0.17, fc="white", ec="0.25", lw=0.8, zorder=3))
        ax.text(x, base, "+", ha="center", va="center", fontsize=8, zorder=4)
        ax.text(
            x,
            base + 0.22,
            f"L{i} {_flops(cost.layer_flops(i))}",
            ha="center",
            va="bottom",
            fontsize=6,
        )
        _arrow(ax, prev, (x, base))
        prev = (x, base)
    fx = xs[NUM_LAYERS - 1] + 1.9
    fy = base - 1.6
    _box(
        ax, fx, fy, 1.3, 1.0, "#9ecae1", f"fusion\n{spec.fusion}\n{_flops(cost.fusion_flops)}", 7.5
    )
    for t_i, tap in enumerate(FUSION_TAPS):
        # the taps run under the row of sums, into the fusion's left side
        _arrow(
            ax, (xs[tap], base - 0.2), (fx - 0.65, fy - 0.3 + 0.2 * t_i), rad=0.05, color="#3182bd"
        )
    hx = fx + 1.7
    _box(ax, hx, fy, 1.1, 0.9, "0.85", f"head\nK={k}\n{_flops(cost.costs.head_flops)}", 7.5)
    _arrow(ax, (fx + 0.65, fy), (hx - 0.55, fy))
    ax.set_xlim(-0.8, hx + 0.9)
    ax.set_ylim(fy - 1.3, tallest + 1.3)
    ax.set_axis_off()
    sm = ScalarMappable(norm=norm, cmap=cmap)
    # its own axes in the right margin, which leaves room for the tick labels and the label
    cax = fig.add_axes((0.94, 0.12, 0.008, 0.7))
    fig.colorbar(sm, cax=cax, label=f"block MFLOPs ({cost.convention})")
    ax.set_title(
        f"{spec.name}: {cost.total_flops / 1e9:.4g} GFLOPs, {cost.total_params / 1e6:.3g} M params "
        f"at {h}x{w}, K={k} ({cost.convention})\n{spec.compact_id()}",
        fontsize=9,
    )
    return fig
