"""A latency budget for the search: the hinge on expected latency and the fit against a table.

With ``budget_ms`` and ``latency_table`` (a table of :mod:`archtools.flops.latency_table`,
measured at the search resolution), the architecture step's hinge is on the expected latency
``sum_li w_li T_li + sum_k p_k T_k + T_fixed`` (the ProxylessNAS form; the same
:func:`~archtools.flops.expected_flops` code fed the table's cost arrays, in seconds), and the
thresholded architecture is fitted to the budget by the same
:func:`~archtools.budget.fit.fit_to_budget` against the table. ``run.json`` and the final spec's
``meta["fit"]`` then show expected, thresholded and fitted milliseconds.

Example:
    >>> import numpy as np
    >>> from archtools.flops.latency_table import LatencyTable
    >>> lb = LatencyBudget(LatencyTable.synthetic(64, 64, 9), budget_ms=5.0)
    >>> w = np.full((16, 19), 0.9); p = np.array([0.25] * 4)
    >>> lb.expected_ms(w, p) > 5.0
    True
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any

import numpy as np

from archtools.budget.fit import BudgetFit, fit_to_budget
from archtools.errors import ArchtoolsError
from archtools.flops import expected_flops
from archtools.flops.latency_table import NS_PER_MS, LatencyCosts, LatencyTable
from archtools.flops.machine import machine_info, machine_line
from archtools.space.arch import Arch


@dataclass(frozen=True)
class LatencyBudget:
    """A latency table and a budget in milliseconds."""

    table: LatencyTable
    budget_ms: float

    @classmethod
    def from_config(cls, cfg: Any) -> LatencyBudget | None:
        """The config's latency budget (None without one); the table checked against the run.

        Raises:
            ArchtoolsError: only one of ``budget_ms`` and ``latency_table``, or a table of
                another resolution or keypoint count.
        """
        ms, path = getattr(cfg, "budget_ms", None), getattr(cfg, "latency_table", None)
        if ms is None and path is None:
            return None
        if ms is None or path is None:
            raise ArchtoolsError(
                "a latency budget needs both budget_ms (--budget-ms) and latency_table "
                "(--latency-table)", "budget_ms" if ms is None else "latency_table",
            )  # fmt: skip
        table = LatencyTable.load(str(path))
        table.check_resolution(cfg.height, cfg.width, cfg.keypoints)
        table.check_machine(machine_info(table.backend, table.threads))
        return cls(table, float(ms))

    @cached_property
    def costs(self) -> LatencyCosts:
        """The table as a cost table (integer ns)."""
        return self.table.to_costs()

    @property
    def budget_s(self) -> float:
        """The budget in the unit of :meth:`term`'s output (seconds: ns / 1e9)."""
        return self.budget_ms / 1e3

    def term(self, weights: Any, fusion_weights: Any) -> Any:
        """Expected latency in seconds (numpy or torch, differentiable as the FLOPs term)."""
        if hasattr(weights, "double"):
            weights, fusion_weights = weights.double(), fusion_weights.double()
        return expected_flops(self.costs, weights, fusion_weights) / 1e9

    def expected_ms(self, weights: Any, fusion_weights: Any) -> float:
        """Expected latency in ms of real-valued weights."""
        return float(self.term(weights, fusion_weights)) * 1e3

    def fit(
        self,
        arch: Arch,
        weights: np.ndarray,
        fusion_probs: np.ndarray,
        held: np.ndarray | None = None,
        fusion_held: np.ndarray | None = None,
        mode: str = "budget",
        keep_one: bool = False,
    ) -> BudgetFit:
        """:func:`fit_to_budget` of ``arch`` against the table (budget rounded down to 1 ns)."""
        budget_ns = int(np.floor(self.budget_ms * NS_PER_MS))
        return fit_to_budget(
            arch, weights, fusion_probs, budget_ns, self.costs,
            held=held, fusion_held=fusion_held, mode=mode, keep_one=keep_one,
        )  # fmt: skip

    def summary(self, expected_ms: float, fit: BudgetFit) -> dict[str, Any]:
        """Expected, thresholded and fitted ms side by side, gaps relative to the budget."""
        b = self.budget_ms

        def ms(ns: float) -> float:
            return round(ns / NS_PER_MS, 4)

        return {
            "fit": fit.mode, "unit": "ms", "budget_ms": b,
            "expected_ms": round(expected_ms, 4), "thresholded_ms": ms(fit.thresholded_flops),
            "fitted_ms": ms(fit.flops), "expected_gap": round((expected_ms - b) / b, 6),
            "thresholded_gap": round((fit.thresholded_flops / NS_PER_MS - b) / b, 6),
            "fitted_gap": round((fit.flops / NS_PER_MS - b) / b, 6), "meets_budget": fit.fits,
            "removed": fit.count("remove"), "added": fit.count("add"),
            "swapped": fit.count("swap"), "fusion_changed": fit.count("fusion") > 0,
            "min_ms": ms(fit.min_flops), "latency_table": self.table.source,
            "table_machine": machine_line(self.table.machine),
        }  # fmt: skip

    def refit(self, disc: Any, mode: str | None) -> Any:
        """A search's :class:`~archtools.search.discretize.Discretization`, fitted by latency.

        The thresholded architecture is the discretisation's own (decided without a FLOPs
        budget); its spec's ``meta["fit"]`` becomes :meth:`summary`.
        """
        from archtools.spec import ArchSpec

        inp = disc.inputs
        fit = self.fit(disc.spec.to_arch(), inp.weights, inp.fusion_probs, inp.held,
                       inp.fusion_held, mode or "budget",
                       keep_one=inp.selection == "argmax")  # fmt: skip
        summ = self.summary(self.expected_ms(inp.weights, inp.fusion_probs), fit)
        s = disc.spec
        spec = ArchSpec.from_arch(
            fit.arch, name=s.name, height=s.input.height, width=s.input.width,
            keypoints=s.keypoints, meta={**s.meta, "fit": summ, "budget_ms": self.budget_ms},
        )  # fmt: skip
        return replace(disc, spec=spec)
