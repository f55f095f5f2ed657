"""Fitting a discrete architecture to a FLOPs budget, exactly, with the analytic tables.

The thresholded architecture of a search (every gate >= 0.5) is what its weights say, not what
the budget allows: the expected FLOPs the search drives to the budget weigh each candidate by
its gate, so candidates just above the threshold cost their full FLOPs once discretised.
:func:`fit_to_budget` turns it into one that fits, changing as little as the order below says.

Exact FLOPs of an architecture (equal to :func:`archtools.flops.arch_cost`'s total, tested):
``fixed + F_fusion + sum_l (sum_{j in layer l} F_lj + (n_l - 1) * A_l)``, with ``A_l`` the
convention's cost of one addition of a layer's outputs (0 under fvcore).

**The order** (``fit: budget``), run only while the architecture exceeds the budget:

1. *remove*: the selected candidates are visited by increasing gate weight (ties: the dearer
   first, then lower layer, then lower canonical index); each is removed unless it is the last
   one of its layer (a layer is never emptied);
2. *fusion*: if every layer is down to one candidate and it still does not fit, the fusion
   becomes the most probable held fusion that makes it fit, else the cheapest held one;
3. *swap*: layers by increasing weight of their remaining candidate get that candidate
   replaced by the layer's cheapest held candidate, until it fits.

Any budget >= :func:`min_flops` (each layer's cheapest held candidate, the cheapest held
fusion) is met after step 3. ``fit: fill`` then also *adds back*, while the budget allows,
the unselected held candidates of positive weight by decreasing weight (each one that would
not fit is skipped). ``fit: none`` keeps the thresholded architecture as it is.

Example:
    >>> import numpy as np
    >>> from archtools.flops import arch_cost, space_costs
    >>> from archtools.space.arch import Arch
    >>> from archtools.space.candidates import FULL_MASK
    >>> costs = space_costs(64, 64, 9)
    >>> w = np.full((16, 19), 0.9); p = np.array([0.1, 0.2, 0.3, 0.4])
    >>> full = Arch((FULL_MASK,) * 16, 3)
    >>> budget = int(0.2 * exact_flops(costs, full))
    >>> fit = fit_to_budget(full, w, p, budget, costs)
    >>> fit.fits, fit.flops <= budget, budget < fit.thresholded_flops
    (True, True, True)
    >>> fit.flops == arch_cost(fit.arch, 64, 64, 9).total_flops
    True
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Literal, get_args

import numpy as np

from archtools.errors import ArchtoolsError
from archtools.flops import GFLOP, SpaceCosts, get_convention
from archtools.flops.network_ops import layer_sum_ops
from archtools.space.arch import Arch
from archtools.space.candidates import CANDIDATE_NAMES, FUSION_NAMES, NUM_CANDIDATES, NUM_FUSIONS
from archtools.space.macro import LAYERS, NUM_LAYERS
from archtools.space.shapes import propagate
from archtools.spec import ArchSpec

FitMode = Literal["none", "budget", "fill"]
FIT_MODES: tuple[str, ...] = get_args(FitMode)
MoveKind = Literal["remove", "fusion", "swap", "add"]


@dataclass(frozen=True)
class FitMove:
    """One change made by the fit.

    Attributes:
        kind: ``remove``, ``fusion``, ``swap`` or ``add``.
        layer: the layer (None for the fusion).
        candidate: the candidate removed, added or swapped in (``old->new`` for a swap), or the
            new fusion.
        flops: total FLOPs after the move.
    """

    kind: MoveKind
    layer: int | None
    candidate: str
    flops: int


@dataclass(frozen=True)
class BudgetFit:
    """The outcome of :func:`fit_to_budget`.

    Attributes:
        mode: the fit mode.
        budget_flops: the budget (FLOPs).
        thresholded: the architecture given.
        thresholded_flops: its exact FLOPs.
        arch: the fitted architecture.
        flops: its exact FLOPs.
        moves: the changes, in order.
        min_flops: the cheapest architecture of the held space.
    """

    mode: str
    budget_flops: int
    thresholded: Arch
    thresholded_flops: int
    arch: Arch
    flops: int
    moves: tuple[FitMove, ...]
    min_flops: int

    @property
    def fits(self) -> bool:
        """Whether the fitted architecture is within the budget."""
        return self.flops <= self.budget_flops

    def count(self, kind: str) -> int:
        """How many moves of a kind were made."""
        return sum(m.kind == kind for m in self.moves)

    def as_dict(self) -> dict[str, Any]:
        """Plain-JSON summary: FLOPs (GFLOPs) side by side, gaps to the budget, the moves."""
        b = self.budget_flops

        def gap(f: int) -> float:
            return round((f - b) / b, 6)

        return {
            "fit": self.mode,
            "budget_gflops": round(b / GFLOP, 6),
            "thresholded_gflops": round(self.thresholded_flops / GFLOP, 6),
            "fitted_gflops": round(self.flops / GFLOP, 6),
            "thresholded_gap": gap(self.thresholded_flops),
            "fitted_gap": gap(self.flops),
            "meets_budget": self.fits,
            "removed": self.count("remove"),
            "added": self.count("add"),
            "swapped": self.count("swap"),
            "fusion_changed": self.count("fusion") > 0,
            "min_gflops": round(self.min_flops / GFLOP, 6),
            "moves": [
                {"kind": m.kind, "layer": m.layer, "candidate": m.candidate, "flops": m.flops}
                for m in self.moves
            ],
        }


def _add_costs(costs: SpaceCosts) -> tuple[int, ...]:
    """Per layer, the FLOPs of one addition of two candidates' outputs."""
    return _adds(costs.height, costs.width, costs.convention)


