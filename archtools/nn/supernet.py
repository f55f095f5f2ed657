"""The gated supernet of the search (SPEC sections 2, 5 and 9): the naive implementation.

A :class:`Supernet` holds a :class:`~archtools.nn.network.Network` whose 16 layers hold all 19
candidates (or a restricted set) and whose fusion is a :class:`~archtools.nn.fusion.FusionChoice`
of the four (or a restricted set), plus the architecture parameters: ``alpha`` (16 x 19, one per
candidate; entries of candidates that are not held are never used) and ``fusion_alpha`` (4).
All start at 1 (the paper, and the baselines as their papers do).

``forward(x)`` computes every held candidate on its own and sums them weighted by the live
gate weights ``x_{l+1} = sum_i w_li b_li(x_l)``, and the fusion's outputs weighted by a
Gumbel-softmax sample of ``softmax(fusion_alpha)`` in training mode (its probabilities in eval
mode). This is the straightforward reference; a faster implementation must compute the same
function and keep this interface: ``arch_parameters()``, ``weight_parameters()``,
``candidate_weights()`` (16 x 19), ``fusion_weights()``, ``fusion_probs()``, ``forward(x,
fusion_weights=None)``.

The gate's sharpness ``eps`` and the Gumbel temperature ``tau`` are plain attributes that the
trainer sets from its schedules every step.

Example:
    >>> import torch
    >>> from archtools.space import CANDIDATE_NAMES
    >>> net = Supernet(9, allowed=["k3_e1_g3", "skip"], fusions=["simple"]).eval()
    >>> w = net.candidate_weights().detach()
    >>> w.shape, round(float(w[0, 0]), 4), float(w[0, 1])
    (torch.Size([16, 19]), 0.9091, 0.0)
    >>> int(net.mask.sum()), [n for n, m in zip(CANDIDATE_NAMES, net.mask[0]) if m]
    (32, ['k3_e1_g3', 'skip'])
    >>> with torch.no_grad():
    ...     net(torch.zeros(1, 3, 32, 32)).shape
    torch.Size([1, 9, 8, 8])
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from archtools.errors import ArchtoolsError
from archtools.nn.backend import ImplChoice, choose_impl
from archtools.nn.fused.layer import (
    CHECKPOINT_MODES,
    DEFAULT_CHECKPOINT,
    CheckpointMode,
    apply_live,
    to_fast,
)
from archtools.nn.fused.options import FusedOptions
from archtools.nn.fusion import FusionChoice
from archtools.nn.gates import Gate, get_gate
from archtools.nn.network import Network
from archtools.space.arch import names_from_mask
from archtools.space.candidates import FUSION_NAMES, NUM_CANDIDATES, NUM_FUSIONS
from archtools.space.macro import NUM_LAYERS
from archtools.space.searchspace import SearchSpace

ALPHA_INIT = 1.0
"""Initial value of every architecture parameter (the paper)."""
DEFAULT_EPS = 0.1
"""The polarized gate's initial eps (the paper)."""
DEFAULT_TAU = 1.0
"""Gumbel-softmax temperature before the trainer sets one."""

Allowed = Iterable[str] | Sequence[Iterable[str]] | SearchSpace | None


def _space(allowed: Allowed, fusions: Iterable[str | int] | None) -> SearchSpace:
    if isinstance(allowed, SearchSpace):
        if fusions is not None:
            raise ArchtoolsError("give fusions inside the SearchSpace, not beside it")
        return allowed
    return SearchSpace.restricted(allowed, fusions)


