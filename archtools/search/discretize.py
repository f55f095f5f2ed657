"""Reading a discrete architecture off the supernet's weights (the trainer's own rule).

- Threshold gates (polarized, scaled sigmoid): every held candidate whose weight is
  ``>= threshold`` (default 0.5) is kept; a layer left empty keeps its largest-weight candidate.
- Softmax (DARTS): each layer keeps its argmax.
- Fusion: the argmax of its probabilities (over the held fusions).

Ties go to the lower canonical index. The result is an :class:`~archtools.spec.ArchSpec` with
the provenance in ``meta``.

With a budget, the thresholded architecture is then fitted to it (``fit: budget``, the
default; :func:`archtools.budget.fit.fit_to_budget`, exact with the analytic tables): the
spec is the fitted one and ``meta["fit"]`` holds the expected, thresholded and fitted GFLOPs
side by side with their gaps to the budget (:class:`Discretization`); with a latency budget
(:class:`~archtools.budget.latency.LatencyBudget`), the same in ms against its table.

Example:
    >>> import numpy as np
    >>> w = np.zeros((16, 19)); w[:, 0] = 0.9; w[:, 18] = 0.6; w[3] = 0.2; w[3, 5] = 0.3
    >>> held = np.ones((16, 19), bool)
    >>> arch = discretize(w, np.array([0.1, 0.6, 0.2, 0.1]), held, selection="threshold")
    >>> arch.layer_names(0), arch.layer_names(3), arch.fusion_name
    (('k3_e1_g3', 'skip'), ('k3_e6_g5',), 'dilated')
    >>> discretize(w, np.ones(4), held, selection="argmax").layer_names(0)
    ('k3_e1_g3',)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from archtools.analysis.final import Decision, SelectionInputs, decide, fit_summary
from archtools.budget.fit import BudgetFit
from archtools.budget.latency import LatencyBudget
from archtools.errors import ArchtoolsError
from archtools.flops import DEFAULT_CONVENTION, space_costs
from archtools.space.arch import Arch
from archtools.space.candidates import NUM_CANDIDATES, NUM_FUSIONS
from archtools.space.macro import NUM_LAYERS
from archtools.space.selection import (
    DEFAULT_THRESHOLD,
    Selection,
    fusion_choice,
    mask_ints,
    select,
)
from archtools.spec import ArchSpec


def discretize(
    weights: np.ndarray,
    fusion_probs: np.ndarray,
    held: np.ndarray,
    fusion_held: np.ndarray | None = None,
    *,
    selection: Selection,
    threshold: float = DEFAULT_THRESHOLD,
) -> Arch:
    """The discrete architecture of (16, 19) candidate weights and (4,) fusion probabilities.

    The rule is :func:`archtools.space.selection.select` (shared with the analysis).

    Args:
        weights: candidate weights (gate values or softmax probabilities).
        fusion_probs: fusion probabilities.
        held: (16, 19) bool, candidates the supernet holds (others are never selected).
        fusion_held: (4,) bool, fusions held (default all).
        selection: ``threshold`` or ``argmax``.
        threshold: the keep threshold of ``threshold`` selection.
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (NUM_LAYERS, NUM_CANDIDATES) or held.shape != w.shape:
        raise ArchtoolsError(f"expected ({NUM_LAYERS}, {NUM_CANDIDATES}) weights, got {w.shape}")
    fh = np.ones(NUM_FUSIONS, bool) if fusion_held is None else np.asarray(fusion_held, bool)
    sel = select(w, threshold, selection, np.asarray(held, dtype=bool))
    fusion = int(fusion_choice(np.asarray(fusion_probs, dtype=np.float64), fh))
    return Arch(tuple(mask_ints(sel)), fusion)


@dataclass(frozen=True)
class Discretization:
    """A supernet's discretisation: the (fitted) spec and its FLOPs against the budget.

    Attributes:
        spec: the spec (fitted when ``fit`` is not None; ``meta["fit"]`` = :meth:`as_dict`).
        expected_gflops: the expected GFLOPs of the weights (fusion at its probabilities).
        fit: the fit (None without a budget; in ns with a latency budget).
        inputs: what it was decided from (``final_selection.json`` of a finished search).
        decision: the decision (:func:`~archtools.analysis.final.decide`).
    """

    spec: ArchSpec
    expected_gflops: float
    fit: BudgetFit | None
    inputs: SelectionInputs | None = None
    decision: Decision | None = None

    def as_dict(self) -> dict[str, Any]:
        """Expected, thresholded and fitted GFLOPs (ms with a latency budget) side by side,
        gaps relative to the budget."""
        if self.decision is not None:
            return self.decision.summary()
        return fit_summary(self.expected_gflops, self.fit)


