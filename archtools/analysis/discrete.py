"""From gate weights to a discrete architecture spec (SPEC section 7).

The rule (chosen in the foundation issue): a candidate is kept when its weight is at least the
threshold; a layer left empty keeps its largest-weight candidate; the fusion is the argmax of
its probabilities. DARTS traces (softmax gates) keep the argmax of each layer instead, as the
DARTS paper does: in ``auto`` mode the rule is the gate kind's
(:func:`~archtools.space.selection.selection_of`), the kind read from the run's config when it
names the gate, else detected (every layer's weights sum to 1 at every step: softmax); either
rule can be forced with ``mode``.

:func:`select` (from :mod:`archtools.space.selection`, the one home of the rule, shared with
the trainer) applies it to any stack of weights, (..., 16, 19), so the FLOPs curve of a whole
trace and the threshold sweep use the same code as :func:`discretize`.

Example (two logged steps at once; in the second every weight is below the threshold, so
each layer keeps its largest):
    >>> import numpy as np
    >>> w = np.zeros((2, 16, 19)); w[0, :, 3:5] = 0.7; w[1, :, 3] = 0.3; w[1, :, 4] = 0.2
    >>> select(w, check_threshold(0.5), "threshold").sum(axis=(1, 2)).tolist()
    [32, 16]
"""

from __future__ import annotations

from importlib import metadata
from typing import Any, Final

import numpy as np

from archtools.analysis.costs import GFLOP, discrete_flops, expected_gflops
from archtools.analysis.final import FINAL_SELECTION_NAME, SelectionInputs, decide, read_selection
from archtools.analysis.trace import Trace
from archtools.budget.latency import LatencyBudget
from archtools.errors import ArchtoolsError, unknown_name
from archtools.space.arch import Arch
from archtools.space.selection import (
    DEFAULT_THRESHOLD,
    GATE_RULES,
    fusion_choice,
    gate_kind,
    gate_name,
    mask_ints,
    select,
)
from archtools.spec import ArchSpec, load_spec

__all__ = [
    "DEFAULT_THRESHOLD",
    "MODES",
    "check_threshold",
    "discretize",
    "discretize_final",
    "fusion_choice",
    "resolve_mode",
    "select",
]

MODES: Final = ("auto", "threshold", "argmax")
"""Discretisation modes: ``auto`` picks the gate kind's rule (``threshold`` when it is unknown)."""


def check_threshold(threshold: float) -> float:
    """Validate a threshold (0 < t <= 1)."""
    t = float(threshold)
    if not 0.0 < t <= 1.0:
        raise ArchtoolsError(f"threshold must be in (0, 1], got {threshold!r}", where="--threshold")
    return t


def resolve_mode(trace: Trace, mode: str = "auto", gate: str | None = None) -> tuple[str, str]:
    """(mode, why) for a trace: the explicit mode, else the rule of its gate kind.

    Example:
        >>> from archtools.analysis.synth import synth_trace
        >>> resolve_mode(synth_trace(steps=2, height=64, width=64), gate="darts")
        ('argmax', 'softmax (DARTS) gates, given: argmax per layer')
    """
    if mode not in MODES:
        raise unknown_name("mode", mode, MODES)
    kind = gate_kind(trace.gate) if gate is None else gate_name(gate, where="--gate")
    if mode != "auto":
        return mode, "requested"
    src = "given" if gate else trace.info.gate_source
    rule = GATE_RULES.get(kind)
    if rule is not None and rule.selection == "argmax":
        return "argmax", f"{kind} ({rule.method}) gates, {src}: argmax per layer"
    return (
        "threshold",
        f"{kind} gates, {src}: weight >= threshold, an empty layer keeps its largest",
    )


def _version() -> str:
    try:
        return metadata.version("archtools")
    except metadata.PackageNotFoundError:  # pragma: no cover - archtools is installed in the venv
        return "unknown"


def discretize(
    trace: Trace,
    threshold: float = DEFAULT_THRESHOLD,
    step: int | None = None,
    *,
    mode: str = "auto",
    gate: str | None = None,
    name: str | None = None,
) -> ArchSpec:
    """The discrete architecture of a trace at one step, as a spec with its provenance.

    Args:
        trace: the trace.
        threshold: keep candidates whose weight is >= this (threshold mode).
        step: a logged step (default: the last).
        mode: ``auto``, ``threshold`` or ``argmax``.
        gate: override the trace's gate kind (``polarized``, ``softmax``, ``sigmoid``).
        name: the spec's name (default: ``<run>-step<S>``).

    Returns:
        The spec, at the trace's resolution and K; ``meta`` records the run, step, epoch,
        threshold, mode, gate, budget, the layers that fell back to their largest candidate,
        and the discrete and expected GFLOPs at that step.

    Example:
        >>> from archtools.analysis.synth import synth_trace
        >>> s = discretize(synth_trace(steps=50, height=64, width=64), 0.5)
        >>> s.name, s.meta["step"], s.meta["mode"], s.input.height
        ('synthetic-step49', 49, 'threshold', 64)
    """
    t = check_threshold(threshold)
    m, why = resolve_mode(trace, mode, gate)
    i = trace.step_index(step)
    w = trace.weights[i]
    sel = select(w, t, m, trace.held)
    fuse = int(fusion_choice(trace.fusion[i], trace.fusion_held))
    info = trace.info
    arch = Arch(tuple(mask_ints(sel)), fuse)
    costs = trace.costs()
    fallback = [] if m == "argmax" else [int(k) for k in np.flatnonzero(~(w >= t).any(axis=1))]
    meta: dict[str, Any] = {
        "generator": "archtools.analysis.discrete.discretize",
        "archtools_version": _version(),
        "run": str(info.run_dir) if info.run_dir else None,
        "step": int(trace.steps[i]),
        "epoch": int(trace.epochs[i]),
        "threshold": t if m == "threshold" else None,
        "mode": m,
        "mode_reason": why,
        "gate": trace.gate if gate is None else gate_name(gate),
        "empty_layers_kept_largest": fallback,
        "fusion_probabilities": [round(float(p), 6) for p in trace.fusion[i]],
        "budget_gflops": info.budget_gflops,
        "budget_source": info.budget_source,
        "convention": costs.convention,
        "gflops": float(discrete_flops(costs, sel[None], np.array([fuse]))[0]) / GFLOP,
        "expected_gflops": float(expected_gflops(costs, w[None], trace.fusion[i][None])[0]),
        "resolution_source": info.resolution_source,
    }
    return ArchSpec.from_arch(
        arch,
        name=name or f"{trace.name}-step{int(trace.steps[i])}",
        height=info.height,
        width=info.width,
        keypoints=info.keypoints,
        meta=meta,
    )