@lru_cache(maxsize=64)
def _adds(height: int, width: int, convention: str) -> tuple[int, ...]:
    conv = get_convention(convention)
    return tuple(
        sum(conv.flops(o) for o in layer_sum_ops(LAYERS[ls.layer.index], 2, ls.out_hw))
        for ls in propagate(height, width).layers
    )


def _bits(mask: int) -> list[int]:
    return [j for j in range(NUM_CANDIDATES) if mask >> j & 1]


def exact_flops(costs: SpaceCosts, arch: Arch) -> int:
    """Exact FLOPs of an architecture from the tables (equal to ``arch_cost(...).total_flops``)."""
    add = _add_costs(costs)
    total = costs.fixed_flops + int(costs.fusion_flops[arch.fusion])
    for i, m in enumerate(arch.masks):
        js = _bits(m)
        total += int(costs.candidate_flops[i, js].sum()) + (len(js) - 1) * add[i]
    return total


def _held(held: np.ndarray | None, fusion_held: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    h = np.ones((NUM_LAYERS, NUM_CANDIDATES), bool) if held is None else np.asarray(held, bool)
    fh = np.ones(NUM_FUSIONS, bool) if fusion_held is None else np.asarray(fusion_held, bool)
    if h.shape != (NUM_LAYERS, NUM_CANDIDATES) or not h.any(axis=1).all():
        raise ArchtoolsError(f"held: expected ({NUM_LAYERS}, {NUM_CANDIDATES}), no empty layer")
    if fh.shape != (NUM_FUSIONS,) or not fh.any():
        raise ArchtoolsError(f"fusion_held: expected ({NUM_FUSIONS},) with one held at least")
    return h, fh


def _cheapest(row: np.ndarray, held_row: np.ndarray) -> int:
    return int(np.flatnonzero(held_row)[np.argmin(row[held_row])])


def min_flops(
    costs: SpaceCosts, held: np.ndarray | None = None, fusion_held: np.ndarray | None = None
) -> int:
    """FLOPs of the cheapest architecture of the (restricted) space: the least any fit reaches."""
    h, fh = _held(held, fusion_held)
    masks = tuple(1 << _cheapest(costs.candidate_flops[i], h[i]) for i in range(NUM_LAYERS))
    return exact_flops(costs, Arch(masks, _cheapest(costs.fusion_flops, fh)))


def fit_to_budget(
    arch: Arch,
    weights: np.ndarray,
    fusion_probs: np.ndarray,
    budget_flops: int,
    costs: SpaceCosts,
    *,
    held: np.ndarray | None = None,
    fusion_held: np.ndarray | None = None,
    mode: str = "budget",
) -> BudgetFit:
    """Fit ``arch`` to ``budget_flops`` in the order of the module docstring.

    Args:
        arch: the thresholded architecture.
        weights: (16, 19) gate weights that rank the candidates.
        fusion_probs: (4,) fusion probabilities.
        budget_flops: the budget in FLOPs.
        costs: the cost table at the architecture's resolution.
        held: (16, 19) candidates the space holds (default all); only these are swapped or added.
        fusion_held: (4,) fusions held (default all).
        mode: ``none``, ``budget`` or ``fill``.

    Returns:
        The fit (``fits`` is False only when the budget is below :func:`min_flops`).
    """
    if mode not in FIT_MODES:
        raise ArchtoolsError(f"unknown fit mode {mode!r} (valid: {', '.join(FIT_MODES)})")
    w = np.nan_to_num(np.asarray(weights, np.float64), nan=0.0)
    p = np.nan_to_num(np.asarray(fusion_probs, np.float64), nan=0.0)
    if w.shape != (NUM_LAYERS, NUM_CANDIDATES) or p.shape != (NUM_FUSIONS,):
        raise ArchtoolsError(f"fit: expected (16, 19) weights and (4,) fusion, got {w.shape}")
    h, fh = _held(held, fusion_held)
    cf, add = costs.candidate_flops, _add_costs(costs)
    masks, fusion = list(arch.masks), arch.fusion
    flops = start = exact_flops(costs, arch)
    moves: list[FitMove] = []

    def layer_cost(i: int, m: int) -> int:
        js = _bits(m)
        return int(cf[i, js].sum()) + (len(js) - 1) * add[i]

    def move(kind: MoveKind, layer: int | None, what: str, new_mask: int | None = None) -> None:
        nonlocal flops
        if layer is not None and new_mask is not None:
            flops += layer_cost(layer, new_mask) - layer_cost(layer, masks[layer])
            masks[layer] = new_mask
        moves.append(FitMove(kind, layer, what, flops))

    if mode != "none":
        order = sorted(
            ((i, j) for i in range(NUM_LAYERS) for j in _bits(masks[i])),
            key=lambda ij: (w[ij], -int(cf[ij]), ij[0], ij[1]),
        )
        for i, j in order:  # 1. remove, lowest weight first
            if flops <= budget_flops:
                break
            if masks[i] & ~(1 << j):
                move("remove", i, CANDIDATE_NAMES[j], masks[i] & ~(1 << j))
        if flops > budget_flops:  # 2. the fusion
            held_f = [int(k) for k in np.flatnonzero(fh)]
            ff = costs.fusion_flops
            base = flops - int(ff[fusion])
            fitting = [k for k in held_f if base + int(ff[k]) <= budget_flops]
            best = (
                max(fitting, key=lambda k: (p[k], -k))
                if fitting
                else min(held_f, key=lambda k: (int(ff[k]), k))
            )
            if int(ff[best]) < int(ff[fusion]):
                fusion, flops = best, base + int(ff[best])
                move("fusion", None, FUSION_NAMES[best])
        if flops > budget_flops:  # 3. swap sole candidates for the layer's cheapest
            sole = sorted(range(NUM_LAYERS), key=lambda i: (float(w[i, _bits(masks[i])].max()), i))
            for i in sole:
                if flops <= budget_flops:
                    break
                c = _cheapest(cf[i], h[i])
                if layer_cost(i, 1 << c) < layer_cost(i, masks[i]):
                    old = "+".join(CANDIDATE_NAMES[j] for j in _bits(masks[i]))
                    move("swap", i, f"{old}->{CANDIDATE_NAMES[c]}", 1 << c)
        if mode == "fill":  # 4. add back, highest weight first, while it fits
            spare = [
                (i, j)
                for i in range(NUM_LAYERS)
                for j in range(NUM_CANDIDATES)
                if h[i, j] and w[i, j] > 0 and not masks[i] >> j & 1
            ]
            for i, j in sorted(spare, key=lambda ij: (-w[ij], int(cf[ij]), ij[0], ij[1])):
                new = masks[i] | 1 << j
                if flops + layer_cost(i, new) - layer_cost(i, masks[i]) <= budget_flops:
                    move("add", i, CANDIDATE_NAMES[j], new)
    fitted = Arch(tuple(masks), fusion)
    assert flops == exact_flops(costs, fitted), "incremental FLOPs drifted from the tables"
    return BudgetFit(
        mode,
        int(budget_flops),
        arch,
        start,
        fitted,
        flops,
        tuple(moves),
        min_flops(costs, h, fh),
    )


def fit_spec(
    spec: ArchSpec,
    weights: np.ndarray,
    fusion_probs: np.ndarray,
    budget_gflops: float,
    costs: SpaceCosts,
    *,
    held: np.ndarray | None = None,
    fusion_held: np.ndarray | None = None,
    mode: str = "budget",
) -> tuple[ArchSpec, BudgetFit]:
    """:func:`fit_to_budget` on a spec; the fitted spec's ``meta["fit"]`` holds the summary.

    The budget is rounded down to whole FLOPs (so a fit never exceeds the GFLOPs given).
    """
    budget = int(np.floor(budget_gflops * GFLOP))
    fit = fit_to_budget(
        spec.to_arch(),
        weights,
        fusion_probs,
        budget,
        costs,
        held=held,
        fusion_held=fusion_held,
        mode=mode,
    )
    new = ArchSpec.from_arch(
        fit.arch,
        name=spec.name,
        height=spec.input.height,
        width=spec.input.width,
        keypoints=spec.keypoints,
        meta={**spec.meta, "fit": fit.as_dict()},
    )
    return new, fit
