"""Plot fixes of issue 20 (finding 10), each read back from the drawn figure."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle
from matplotlib.transforms import Bbox

from archtools.analysis.archplot import plot_arch
from archtools.analysis.discrete import discretize
from archtools.analysis.plots import plot_gates, plot_heatmap
from archtools.analysis.synth import synth_frames, synth_trace
from archtools.analysis.trace import Trace
from archtools.space.candidates import CANDIDATE_NAMES, FUSION_NAMES

RES = 64


@pytest.fixture(scope="module")
def trace() -> Trace:
    return synth_trace(steps=60, height=RES, width=RES, seed=2)


def _canvas(fig: Figure) -> Bbox:
    fig.canvas.draw()
    return Bbox.from_bounds(0, 0, *fig.canvas.get_width_height())


def _inside(inner: Bbox, outer: Bbox) -> bool:
    return bool(inner.x0 >= outer.x0 - 0.5 and inner.x1 <= outer.x1 + 0.5
                and inner.y0 >= outer.y0 - 0.5 and inner.y1 <= outer.y1 + 0.5)


def _luminance(c: Any) -> float:
    lin = [x / 12.92 if x <= 0.04045 else ((x + 0.055) / 1.055) ** 2.4 for x in to_rgb(c)]
    return 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2]


def _contrast(a: Any, b: Any) -> float:
    la, lb = sorted((_luminance(a), _luminance(b)), reverse=True)
    return (la + 0.05) / (lb + 0.05)


def test_arch_colorbar_has_a_label_and_unclipped_ticks(trace: Trace) -> None:
    fig = plot_arch(discretize(trace))
    canvas = _canvas(fig)
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    (cax,) = [a for a in fig.axes if a is not fig.axes[0]]
    lo, hi = sorted(cax.get_ylim())
    labels = [t for t in [*cax.get_yticklabels(), *cax.yaxis.get_minorticklabels()]
              if t.get_text() and lo <= t.get_position()[1] <= hi]  # the ones drawn
    assert labels
    for t in labels:
        assert _inside(t.get_window_extent(renderer), canvas), t.get_text()
    label = cax.yaxis.label
    assert "MFLOPs" in label.get_text()
    assert _inside(label.get_window_extent(renderer), canvas)


def test_arch_box_labels_contrast_with_their_box(trace: Trace) -> None:
    fig = plot_arch(discretize(trace))
    ax = fig.axes[0]
    boxes = {(round(p.get_x() + p.get_width() / 2, 6), round(p.get_y() + p.get_height() / 2, 6)):
             p.get_facecolor() for p in ax.patches if isinstance(p, Rectangle)}
    checked = 0
    for t in ax.texts:
        key = (round(t.get_position()[0], 6), round(t.get_position()[1], 6))
        if key in boxes:
            # WCAG AA for text: 4.5; the better of black and white always reaches it
            assert _contrast(t.get_color(), boxes[key]) >= 4.5, (t.get_text(), boxes[key])
            checked += 1
    assert checked > 20  # every block of the architecture, and stem, fusion, head


def test_heatmap_fusion_strip_no_wider_than_the_map(trace: Trace) -> None:
    fig = plot_heatmap(trace)
    _canvas(fig)
    ax, fax = fig.axes[0], fig.axes[1]
    main, strip = ax.get_position(), fax.get_position()
    assert strip.width <= main.width + 1e-9
    assert strip.x0 == pytest.approx(main.x0)


def test_gate_legend_lists_only_the_candidates_present() -> None:
    kept = ["k3_e1_g3", "k5_e3_g5", "k7_e6_g5", "skip"]
    g, s = synth_frames(steps=40, height=RES, width=RES, seed=1)
    names = g["candidate"].astype(str)
    g = g[names.isin(kept) | names.isin(FUSION_NAMES)].reset_index(drop=True)
    t = Trace.from_frames(g, s, resolution=(RES, RES))
    fig = plot_gates(t)
    legends = [a.get_legend() for a in fig.axes if a.get_legend() is not None]
    (legend,) = legends
    got = [x.get_text() for x in legend.get_texts()]
    assert got == [n for n in CANDIDATE_NAMES if n in kept] + [f"fusion {f}" for f in FUSION_NAMES]
    # each layer's panel draws the held candidates only (no flat line at 0 for the others)
    first = fig.axes[0]
    (lines,) = [c for c in first.collections if hasattr(c, "get_segments")]
    assert len(lines.get_segments()) == len(kept)


def test_histogram_budget_labels_do_not_cross_the_curve(monkeypatch: pytest.MonkeyPatch) -> None:
    from archtools.budget.dist import flops_distribution
    from archtools.budget.report import histogram_png
    from archtools.flops import GFLOP

    drawn: list[Figure] = []
    save = Figure.savefig

    def keep(self: Figure, *args: Any, **kwargs: Any) -> None:  # the real savefig, recorded
        drawn.append(self)
        save(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    # 64 x 64 and 256 x 256's budgets of 0.3, 0.6, 1.2 GFLOPs scaled by pixel count: the same
    # curve up to the FLOPs axis's unit, in a tenth of the time of the exact distribution at 256
    budgets = [b * GFLOP / 16 for b in (0.3, 0.6, 1.2)]
    dist = flops_distribution(None, 64, 64, 9, budgets=budgets)
    png = histogram_png(dist, budgets, 100)
    assert png.startswith(b"\x89PNG")
    (fig,) = drawn
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)  # pyplot closed it; draw it again as it was saved
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    ax = fig.axes[0]
    (curve,) = [x for x in ax.get_lines() if x.get_drawstyle().startswith("steps")]
    xy = curve.get_xydata()
    xy = xy[np.isfinite(xy).all(axis=1)]
    corners = np.concatenate([xy, np.column_stack([xy[1:, 0], xy[:-1, 1]])])  # steps-post
    pts = ax.transData.transform(corners)
    boxes = [t.get_window_extent(renderer) for t in ax.texts if t.get_text().strip()]
    if ax.get_legend() is not None:
        boxes.append(ax.get_legend().get_window_extent(renderer))
    assert boxes, "the budgets are labelled"
    for b in boxes:
        hit = (pts[:, 0] >= b.x0) & (pts[:, 0] <= b.x1) & (pts[:, 1] >= b.y0) & (pts[:, 1] <= b.y1)
        assert not hit.any(), b
    assert isinstance(curve, Line2D)