def discretize_final(trace: Trace, inputs: SelectionInputs, *, name: str | None = None) -> ArchSpec:
    """The run's final architecture, decided again from its recorded inputs (the trainer's
    ``final_selection.json``, :mod:`archtools.analysis.final`): ``final_spec.json``'s.

    Args:
        trace: the run's trace (its resolution, K and provenance).
        inputs: the final selection's inputs.
        name: the spec's name (default: ``final_spec.json``'s, else ``<run>-final``).

    Returns:
        The fitted spec; ``meta`` as :func:`discretize`'s, with ``fit`` beside it (in ms, with
        ``budget_ms``, for a latency-budgeted search: the fit against its latency table).

    Raises:
        ArchtoolsError: a latency-budgeted search whose table is missing or unreadable.
    """
    info = trace.info
    made = decide(inputs, info.height, info.width, info.keypoints)
    costs = trace.costs()
    sel = np.array([[bool(m >> c & 1) for c in range(trace.held.shape[1])]
                    for m in made.arch.masks])  # fmt: skip
    meta: dict[str, Any] = {
        "generator": "archtools.analysis.discrete.discretize_final",
        "archtools_version": _version(),
        "run": str(info.run_dir) if info.run_dir else None,
        "step": inputs.step,
        "threshold": inputs.threshold if inputs.selection == "threshold" else None,
        "mode": inputs.selection,
        "mode_reason": "the trainer's rule: "
        + (
            "weight >= threshold, an empty layer keeps its largest"
            if inputs.selection == "threshold"
            else "argmax per layer"
        ),
        "source": FINAL_SELECTION_NAME,
        "gate": trace.gate,
        "fusion_probabilities": [round(float(p), 6) for p in inputs.fusion_probs],
        "budget_gflops": inputs.budget_gflops,
        "budget_source": FINAL_SELECTION_NAME,
        "convention": costs.convention,
        "gflops": float(discrete_flops(costs, sel[None], np.array([made.arch.fusion]))[0]) / GFLOP,
        "expected_gflops": made.expected_gflops,
        "resolution_source": info.resolution_source,
    }
    if inputs.budget_ms is not None:
        meta["budget_ms"] = inputs.budget_ms
    if made.fit is not None:
        meta["fit"] = made.summary()
    if name is None:  # the trainer's spec's name, when it is there
        final = info.final_spec_path
        name = load_spec(final).name if final is not None else f"{trace.name}-final"
    return ArchSpec.from_arch(
        made.arch,
        name=name,
        height=info.height,
        width=info.width,
        keypoints=info.keypoints,
        meta=meta,
    )


def trace_latency_budget(trace: Trace) -> LatencyBudget | None:
    """The latency budget a search ran under, None for a FLOPs-budgeted one.

    The budget is the config's ``budget_ms``; the table, the path ``final_selection.json``
    recorded (absolute), else the config's ``latency_table`` as typed.

    Raises:
        ArchtoolsError: ``budget_ms`` without a table, or a table missing or unreadable.
    """
    cfg = trace.info.config
    ms = cfg.get("budget_ms")
    if ms is None:
        return None
    path = None
    if trace.info.run_dir is not None:
        sel = read_selection(trace.info.run_dir)
        path = sel.latency_table if sel is not None else None
    path = path or cfg.get("latency_table")
    where = str(trace.info.config_path or "the run's config")
    if not isinstance(path, str) or not path:
        raise ArchtoolsError("budget_ms without a latency_table", f"{where}: latency_table")
    info = trace.info
    return LatencyBudget.recorded(path, float(ms), info.height, info.width, info.keypoints, where)


def fit_step_to_latency(
    spec: ArchSpec, trace: Trace, index: int, latency: LatencyBudget, mode: str
) -> ArchSpec:
    """A trace step's discretised ``spec`` fitted to the search's latency budget.

    The fit of :meth:`LatencyBudget.fit` on the step's weights; ``meta["fit"]`` in ms
    (:meth:`LatencyBudget.summary`) and ``meta["budget_ms"]``, as the trainer's final spec has.
    """
    w, p = trace.weights[index], trace.fusion[index]
    fit = latency.fit(spec.to_arch(), w, p, trace.held, trace.fusion_held, mode,
                      keep_one=spec.meta.get("mode") == "argmax")  # fmt: skip
    meta = {**spec.meta, "fit": latency.summary(latency.expected_ms(w, p), fit),
            "budget_ms": latency.budget_ms}  # fmt: skip
    return ArchSpec.from_arch(fit.arch, name=spec.name, height=spec.input.height,
                              width=spec.input.width, keypoints=spec.keypoints,
                              meta=meta)  # fmt: skip
