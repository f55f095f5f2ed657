"""The gate kinds and the discretisation rule: one torch-free place for nn, search and analysis.

Gates (SPEC section 9): each kind turns the raw architecture parameters ``alpha`` (16 x 19) into
the weights a layer multiplies its candidates by, at the gate's sharpness ``eps``; candidates a
restricted supernet does not hold get weight 0. :data:`GATE_RULES` holds, per kind, its
discretisation rule, its default eps schedule and a numpy reference of its formula (and of the
formula's vector-Jacobian product); the torch modules of :mod:`archtools.nn.gates` take their
facts from here, and a test checks that both formulas agree.

- ``polarized`` (FPG-NAS, the paper): ``g(a) = a^2 / (a^2 + eps)``; independent gates, any
  subset may stay on; discretised by a threshold.
- ``softmax`` (DARTS): ``softmax(a)`` over the held candidates of a layer; ``eps`` is unused
  (logged as 1, the softmax temperature); discretised by the argmax.
- ``sigmoid`` (DNAL): the scaled sigmoid ``sigmoid(a / eps)``, i.e. ``sigmoid(beta * a)`` with
  the scale ``beta = 1 / eps`` growing over the search as ``eps`` decays; independent gates,
  discretised by a threshold.

Rule (foundation and trainer issues): a candidate is kept when its weight is at least the
threshold (default 0.5); a layer left empty keeps its largest-weight candidate; softmax (DARTS)
gates keep each layer's argmax; the fusion is the argmax of its probabilities. Candidates a
restricted supernet does not hold are never selected. Ties go to the lower canonical index.

:func:`select` works on any stack of weights (..., 16, 19), so one discrete architecture per
logged step (the FLOPs curve of a trace) and a threshold sweep use the same code as the
trainer's final discretisation.

Example:
    >>> import numpy as np
    >>> w = np.zeros((16, 19)); w[:, 3] = 0.7; w[:, 5] = 0.2; w[0, 3] = 0.1
    >>> sel = select(w, 0.5, "threshold")
    >>> int(sel[1].sum()), bool(sel[1, 3]), bool(sel[0, 5])  # layer 0 was empty: keeps its max
    (1, True, True)
    >>> gate_name("DARTS"), selection_of("dnal"), gate_rule("fpg").default_eps
    ('softmax', 'threshold', (0.1, 0.001))
    >>> gate_rule("polarized").weights(np.array([1.0, 0.0]), None, 0.1).round(4).tolist()
    [0.9091, 0.0]
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np

from archtools.errors import unknown_name
from archtools.space.candidates import NUM_CANDIDATES

Selection = Literal["threshold", "argmax"]
SELECTIONS: Final = ("threshold", "argmax")
DEFAULT_THRESHOLD: Final = 0.5

# Pruning (archtools.search.prune): a held candidate whose weight stays below the threshold for
# ``patience`` consecutive updates leaves the computation for good. Torch-free here, so that a
# search config can be parsed (and its defaults shown) without importing torch.
DEFAULT_PRUNE_THRESHOLD: Final = 0.01
DEFAULT_PRUNE_PATIENCE: Final = 50

Array = np.ndarray
GateFormula = Callable[[Array, Array | None, float], Array]
"""``(alpha, mask, eps) -> weights`` in numpy; ``mask`` None means every candidate is held."""
GateVjp = Callable[[Array, Array, Array | None, float, Array], Array]
"""``(alpha, weights, mask, eps, dL/dweights) -> dL/dalpha`` in numpy."""


def _held(w: Array, mask: Array | None) -> Array:
    return w if mask is None else w * np.asarray(mask, dtype=w.dtype)


def polarized_weights(alpha: Array, mask: Array | None, eps: float) -> Array:
    """``a^2 / (a^2 + eps)`` of the held candidates, 0 for the others."""
    a2 = alpha * alpha
    return _held(a2 / (a2 + eps), mask)


def _polarized_vjp(alpha: Array, w: Array, mask: Array | None, eps: float, g: Array) -> Array:
    d = alpha * alpha + eps
    return _held(g * (2 * alpha * eps / (d * d)), mask)


def softmax_weights(alpha: Array, mask: Array | None, eps: float) -> Array:
    """Softmax over the last axis of the held candidates (``eps`` unused), 0 for the others."""
    a = alpha if mask is None else np.where(mask, alpha, -np.inf)
    e = np.exp(a - a.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def _softmax_vjp(alpha: Array, w: Array, mask: Array | None, eps: float, g: Array) -> Array:
    return w * (g - (w * g).sum(axis=-1, keepdims=True))


def sigmoid_weights(alpha: Array, mask: Array | None, eps: float) -> Array:
    """``sigmoid(a / eps)`` of the held candidates (exponent clipped at 60), 0 for the others."""
    return _held(1.0 / (1.0 + np.exp(-np.clip(alpha / eps, -60.0, 60.0))), mask)


def _sigmoid_vjp(alpha: Array, w: Array, mask: Array | None, eps: float, g: Array) -> Array:
    return _held(g * (w * (1 - w) / eps), mask)


@dataclass(frozen=True)
class GateRule:
    """The torch-free facts of a gate kind.

    Attributes:
        name: the canonical kind.
        method: the NAS method it comes from (``FPG-NAS``, ``DARTS``, ``DNAL``).
        selection: how a discrete architecture is read off the weights: ``threshold``
            (every weight >= threshold is kept) or ``argmax`` (one per layer).
        default_eps: (start, end) of the default eps schedule (decaying exponentially).
        uses_eps: whether ``eps`` changes the weights (else the trace logs eps as 1).
        weights: the numpy reference of the gate formula, :data:`GateFormula`.
        vjp: its vector-Jacobian product, :data:`GateVjp` (what autograd computes in torch).
    """

    name: str
    method: str
    selection: Selection
    default_eps: tuple[float, float]
    uses_eps: bool
    weights: GateFormula
    vjp: GateVjp


GATE_RULES: Final[dict[str, GateRule]] = {
    # eps starts at 0.1 (paper); the end value is chosen here
    "polarized": GateRule(
        "polarized", "FPG-NAS", "threshold", (0.1, 1e-3), True, polarized_weights, _polarized_vjp
    ),
    "softmax": GateRule(
        "softmax", "DARTS", "argmax", (1.0, 1.0), False, softmax_weights, _softmax_vjp
    ),
    # scale 1 -> 100 over the search (chosen here)
    "sigmoid": GateRule(
        "sigmoid", "DNAL", "threshold", (1.0, 0.01), True, sigmoid_weights, _sigmoid_vjp
    ),
}
"""Gate kinds (polarized gates of FPG-NAS, DARTS softmax, DNAL scaled sigmoid) and their facts."""

GATE_SELECTION: Final[dict[str, Selection]] = {k: r.selection for k, r in GATE_RULES.items()}
"""The discretisation rule of each gate kind."""

GATE_ALIASES: Final[dict[str, str]] = {
    "polarised": "polarized",
    "polar": "polarized",
    "fpg": "polarized",
    "fpgnas": "polarized",
    "fpg-nas": "polarized",
    "gated": "polarized",
    "darts": "softmax",
    "dnal": "sigmoid",
    "scaled_sigmoid": "sigmoid",
    "scaled-sigmoid": "sigmoid",
}
"""Other names accepted for the gate kinds (the method each comes from, spellings)."""


def gate_kind(name: str) -> str:
    """The gate kind of a name or alias, ``'unknown'`` when it is none of them.

    Example:
        >>> gate_kind("DNAL"), gate_kind("mystery")
        ('sigmoid', 'unknown')
    """
    key = str(name).strip().lower()
    key = GATE_ALIASES.get(key, key)
    return key if key in GATE_RULES else "unknown"


def gate_name(name: str, where: str | None = None) -> str:
    """The canonical gate kind of ``name``; an unknown name raises (nearest one suggested)."""
    kind = gate_kind(name)
    if kind == "unknown":
        raise unknown_name("gate", str(name), GATE_RULES, where=where)
    return kind


def gate_rule(name: str, where: str | None = None) -> GateRule:
    """The :class:`GateRule` of a gate kind or alias; an unknown name raises."""
    return GATE_RULES[gate_name(name, where)]


def selection_of(gate: str) -> Selection:
    """The discretisation rule of a gate kind (or alias)."""
    return gate_rule(gate).selection


def _no_nan(a: np.ndarray, held: np.ndarray | None = None) -> np.ndarray:
    """Floats with NaN and unheld entries as -1 (never chosen); no copy when there are none."""
    w = np.asarray(a)
    if w.dtype.kind != "f":
        w = w.astype(np.float64)
    bad = np.isnan(w)
    if held is not None and not np.all(held):
        bad = bad | ~np.asarray(held, dtype=bool)
    return np.where(bad, -1.0, w) if bad.any() else w


def select(
    weights: np.ndarray,
    threshold: float | np.ndarray = DEFAULT_THRESHOLD,
    mode: str = "threshold",
    held: np.ndarray | None = None,
) -> np.ndarray:
    """Boolean selection of the same shape as ``weights`` (..., 16, 19), never an empty layer.

    Args:
        weights: candidate weights (gate values or softmax probabilities), in [0, 1].
        threshold: keep weights >= this (``threshold`` mode); may be an array broadcasting
            against ``weights`` (one per row of a sweep).
        mode: ``threshold`` or ``argmax``.
        held: (16, 19) candidates a restricted supernet holds (others are never selected).

    Returns:
        The boolean selection.
    """
    w = _no_nan(weights, held)
    top = w.argmax(axis=-1)  # first maximum: lowest canonical index
    onehot = np.zeros(w.shape, dtype=bool)
    np.put_along_axis(onehot, top[..., None], True, axis=-1)
    if mode == "argmax":
        return onehot
    if mode != "threshold":
        raise unknown_name("mode", mode, SELECTIONS)
    keep = w >= threshold
    return keep | (onehot & ~keep.any(axis=-1, keepdims=True))


def fusion_choice(fusion: np.ndarray, held: np.ndarray | None = None) -> np.ndarray:
    """Index of the fusion chosen (argmax, among the ``held``) per row of (..., 4) probabilities."""
    return _no_nan(fusion, held).argmax(axis=-1)


def mask_ints(selected: np.ndarray) -> list[int]:
    """The 16 layer masks (19-bit integers) of a (16, 19) boolean selection."""
    bits = 1 << np.arange(NUM_CANDIDATES, dtype=np.int64)
    return [int(x) for x in (selected.astype(np.int64) * bits).sum(axis=-1)]
