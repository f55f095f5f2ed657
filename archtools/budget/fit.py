"""Fitting a discrete architecture to a FLOPs budget, exactly, with the analytic tables.

The thresholded architecture of a search (every gate >= 0.5) is what its weights say, not what
the budget allows: the expected FLOPs the search drives to the budget weigh each candidate by
its gate, so candidates just above the threshold cost their full FLOPs once discretised.
:func:`fit_to_budget` turns it into one that fits, by the rules below.

Exact FLOPs of an architecture (equal to :func:`archtools.flops.arch_cost`'s total, tested):
``fixed + F_fusion + sum_l (sum_{j in layer l} F_lj + (n_l - 1) * A_l)``, with ``A_l`` the
convention's cost of one addition of a layer's outputs (0 under fvcore).

**The rules** (``fit: budget``), run only when the architecture exceeds the budget:

1. *remove*, one candidate at a time while it does not fit: the one whose removal costs the
   least gate weight per FLOP saved, counting only the FLOPs the budget still needs
   (``w / min(saved, over)``, ``over`` = FLOPs above the budget; so once one removal would
   suffice, the lightest such one goes). A removal that saves nothing (a ``skip`` that costs
   0 FLOPs under fvcore) is never made, and a layer's last candidate is never removed.
   Ties: the larger saving, then lower layer, then lower canonical index;
2. *fusion*: if every layer is down to one candidate and it still does not fit, the fusion
   becomes the most probable held fusion that makes it fit, else the cheapest held one;
3. *swap*: layers by increasing weight of their remaining candidate get that candidate
   replaced by the layer's cheapest held candidate, until it fits;
4. *add back*, once it fits: a fusion changed in step 2 becomes the most probable held one
   that still fits (if more probable); then candidates are added while they fit, in one pass,
   **highest weight per FLOP first** (the same measure as step 1; ties: higher weight, lower
   layer, lower index): first those steps 1 and 3 took out, then the unselected held candidates
   of positive weight and positive cost. The pass leaves no candidate of that pool that would
   still fit, so the fitted architecture ends within the cost of the cheapest left-out
   candidate under the budget: within 5 % whenever the space holds one costing at most 5 % of
   the budget (a property test checks both on random weights and budgets, over the full space
   and restricted ones).

With ``keep_one`` (the argmax selection of the softmax/DARTS gate: one candidate per layer by
construction) step 4 adds nothing: a layer swapped in step 3 gets its own candidate back in
place of the cheapest, highest weight first, while that still fits, so the architecture keeps
one candidate per layer.

Any budget >= :func:`min_flops` (each layer's cheapest held candidate, the cheapest held
fusion) is met after step 3. ``fit: fill`` runs step 4 whether or not the architecture had to
shrink, and its pool also takes the free (zero-cost) candidates of positive weight.
``fit: none`` keeps the thresholded architecture as it is; so does ``fit: budget`` when it
already fits.

The table is read only through ``candidate_flops``, ``fusion_flops``, ``stem_flops``,
``head_flops`` (and ``add_flops``, when the table has one, for the cost of one more output
addition per layer; else the convention's addition FLOPs), so a table of the same shape in
other units (a latency table, say) is fitted by the same rules.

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

import math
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
Cost = int | float
"""A cost from the table: a Python int for integer tables (FLOPs), else a float."""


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
    flops: Cost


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
    budget_flops: Cost
    thresholded: Arch
    thresholded_flops: Cost
    arch: Arch
    flops: Cost
    moves: tuple[FitMove, ...]
    min_flops: Cost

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

        def gap(f: Cost) -> float:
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


def _num(x: Any) -> Cost:
    """A table entry as a Python number: exact ``int`` for integer tables, ``float`` otherwise."""
    v = np.asarray(x)
    return int(v) if np.issubdtype(v.dtype, np.integer) else float(v)


def _add_costs(costs: SpaceCosts) -> tuple[Cost, ...]:
    """Per layer, the cost of one more candidate's output addition.

    A table's own ``add_flops`` (16 entries) when it has one (a latency table, say), else the
    FLOPs of the addition under ``costs.convention``.
    """
    own = getattr(costs, "add_flops", None)
    if own is not None:
        return tuple(_num(a) for a in np.asarray(own).reshape(NUM_LAYERS))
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


def exact_flops(costs: SpaceCosts, arch: Arch) -> Cost:
    """Exact FLOPs of an architecture from the tables (equal to ``arch_cost(...).total_flops``).

    Only ``candidate_flops``, ``fusion_flops``, ``stem_flops``, ``head_flops`` and the addition
    cost (:func:`_add_costs`) are read, so any table of that shape works (an ``int`` for
    integer tables).
    """
    add = _add_costs(costs)
    total = _num(costs.stem_flops) + _num(costs.head_flops) + _num(costs.fusion_flops[arch.fusion])
    for i, m in enumerate(arch.masks):
        js = _bits(m)
        total += _num(costs.candidate_flops[i, js].sum()) + (len(js) - 1) * add[i]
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
) -> Cost:
    """FLOPs of the cheapest architecture of the (restricted) space: the least any fit reaches."""
    h, fh = _held(held, fusion_held)
    masks = tuple(1 << _cheapest(costs.candidate_flops[i], h[i]) for i in range(NUM_LAYERS))
    return exact_flops(costs, Arch(masks, _cheapest(costs.fusion_flops, fh)))


def fit_to_budget(
    arch: Arch,
    weights: np.ndarray,
    fusion_probs: np.ndarray,
    budget_flops: Cost,
    costs: SpaceCosts,
    *,
    held: np.ndarray | None = None,
    fusion_held: np.ndarray | None = None,
    mode: str = "budget",
    keep_one: bool = False,
) -> BudgetFit:
    """Fit ``arch`` to ``budget_flops`` by the rules of the module docstring.

    Args:
        arch: the thresholded architecture.
        weights: (16, 19) gate weights that rank the candidates.
        fusion_probs: (4,) fusion probabilities.
        budget_flops: the budget in FLOPs.
        costs: the cost table at the architecture's resolution.
        held: (16, 19) candidates the space holds (default all); only these are swapped or added.
        fusion_held: (4,) fusions held (default all).
        mode: ``none``, ``budget`` or ``fill``.
        keep_one: one candidate per layer (argmax selection): step 4 swaps back, never adds.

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
    cf, add, ff = costs.candidate_flops, _add_costs(costs), costs.fusion_flops
    masks, fusion = list(arch.masks), arch.fusion
    flops = start = exact_flops(costs, arch)
    moves: list[FitMove] = []
    taken: set[tuple[int, int]] = set()  # candidates the fit removed or swapped out

    def layer_cost(i: int, m: int) -> Cost:
        js = _bits(m)
        return _num(cf[i, js].sum()) + (len(js) - 1) * add[i]

    def move(kind: MoveKind, layer: int | None, what: str, new_mask: int | None = None) -> None:
        nonlocal flops
        if layer is not None and new_mask is not None:
            flops += layer_cost(layer, new_mask) - layer_cost(layer, masks[layer])
            masks[layer] = new_mask
        moves.append(FitMove(kind, layer, what, flops))

    def set_fusion(k: int) -> None:
        nonlocal fusion, flops
        flops += _num(ff[k]) - _num(ff[fusion])
        fusion = k
        move("fusion", None, FUSION_NAMES[k])

    held_f = [int(k) for k in np.flatnonzero(fh)]
    if mode != "none" and flops > budget_flops:
        saved = np.asarray(cf, np.float64) + np.asarray(add, np.float64)[:, None]
        sel = np.array([[m >> j & 1 for j in range(NUM_CANDIDATES)] for m in masks], bool)
        while flops > budget_flops:  # 1. remove: least weight per FLOP it saves (that is needed)
            # a layer's last candidate stays; a removal that saves nothing is never made
            ok = sel & (sel.sum(axis=1, keepdims=True) > 1) & (saved > 0)
            if not ok.any():
                break
            need = np.minimum(saved, float(flops - budget_flops))
            ratio = np.divide(w, need, out=np.full_like(w, np.inf), where=ok)
            tied = ok & (ratio == ratio.min())
            i, j = np.argwhere(tied & (saved == saved[tied].max()))[0]  # row-major: lowest i, j
            i, j = int(i), int(j)
            sel[i, j] = False
            taken.add((i, j))
            move("remove", i, CANDIDATE_NAMES[j], masks[i] & ~(1 << j))
        if flops > budget_flops:  # 2. the fusion
            base = flops - _num(ff[fusion])
            fitting = [k for k in held_f if base + _num(ff[k]) <= budget_flops]
            f_best = (
                max(fitting, key=lambda k: (p[k], -k))
                if fitting
                else min(held_f, key=lambda k: (_num(ff[k]), k))
            )
            if _num(ff[f_best]) < _num(ff[fusion]):
                set_fusion(f_best)
        if flops > budget_flops:  # 3. swap sole candidates for the layer's cheapest
            sole = sorted(range(NUM_LAYERS), key=lambda i: (float(w[i, _bits(masks[i])].max()), i))
            for i in sole:
                if flops <= budget_flops:
                    break
                c = _cheapest(cf[i], h[i])
                if layer_cost(i, 1 << c) < layer_cost(i, masks[i]):
                    old = _bits(masks[i])
                    taken.update((i, j) for j in old if j != c)
                    names = "+".join(CANDIDATE_NAMES[j] for j in old)
                    move("swap", i, f"{names}->{CANDIDATE_NAMES[c]}", 1 << c)
        if flops <= budget_flops and fusion != arch.fusion:  # 4a. a more probable fusion back
            base = flops - _num(ff[fusion])
            up = [k for k in held_f if p[k] > p[fusion] and base + _num(ff[k]) <= budget_flops]
            if up:
                set_fusion(max(up, key=lambda k: (p[k], -k)))
    refill = mode == "fill" or (mode == "budget" and bool(moves))
    if keep_one and refill and flops <= budget_flops:  # 4b. swap back, one per layer
        swapped = {
            i: _bits(arch.masks[i])[0]
            for i in range(NUM_LAYERS)
            if masks[i] != arch.masks[i] and len(_bits(arch.masks[i])) == 1
        }
        for i in sorted(swapped, key=lambda i: (-float(w[i, swapped[i]]), i)):
            back = 1 << swapped[i]
            if flops - layer_cost(i, masks[i]) + layer_cost(i, back) <= budget_flops:
                move("swap", i, f"{CANDIDATE_NAMES[_bits(masks[i])[0]]}->"
                     f"{CANDIDATE_NAMES[swapped[i]]}", back)  # fmt: skip
    elif refill and flops <= budget_flops:  # 4b. add back while it fits
        _add_back(w, h, cf, add, masks, taken, mode, budget_flops - flops, move)
    fitted = Arch(tuple(masks), fusion)
    exact = exact_flops(costs, fitted)
    assert flops == exact or math.isclose(flops, exact), "incremental cost drifted from the tables"
    return BudgetFit(
        mode,
        budget_flops,
        arch,
        start,
        fitted,
        exact,
        tuple(moves),
        min_flops(costs, h, fh),
    )