class Supernet(nn.Module):
    """Stem, 16 gated mixed layers, a Gumbel-softmax fusion choice, head.

    Args:
        keypoints: number K of heatmaps.
        allowed: candidates held: None (all 19 on every layer), one list of names for every
            layer, 16 lists, or a :class:`~archtools.space.SearchSpace` (which also restricts
            the fusions).
        gate: ``polarized`` (default), ``softmax`` or ``sigmoid`` (or a :class:`Gate`).
        fusions: fusion names held (default all four; not with a SearchSpace).
        alpha_init: initial value of every architecture parameter.
        impl: an :class:`~archtools.nn.backend.ImplChoice` (what the training loop passes,
            from :func:`~archtools.nn.backend.choose_impl`), or ``auto`` (default: naive,
            as nothing is measured here; a search times both at its start:
            :mod:`archtools.search.implprobe`), ``naive`` (every candidate run on its own)
            or ``fused`` (alias ``fast``: :mod:`archtools.nn.fused`, the same function fused).
        activations: what the fused layers keep for the backward pass (``lean``, the
            default, ``all``, ``auto`` or ``none``: :mod:`archtools.nn.fused.layer`).
        device: the device an ``impl`` string is chosen for (default CPU); the supernet is
            still built on the CPU (move it with ``.to``).

    Attributes:
        space: the (restricted) search space held.
        choice: the :class:`~archtools.nn.backend.ImplChoice` the layers were built by.
        impl: ``naive`` or ``fused`` (``choice.impl``).
        gate: the gate function.
        eps: the gate's current sharpness (set by the trainer).
        tau: the current Gumbel-softmax temperature (set by the trainer).
        net: the :class:`Network` (its parameters are the weights).
        alpha: (16, 19) architecture parameters of the candidates.
        fusion_alpha: (4,) architecture parameters of the fusions.
        mask: (16, 19) bool buffer, True where a candidate is held.
        live: (16, 19) bool buffer, held and not pruned (:meth:`set_live`; not in the
            ``state_dict``: the trainer checkpoints its pruner).
        fusion_mask: (4,) bool buffer.

    Raises:
        ArchtoolsError: bad keypoints, candidate or fusion names.
    """

    mask: Tensor
    live: Tensor
    fusion_mask: Tensor
    fusion_index: Tensor
    held_index: Tensor

    def __init__(
        self,
        keypoints: int,
        allowed: Allowed = None,
        gate: str | Gate = "polarized",
        fusions: Iterable[str | int] | None = None,
        alpha_init: float = ALPHA_INIT,
        impl: str | ImplChoice = "auto",
        activations: str = DEFAULT_CHECKPOINT,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.space = _space(allowed, fusions)
        self.gate = get_gate(gate)
        self.eps = DEFAULT_EPS
        self.tau = DEFAULT_TAU
        layer_names = [names_from_mask(m) for m in self.space.allowed]
        self.layer_sizes = [len(n) for n in layer_names]
        self.net = Network(None, keypoints, layer_names)
        if activations not in CHECKPOINT_MODES:
            modes = ", ".join(CHECKPOINT_MODES)
            raise ArchtoolsError(f"activations must be one of {modes}, got {activations!r}")
        if isinstance(impl, ImplChoice):
            self.choice = impl
        else:
            where = torch.device("cpu") if device is None else device
            self.choice = choose_impl(where, requested=impl, activations=activations)
        self.impl = self.choice.impl
        if self.impl == "fused":  # same parameters and state_dict; fused forward
            options = FusedOptions(native=self.choice.native)
            to_fast(self.net, checkpoint=cast(CheckpointMode, activations), options=options)
        if len(self.space.fusions) < NUM_FUSIONS:  # hold only the allowed fusions
            self.net.fusion = FusionChoice([FUSION_NAMES[f] for f in self.space.fusions])
        mask = torch.tensor(
            [[bool(m >> j & 1) for j in range(NUM_CANDIDATES)] for m in self.space.allowed]
        )
        self.register_buffer("mask", mask, persistent=False)
        self.register_buffer("live", mask.clone(), persistent=False)
        fmask = torch.tensor([f in self.space.fusions for f in range(NUM_FUSIONS)])
        self.register_buffer("fusion_mask", fmask, persistent=False)
        # positions of the held fusions: gathered by index, not by the mask (no host sync)
        self.register_buffer("fusion_index", fmask.nonzero().flatten(), persistent=False)
        # (layer, candidate) positions of the held blocks, flattened in the layers' order
        self.register_buffer("held_index", mask.flatten().nonzero().flatten(), persistent=False)
        self.alpha = nn.Parameter(torch.full((NUM_LAYERS, NUM_CANDIDATES), float(alpha_init)))
        self.fusion_alpha = nn.Parameter(torch.full((NUM_FUSIONS,), float(alpha_init)))

    @property
    def keypoints(self) -> int:
        """K."""
        return self.net.keypoints

    def arch_parameters(self) -> list[nn.Parameter]:
        """The architecture parameters: ``[alpha, fusion_alpha]``."""
        return [self.alpha, self.fusion_alpha]

    def weight_parameters(self) -> Iterator[nn.Parameter]:
        """The network's weights (every parameter but the architecture parameters)."""
        return self.net.parameters()

    def candidate_weights(self) -> Tensor:
        """(16, 19) live gate weights at the current ``eps``; 0 where not held or pruned.

        A pruned candidate's weight is 0: what its layer multiplies its output by (SPEC
        section 8), so it leaves the output, the expected-FLOPs term and the trace alike.
        The gate is evaluated over the held candidates (a softmax is not renormalised).
        """
        return self.gate(self.alpha, self.mask, self.eps) * self.live.to(self.alpha.dtype)

    def set_live(self, live: Tensor) -> None:
        """Prune: only the held candidates ``live`` (16 x 19 bool) marks take part from now on.

        The fast layers stop running the others (their parameters get no gradients); naive
        layers still run them, multiplied by weight 0 (the same function).

        Raises:
            ArchtoolsError: a bad shape, or a layer left without a live candidate.
        """
        if live.shape != self.mask.shape:
            raise ArchtoolsError(f"expected live {tuple(self.mask.shape)}, got {tuple(live.shape)}")
        new = live.detach().to(self.live.device, torch.bool) & self.mask
        if not bool(new.any(dim=1).all()):
            raise ArchtoolsError("every layer needs at least one live candidate")
        self.live.copy_(new)
        apply_live(list(self.net.layers), new.cpu())

    def fusion_probs(self) -> Tensor:
        """(4,) ``softmax(fusion_alpha)`` over the held fusions; 0 for the others."""
        return self.fusion_alpha.masked_fill(~self.fusion_mask, float("-inf")).softmax(dim=0)

    def fusion_weights(self, sample: bool | None = None) -> Tensor:
        """(4,) fusion weights: a Gumbel-softmax sample at temperature ``tau`` or the probs.

        Args:
            sample: draw a Gumbel-softmax sample (default: in training mode only).
        """
        if not (self.training if sample is None else sample):
            return self.fusion_probs()
        logits = self.fusion_alpha.masked_fill(~self.fusion_mask, float("-inf"))
        return F.gumbel_softmax(logits, tau=self.tau, hard=False, dim=0)

    def forward(self, x: Tensor, fusion_weights: Tensor | None = None) -> Tensor:
        """Heatmaps (N, K, h4, w4) under the live weights.

        Args:
            x: (N, 3, H, W) images.
            fusion_weights: (4,) fusion weights to use (e.g. the sample that the FLOPs term
                also uses); default :meth:`fusion_weights`.
        """
        p = self.fusion_weights() if fusion_weights is None else fusion_weights
        if tuple(p.shape) != (NUM_FUSIONS,):
            raise ArchtoolsError(f"expected {NUM_FUSIONS} fusion weights, got {tuple(p.shape)}")
        held = self.candidate_weights().flatten()[self.held_index]
        layer_weights: list[Tensor | None] = list(torch.split(held, self.layer_sizes))
        return self.net(x, layer_weights, p.index_select(0, self.fusion_index))

    def extra_repr(self) -> str:
        """Gate and size of the held space."""
        return f"gate={self.gate.name}, held={int(self.mask.sum())}, fusions={self.space.fusions}"
