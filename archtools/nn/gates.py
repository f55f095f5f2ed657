"""Gate functions: how raw architecture parameters become the weights a layer multiplies by.

One interface, three gates (SPEC section 9), each a :class:`Gate` taking the raw ``alpha``
(16 x 19), the boolean mask of the candidates the supernet holds, and the gate's sharpness
``eps`` at the current step; candidates that are not held get weight 0.

- ``polarized`` (FPG-NAS, the paper): ``g(a) = a^2 / (a^2 + eps)``; independent gates, any
  subset may stay on; discretised by a threshold.
- ``softmax`` (DARTS): ``softmax(a)`` over the held candidates of a layer; ``eps`` is unused
  (logged as 1, the softmax temperature); discretised by the argmax.
- ``sigmoid`` (DNAL): the scaled sigmoid ``sigmoid(a / eps)``, i.e. ``sigmoid(beta * a)`` with
  the scale ``beta = 1 / eps`` growing over the search as ``eps`` decays; independent gates,
  discretised by a threshold.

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

from archtools.space.selection import GATE_ALIASES, GATE_SELECTION, Selection, gate_name


class Gate(ABC):
    """A gate function ``(alpha, mask, eps) -> weights``.

    Attributes:
        name: registry name.
        selection: how a discrete architecture is read off the weights: ``threshold``
            (every weight >= threshold is kept) or ``argmax`` (one per layer).
        uses_eps: whether ``eps`` changes the weights.
        default_eps: (start, end) of the default eps schedule (decaying exponentially).
    """

    name: ClassVar[str]
    selection: ClassVar[Selection]
    uses_eps: ClassVar[bool] = True
    default_eps: ClassVar[tuple[float, float]]

    @abstractmethod
    def weights(self, alpha: Tensor, mask: Tensor, eps: float) -> Tensor:
        """The weights, same shape as ``alpha``, zero where ``mask`` is False."""

    def __call__(self, alpha: Tensor, mask: Tensor, eps: float) -> Tensor:
        """Same as :meth:`weights`."""
        return self.weights(alpha, mask, eps)

    def logged_eps(self, eps: float) -> float:
        """The value of the trace's ``eps`` column (SPEC section 8) for this gate."""
        return float(eps) if self.uses_eps else 1.0


class PolarizedGate(Gate):
    """``g(a) = a^2 / (a^2 + eps)`` (the paper's differentiable polarized gate)."""

    name = "polarized"
    selection = GATE_SELECTION["polarized"]
    default_eps = (0.1, 1e-3)  # eps starts at 0.1 (paper); the end value is chosen here

    def weights(self, alpha: Tensor, mask: Tensor, eps: float) -> Tensor:
        """Polarized gates of the held candidates."""
        a2 = alpha * alpha
        return a2 / (a2 + eps) * mask.to(alpha.dtype)


class SoftmaxGate(Gate):
    """DARTS: ``softmax(a)`` over each layer's held candidates (the last dimension)."""

    name = "softmax"
    selection = GATE_SELECTION["softmax"]
    uses_eps = False
    default_eps = (1.0, 1.0)

    def weights(self, alpha: Tensor, mask: Tensor, eps: float) -> Tensor:
        """Per-row softmax of the held candidates; 0 for the others."""
        return alpha.masked_fill(~mask, float("-inf")).softmax(dim=-1)


class ScaledSigmoidGate(Gate):
    """DNAL: ``sigmoid(a / eps)``, the sigmoid scaled by ``1 / eps`` (growing as eps decays)."""

    name = "sigmoid"
    selection = GATE_SELECTION["sigmoid"]
    default_eps = (1.0, 0.01)  # scale 1 -> 100 over the search (chosen here)

    def weights(self, alpha: Tensor, mask: Tensor, eps: float) -> Tensor:
        """Scaled sigmoid gates of the held candidates."""
        return torch.sigmoid(alpha / eps) * mask.to(alpha.dtype)


GATES: dict[str, type[Gate]] = {g.name: g for g in (PolarizedGate, SoftmaxGate, ScaledSigmoidGate)}
"""Gate classes by name."""
assert set(GATES) == set(GATE_SELECTION), "gate classes must match archtools.space.selection"
__all__ = ["GATES", "GATE_ALIASES", "Gate", "Selection", "gate_name", "get_gate"]


def get_gate(name: str | Gate) -> Gate:
    """A gate instance from its name, an alias, or a gate (returned as is)."""
    if isinstance(name, Gate):
        return name
    return GATES[gate_name(name)]()