def _add_back(
    w: np.ndarray,
    h: np.ndarray,
    cf: np.ndarray,
    add: tuple[Cost, ...],
    masks: list[int],
    taken: set[tuple[int, int]],
    mode: str,
    spare: Cost,
    move: Any,
) -> None:
    """Step 4b: add candidates while they fit, the fit's own removals first (module docstring).

    One pass suffices: adding a candidate to a layer costs its FLOPs plus one addition whatever
    else the layer holds, and the spare budget only shrinks, so a candidate that did not fit
    when visited never fits later (the result is maximal over the pool).
    """

    def cost(ij: tuple[int, int]) -> Cost:
        return _num(cf[ij]) + add[ij[0]]

    def rank(ij: tuple[int, int]) -> tuple[int, float, float, int, int]:
        c = cost(ij)
        ratio = float(w[ij]) / float(c) if c > 0 else math.inf
        return (ij not in taken, -ratio, -float(w[ij]), ij[0], ij[1])

    pool = [
        (i, j)
        for i in range(NUM_LAYERS)
        for j in range(NUM_CANDIDATES)
        if h[i, j]
        and not masks[i] >> j & 1
        and ((i, j) in taken or (w[i, j] > 0 and (mode == "fill" or cost((i, j)) > 0)))
    ]
    for i, j in sorted(pool, key=rank):
        c = cost((i, j))
        if c <= spare:
            spare -= c
            move("add", i, CANDIDATE_NAMES[j], masks[i] | 1 << j)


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
    keep_one: bool = False,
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
        keep_one=keep_one,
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
