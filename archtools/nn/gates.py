"""Gate modules: how raw architecture parameters become the weights a layer multiplies by.

One interface, three gates (SPEC section 9), each a :class:`Gate` taking the raw ``alpha``
(16 x 19), the boolean mask of the candidates the supernet holds, and the gate's sharpness
``eps`` at the current step; candidates that are not held get weight 0. The facts of each kind
(name, discretisation rule, default eps schedule, whether eps is used) and the formulas, as a
numpy reference, are :data:`archtools.space.selection.GATE_RULES`; here is the torch formula,
which a test checks against that reference.

Example:
    >>> import torch
    >>> a = torch.ones(2, 3)
    >>> m = torch.tensor([[True, True, False], [True, True, True]])
    >>> get_gate("polarized")(a, m, 0.1)
    tensor([[0.9091, 0.9091, 0.0000],
            [0.9091, 0.9091, 0.9091]])
    >>> get_gate("softmax")(a, m, 1.0).sum(dim=1)
    tensor([1., 1.])
    >>> get_gate("dnal").name, get_gate("darts").selection
    ('sigmoid', 'argmax')
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import torch
from torch import Tensor

from archtools.space.selection import (
    GATE_ALIASES,
    GATE_RULES,
    GateRule,
    Selection,
    gate_name,
)


class Gate(ABC):
    """A gate function ``(alpha, mask, eps) -> weights``.

    Attributes:
        rule: the kind's torch-free facts (:class:`~archtools.space.selection.GateRule`).
        name: registry name (``rule.name``).
        selection: how a discrete architecture is read off the weights: ``threshold``
            (every weight >= threshold is kept) or ``argmax`` (one per layer).
        uses_eps: whether ``eps`` changes the weights.
        default_eps: (start, end) of the default eps schedule (decaying exponentially).
    """

    rule: ClassVar[GateRule]
    name: ClassVar[str]
    selection: ClassVar[Selection]
    uses_eps: ClassVar[bool]
    default_eps: ClassVar[tuple[float, float]]

    def __init_subclass__(cls, kind: str, **kwargs: object) -> None:
        super().__init_subclass__(**kwargs)
        cls.rule = GATE_RULES[kind]
        cls.name = cls.rule.name
        cls.selection = cls.rule.selection
        cls.uses_eps = cls.rule.uses_eps
        cls.default_eps = cls.rule.default_eps

    @abstractmethod
    def weights(self, alpha: Tensor, mask: Tensor, eps: float) -> Tensor:
        """The weights, same shape as ``alpha``, zero where ``mask`` is False."""

    def __call__(self, alpha: Tensor, mask: Tensor, eps: float) -> Tensor:
        """Same as :meth:`weights`."""
        return self.weights(alpha, mask, eps)

    def logged_eps(self, eps: float) -> float:
        """The value of the trace's ``eps`` column (SPEC section 8) for this gate."""
        return float(eps) if self.uses_eps else 1.0


class PolarizedGate(Gate, kind="polarized"):
    """``g(a) = a^2 / (a^2 + eps)`` (the paper's differentiable polarized gate)."""

    def weights(self, alpha: Tensor, mask: Tensor, eps: float) -> Tensor:
        """Polarized gates of the held candidates."""
        a2 = alpha * alpha
        return a2 / (a2 + eps) * mask.to(alpha.dtype)


class SoftmaxGate(Gate, kind="softmax"):
    """DARTS: ``softmax(a)`` over each layer's held candidates (the last dimension)."""

    def weights(self, alpha: Tensor, mask: Tensor, eps: float) -> Tensor:
        """Per-row softmax of the held candidates; 0 for the others."""
        return alpha.masked_fill(~mask, float("-inf")).softmax(dim=-1)


class ScaledSigmoidGate(Gate, kind="sigmoid"):
    """DNAL: ``sigmoid(a / eps)``, the sigmoid scaled by ``1 / eps`` (growing as eps decays)."""

    def weights(self, alpha: Tensor, mask: Tensor, eps: float) -> Tensor:
        """Scaled sigmoid gates of the held candidates."""
        return torch.sigmoid(alpha / eps) * mask.to(alpha.dtype)


GATES: dict[str, type[Gate]] = {g.name: g for g in (PolarizedGate, SoftmaxGate, ScaledSigmoidGate)}
"""Gate classes by name."""
assert set(GATES) == set(GATE_RULES), "gate classes must match archtools.space.selection"
__all__ = ["GATES", "GATE_ALIASES", "Gate", "Selection", "gate_name", "get_gate"]


def get_gate(name: str | Gate) -> Gate:
    """A gate instance from its name, an alias, or a gate (returned as is)."""
    if isinstance(name, Gate):
        return name
    return GATES[gate_name(name)]()
