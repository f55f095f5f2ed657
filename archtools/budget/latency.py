"""A latency budget: the hinge on expected latency and the fit against a latency table.

With ``budget_ms`` and ``latency_table`` (a table of :mod:`archtools.flops.latency_table`,
measured at the search resolution), the search's architecture step's hinge is on the expected
latency ``sum_li w_li T_li + sum_k p_k T_k + T_fixed`` (the ProxylessNAS form; the same
:func:`~archtools.flops.expected_flops` code fed the table's cost arrays, in seconds), and the
thresholded architecture is fitted to the budget by the same
:func:`~archtools.budget.fit.fit_to_budget` against the table. ``run.json`` and the final spec's
``meta["fit"]`` then show expected, thresholded and fitted milliseconds (:meth:`LatencyBudget.
summary`). Torch-free: the trainer and ``archtools discretize RUN``
(:func:`archtools.analysis.final.decide`) make the one decision with it.

Example:
    >>> import numpy as np
    >>> from archtools.flops.latency_table import LatencyTable
    >>> lb = LatencyBudget(LatencyTable.synthetic(64, 64, 9), budget_ms=5.0)
    >>> w = np.full((16, 19), 0.9); p = np.array([0.25] * 4)
    >>> lb.expected_ms(w, p) > 5.0
    True
"""

from __future__ import annotations

import os
from dataclasses import dataclass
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

        The table is read by its absolute path (its ``source``, recorded in ``run.json``, the
        final spec and ``final_selection.json``), so that the run names it from anywhere.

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
        table = LatencyTable.load(os.path.abspath(str(path)))
        table.check_resolution(cfg.height, cfg.width, cfg.keypoints)
        table.check_machine(machine_info(table.backend, table.threads))
        return cls(table, float(ms))

    @classmethod
    def recorded(
        cls, path: str, budget_ms: float, height: int, width: int, keypoints: int, where: str
    ) -> LatencyBudget:
        """The latency budget a finished search recorded (``where``: the record, for errors).

        Unlike :meth:`from_config` the machine is not checked: the decision is made again from
        the table as it is, wherever it was measured.

        Raises:
            ArchtoolsError: the table is missing, unreadable or malformed (one line naming the
                file), or of another resolution or keypoint count.
        """
        try:
            table = LatencyTable.load(path)
        except ArchtoolsError as exc:
            raise ArchtoolsError(
                f"{exc.message} (the latency table of the search's budget of {budget_ms:g} ms, "
                f"named by {where})", exc.where or path,
            ) from None  # fmt: skip
        table.check_resolution(height, width, keypoints)
        return cls(table, float(budget_ms))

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