def supernet_discretization(
    supernet: Any,
    *,
    height: int,
    width: int,
    threshold: float = DEFAULT_THRESHOLD,
    name: str = "search",
    meta: dict[str, Any] | None = None,
    fit: str | None = None,
    budget_gflops: float | None = None,
    convention: str = DEFAULT_CONVENTION,
    latency: LatencyBudget | None = None,
) -> Discretization:
    """The discretisation of a :class:`~archtools.nn.supernet.Supernet`, fitted to the budget.

    Args:
        supernet: the supernet.
        height, width: the search resolution.
        threshold: the keep threshold of threshold gates.
        name: the spec's name.
        meta: provenance; ``gate``, ``selection``, ``threshold`` and ``fit`` are added.
        fit: ``budget``, ``fill`` or ``none`` (default: ``budget`` when there is a budget).
        budget_gflops: the budget (default: ``meta["budget_gflops"]``, if any).
        convention: the FLOPs convention of the budget.
        latency: a latency budget instead (the fit against its table; ``meta["budget_ms"]``).
    """
    import torch

    with torch.no_grad():
        w = supernet.candidate_weights().detach().float().cpu().numpy()
        p = supernet.fusion_probs().detach().float().cpu().numpy()
    gate = supernet.gate
    info = {"gate": gate.name, "selection": gate.selection, "threshold": threshold, **(meta or {})}
    budget = budget_gflops if budget_gflops is not None else info.get("budget_gflops")
    if latency is not None:
        budget = None  # the latency budget is the one fitted to
    inputs = SelectionInputs(
        w.astype(np.float64),  # the float32 values, exactly
        p.astype(np.float64),
        supernet.mask.cpu().numpy().astype(bool),
        supernet.fusion_mask.cpu().numpy().astype(bool),
        selection=gate.selection,
        threshold=threshold,
        step=int(info.get("step", 0)),
        fit=fit,
        budget_gflops=None if budget is None else float(budget),
        convention=convention,
        budget_ms=None if latency is None else latency.budget_ms,
        latency_table=None if latency is None else latency.table.source,
    )
    made = decide(inputs, height, width, supernet.keypoints, latency)
    if made.fit is not None:
        info["fit"] = made.summary()
    if latency is not None:
        info["budget_ms"] = latency.budget_ms
    spec = ArchSpec.from_arch(
        made.arch, name=name, height=height, width=width, keypoints=supernet.keypoints, meta=info
    )
    return Discretization(spec, made.expected_gflops, made.fit, inputs, made)


def supernet_spec(
    supernet: Any,
    *,
    height: int,
    width: int,
    threshold: float = DEFAULT_THRESHOLD,
    name: str = "search",
    meta: dict[str, Any] | None = None,
    fit: str | None = None,
    budget_gflops: float | None = None,
    convention: str = DEFAULT_CONVENTION,
) -> ArchSpec:
    """The spec of :func:`supernet_discretization` (fitted when there is a budget)."""
    spec = supernet_discretization(
        supernet,
        height=height,
        width=width,
        threshold=threshold,
        name=name,
        meta=meta,
        fit=fit,
        budget_gflops=budget_gflops,
        convention=convention,
    ).spec
    return spec


def run_fields(spec: ArchSpec, cfg: Any) -> dict[str, Any]:
    """``run.json``'s ``objective`` and ``discretization`` of a search's final spec and config.

    Args:
        spec: the spec :func:`supernet_spec` returned (its ``meta["fit"]`` is read).
        cfg: the resolved :class:`~archtools.search.config.SearchConfig`.
    """
    from archtools.search.objective import objective_summary

    costs = space_costs(cfg.height, cfg.width, cfg.keypoints, cfg.convention)
    objective = objective_summary(
        costs, float(cfg.budget_gflops), cfg.flops_unit, cfg.lambda_start, cfg.lambda_end,
        cfg.lambda_schedule,
    )
    disc = {k: v for k, v in spec.meta.get("fit", {}).items() if k != "moves"}
    return {"objective": objective, "discretization": disc}
