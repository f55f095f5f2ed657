"""A search's final selection: its inputs, recorded at full precision, and the decision from them.

The trainer's final spec is read off the supernet after its last architecture update, which the
trace does not hold (a trace row holds the weights that its step's update started from). So
the search writes the inputs of its final selection beside ``final_spec.json``, as
``final_selection.json``: the candidate weights and fusion probabilities (the float32 values
the trainer decided from, written exactly), the held masks, the rule (selection, threshold),
the fit and the budget: in GFLOPs, or in ms with the latency table's path (a latency-budgeted
search, :mod:`archtools.budget.latency`). :func:`decide` is the one decision both the trainer and
``archtools discretize RUN`` make from them, so the two agree, fusion and fit included.

Example:
    >>> import numpy as np
    >>> w = np.full((16, 19), 0.2); w[:, 0] = 0.9; w[:, 18] = 0.6
    >>> inp = SelectionInputs(w, np.array([0.1, 0.6, 0.2, 0.1]), np.ones((16, 19), bool),
    ...                       np.ones(4, bool), selection="threshold", threshold=0.5, step=3)
    >>> back = SelectionInputs.from_dict(inp.as_dict())
    >>> bool((back.weights == w).all()), decide(back, 64, 64, 9).arch.fusion_name
    (True, 'dilated')
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from archtools.budget.fit import BudgetFit, fit_to_budget
from archtools.budget.latency import LatencyBudget
from archtools.errors import ArchtoolsError
from archtools.flops import DEFAULT_CONVENTION, GFLOP, expected_flops, space_costs
from archtools.io import atomic_write_text
from archtools.space.arch import Arch
from archtools.space.candidates import NUM_CANDIDATES, NUM_FUSIONS
from archtools.space.macro import NUM_LAYERS
from archtools.space.selection import DEFAULT_THRESHOLD, fusion_choice, mask_ints, select

FINAL_SELECTION_NAME: Final = "final_selection.json"
"""The file beside ``final_spec.json`` holding the final selection's inputs."""
SELECTION_FORMAT: Final = "archtools.final-selection/1"


@dataclass(frozen=True)
class SelectionInputs:
    """What a final selection decides from (see the module docstring).

    Attributes:
        weights: (16, 19) candidate weights (float64 holding the trainer's float32 values).
        fusion_probs: (4,) fusion probabilities.
        held: (16, 19) bool, candidates the supernet holds.
        fusion_held: (4,) bool, fusions held.
        selection: ``threshold`` or ``argmax``.
        threshold: the keep threshold.
        step: the step the weights are of (after its architecture update).
        fit: the fit mode (``budget``, ``fill``, ``none``; None: ``budget`` with a budget).
        budget_gflops: the budget (None: no fit).
        convention: the FLOPs convention of the budget.
        budget_ms: a latency budget instead (None: none; files written before it had none).
        latency_table: the path of the latency table of ``budget_ms``.
    """

    weights: np.ndarray
    fusion_probs: np.ndarray
    held: np.ndarray
    fusion_held: np.ndarray
    selection: str
    threshold: float = DEFAULT_THRESHOLD
    step: int = 0
    fit: str | None = None
    budget_gflops: float | None = None
    convention: str = DEFAULT_CONVENTION
    budget_ms: float | None = None
    latency_table: str | None = None

    def as_dict(self) -> dict[str, Any]:
        """The JSON object (floats as Python writes them: they read back bit for bit)."""
        return {
            "format": SELECTION_FORMAT,
            "step": self.step,
            "selection": self.selection,
            "threshold": self.threshold,
            "fit": self.fit,
            "budget_gflops": self.budget_gflops,
            "convention": self.convention,
            "budget_ms": self.budget_ms,
            "latency_table": self.latency_table,
            "weights": [[float(x) for x in row] for row in self.weights],
            "fusion_probs": [float(x) for x in self.fusion_probs],
            "held": [[int(x) for x in row] for row in self.held],
            "fusion_held": [int(x) for x in self.fusion_held],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = FINAL_SELECTION_NAME) -> SelectionInputs:
        """Read :meth:`as_dict` back.

        Raises:
            ArchtoolsError: not a final selection, or arrays of the wrong shape (naming the key).
        """
        if not isinstance(d, dict) or d.get("format") != SELECTION_FORMAT:
            raise ArchtoolsError(f"not a final selection (format {SELECTION_FORMAT})", where=where)
        shapes = {"weights": (NUM_LAYERS, NUM_CANDIDATES), "fusion_probs": (NUM_FUSIONS,),
                  "held": (NUM_LAYERS, NUM_CANDIDATES), "fusion_held": (NUM_FUSIONS,)}  # fmt: skip
        arrays: dict[str, np.ndarray] = {}
        for key, shape in shapes.items():
            try:
                a = np.asarray(d[key], dtype=np.float64)
            except (KeyError, TypeError, ValueError):
                raise ArchtoolsError("missing or not numbers", where=f"{where}: {key}") from None
            if a.shape != shape:
                raise ArchtoolsError(
                    f"expected shape {shape}, got {a.shape}", where=f"{where}: {key}"
                )
            arrays[key] = a
        budget, ms, table = d.get("budget_gflops"), d.get("budget_ms"), d.get("latency_table")
        if ms is not None and not isinstance(table, str):
            raise ArchtoolsError(
                "budget_ms without the path of its table", f"{where}: latency_table"
            )
        return cls(
            arrays["weights"],
            arrays["fusion_probs"],
            arrays["held"].astype(bool),
            arrays["fusion_held"].astype(bool),
            selection=str(d.get("selection", "threshold")),
            threshold=float(d.get("threshold", DEFAULT_THRESHOLD)),
            step=int(d.get("step", 0)),
            fit=d.get("fit"),
            budget_gflops=None if budget is None else float(budget),
            convention=str(d.get("convention", DEFAULT_CONVENTION)),
            budget_ms=None if ms is None else float(ms),
            latency_table=table if ms is not None else None,
        )

    def write(self, run_dir: str | os.PathLike[str]) -> Path:
        """Write ``RUN/final_selection.json`` atomically; its path."""
        p = Path(run_dir) / FINAL_SELECTION_NAME
        atomic_write_text(p, json.dumps(self.as_dict()) + "\n")
        return p


def read_selection(run_dir: str | os.PathLike[str]) -> SelectionInputs | None:
    """``RUN/final_selection.json``, or None when the run has none (an older or foreign run).

    Raises:
        ArchtoolsError: the file is there but unreadable or malformed.
    """
    p = Path(run_dir) / FINAL_SELECTION_NAME
    if not p.is_file():
        return None
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ArchtoolsError(f"cannot read the final selection: {exc}", where=str(p)) from None
    return SelectionInputs.from_dict(d, where=str(p))


@dataclass(frozen=True)
class Decision:
    """The architecture a final selection decides, before and after its fit.

    Attributes:
        thresholded: the selection rule's architecture.
        arch: the fitted one (``thresholded`` without a budget).
        expected_gflops: the expected GFLOPs of the weights (fusion at its probabilities).
        fit: the fit (None without a budget; in ns against the table with a latency budget).
        latency: the latency budget the fit is to (None: a FLOPs budget, or none).
        expected_ms: the expected latency of the weights (with ``latency``).
    """

    thresholded: Arch
    arch: Arch
    expected_gflops: float
    fit: BudgetFit | None
    latency: LatencyBudget | None = None
    expected_ms: float | None = None

    def summary(self) -> dict[str, Any]:
        """``meta["fit"]``: expected, thresholded and fitted GFLOPs (:func:`fit_summary`), or
        ms with a latency budget (:meth:`LatencyBudget.summary`)."""
        if self.latency is not None and self.fit is not None and self.expected_ms is not None:
            return self.latency.summary(self.expected_ms, self.fit)
        return fit_summary(self.expected_gflops, self.fit)


def decide(
    inputs: SelectionInputs,
    height: int,
    width: int,
    keypoints: int,
    latency: LatencyBudget | None = None,
) -> Decision:
    """The selection rule on the inputs, then the fit to their budget (the trainer's decision).

    With ``budget_ms`` the fit is against the latency table (:meth:`LatencyBudget.fit`), else
    against ``budget_gflops`` in the convention's FLOPs.

    Args:
        inputs: the recorded inputs.
        height, width: the search resolution.
        keypoints: K.
        latency: the latency budget, already read (the trainer's); default: read from
            ``inputs.latency_table``.

    Raises:
        ArchtoolsError: the latency table is missing, unreadable or of another resolution.
    """
    w, p = inputs.weights.astype(np.float64), inputs.fusion_probs.astype(np.float64)
    sel = select(w, inputs.threshold, inputs.selection, inputs.held)
    arch = Arch(tuple(mask_ints(sel)), int(fusion_choice(p, inputs.fusion_held)))
    costs = space_costs(height, width, keypoints, inputs.convention)
    expected = float(expected_flops(costs, w, p)) / GFLOP
    fit, expected_ms = None, None
    mode, keep_one = inputs.fit or "budget", inputs.selection == "argmax"
    if inputs.budget_ms is not None:
        if latency is None:
            assert inputs.latency_table is not None  # from_dict refuses one without the other
            latency = LatencyBudget.recorded(inputs.latency_table, inputs.budget_ms, height,
                                             width, keypoints, FINAL_SELECTION_NAME)  # fmt: skip
        fit = latency.fit(arch, w, p, inputs.held, inputs.fusion_held, mode, keep_one)
        expected_ms = latency.expected_ms(w, p)
    elif inputs.budget_gflops is not None:
        fit = fit_to_budget(
            arch, w, p, int(np.floor(inputs.budget_gflops * GFLOP)), costs,
            held=inputs.held, fusion_held=inputs.fusion_held, mode=mode, keep_one=keep_one,
        )  # fmt: skip
    latency = latency if inputs.budget_ms is not None else None
    arch_fit = fit.arch if fit is not None else arch
    return Decision(arch, arch_fit, expected, fit, latency, expected_ms)


def fit_summary(expected_gflops: float, fit: BudgetFit | None) -> dict[str, Any]:
    """Expected, thresholded and fitted GFLOPs side by side, gaps relative to the budget."""
    if fit is None:
        return {"fit": None, "expected_gflops": round(expected_gflops, 6)}
    d = fit.as_dict()
    b = d["budget_gflops"]
    head = {
        "fit": d.pop("fit"),
        "budget_gflops": d.pop("budget_gflops"),
        "expected_gflops": round(expected_gflops, 6),
        "thresholded_gflops": d.pop("thresholded_gflops"),
        "fitted_gflops": d.pop("fitted_gflops"),
        "expected_gap": round((expected_gflops - b) / b, 6),
    }
    return {**head, **d}
