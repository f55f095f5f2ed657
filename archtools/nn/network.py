"""The ``fpgnas-v1`` network: stem, 16 mixed layers, fusion, head (SPEC section 1).

:class:`Network` built from an :class:`~archtools.space.Arch` is the discrete network (each
layer sums its selected candidates, one fusion). Built without an arch it holds the given
candidates per layer (default: all 19) and a :class:`~archtools.nn.fusion.FusionChoice` of all
four fusions; with no weights every candidate and every fusion counts once, which is what
verification traces (:func:`build_all_candidates_network`).

Module paths: ``stem``, ``layers.<i>.blocks.<candidate>`` (e.g. ``layers.3.blocks.k5_e3_g3``,
``layers.3.blocks.k5_e3_g3.ghost1.primary``), ``fusion`` (discrete) or
``fusion.options.<fusion>`` (choice), ``head``.

Example:
    >>> import torch
    >>> from archtools.space import Arch
    >>> arch = Arch(masks=(1 << 18,) * 16, fusion=0)  # skip everywhere, simple fusion
    >>> net = build_network(arch, keypoints=9).eval()
    >>> with torch.no_grad():
    ...     net(torch.zeros(1, 3, 64, 80)).shape
    torch.Size([1, 9, 16, 20])
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from functools import partial
from typing import Protocol

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from archtools.errors import ArchtoolsError
from archtools.nn.blocks import MixedLayer
from archtools.nn.fusion import FusionBase, FusionChoice, make_fusion
from archtools.nn.ops import ConvBNAct
from archtools.space.arch import Arch
from archtools.space.candidates import CANDIDATE_NAMES
from archtools.space.macro import (
    FUSION_CHANNELS,
    FUSION_TAPS,
    HEAD_KERNEL,
    IN_CHANNELS,
    LAYERS,
    NUM_LAYERS,
    STEM_CHANNELS,
    STEM_KERNEL,
    STEM_STRIDE,
)


class Stem(ConvBNAct):
    """3x3 conv, stride 2, pad 1, no bias, 3 -> 32; BN; SiLU.

    Example:
        >>> import torch
        >>> Stem()(torch.zeros(1, 3, 33, 32)).shape
        torch.Size([1, 32, 17, 16])
    """

    def __init__(self) -> None:
        super().__init__(IN_CHANNELS, STEM_CHANNELS, STEM_KERNEL, stride=STEM_STRIDE, act=True)


class Head(nn.Module):
    """Depthwise 3x3 on 64 ch (pad 1, no bias, BN, SiLU), then a 1x1 conv 64 -> K with bias.

    Args:
        keypoints: number K of heatmaps.

    Attributes:
        dw: the depthwise conv-BN-SiLU.
        out: the 1x1 conv to K heatmaps.

    Example:
        >>> import torch
        >>> Head(9)(torch.zeros(1, 64, 5, 6)).shape
        torch.Size([1, 9, 5, 6])
    """

    def __init__(self, keypoints: int) -> None:
        super().__init__()
        self.dw = ConvBNAct(FUSION_CHANNELS, FUSION_CHANNELS, HEAD_KERNEL, groups=FUSION_CHANNELS)
        self.out = nn.Conv2d(FUSION_CHANNELS, keypoints, 1, bias=True)

    def forward(self, x: Tensor) -> Tensor:
        """Map (N, 64, h, w) to (N, K, h, w)."""
        return self.out(self.dw(x))


def _check_keypoints(keypoints: object) -> int:
    if isinstance(keypoints, bool) or not isinstance(keypoints, int) or keypoints < 1:
        raise ArchtoolsError(f"keypoints must be a positive integer, got {keypoints!r}")
    return keypoints


class Network(nn.Module):
    """The whole network, (N, 3, H, W) -> (N, K, h4, w4) keypoint heatmaps.

    Args:
        arch: a discrete architecture; its layers' selected candidates and its fusion are
            built. None builds ``layer_names`` (default: all 19 candidates on every layer) and a
            :class:`FusionChoice` of all four fusions.
        keypoints: number K of heatmaps.
        layer_names: with ``arch=None``, 16 lists of candidate names, one per layer.

    Attributes:
        arch: the architecture, or None.
        keypoints: K.
        stem: :class:`Stem`.
        layers: ``nn.ModuleList`` of 16 :class:`MixedLayer`.
        fusion: a :class:`FusionBase` (with an arch) or a :class:`FusionChoice`.
        head: :class:`Head`.
        recompute: indices of the searchable layers whose activations are recomputed in the
            backward pass instead of saved (activation checkpointing; the memory plan of
            :mod:`archtools.search.memory` sets it); their batch norms' running statistics are
            updated once per step, in the forward pass, as without recomputation.

    Raises:
        ArchtoolsError: for both ``arch`` and ``layer_names``, a wrong number of layers, an
            empty or duplicate layer, an unknown name or a bad keypoint count.
    """

    fusion: FusionBase | FusionChoice

    def __init__(
        self,
        arch: Arch | None,
        keypoints: int,
        layer_names: Sequence[Sequence[str | int]] | None = None,
    ) -> None:
        super().__init__()
        self.arch = arch
        self.keypoints = _check_keypoints(keypoints)
        names: Sequence[Sequence[str | int]]
        if arch is not None:
            if layer_names is not None:
                raise ArchtoolsError("give an arch or layer_names, not both")
            names = [arch.layer_names(i) for i in range(NUM_LAYERS)]
            self.fusion = make_fusion(arch.fusion)
        else:
            names = [CANDIDATE_NAMES] * NUM_LAYERS if layer_names is None else layer_names
            self.fusion = FusionChoice()
        if len(names) != NUM_LAYERS:
            raise ArchtoolsError(f"expected {NUM_LAYERS} layers, got {len(names)}")
        self.stem = Stem()
        self.layers = nn.ModuleList(
            MixedLayer(lay, n) for lay, n in zip(LAYERS, names, strict=True)
        )
        self.head = Head(self.keypoints)
        self.recompute: set[int] = set()

    def forward(
        self,
        x: Tensor,
        layer_weights: Sequence[Tensor | None] | None = None,
        fusion_weights: Tensor | None = None,
    ) -> Tensor:
        """Compute the heatmaps.

        Args:
            x: (N, 3, H, W) images.
            layer_weights: None, or one entry per layer: None or a 1-D tensor with one weight
                per held candidate (see :class:`MixedLayer`).
            fusion_weights: None, or one weight per held fusion (only with a
                :class:`FusionChoice`).

        Returns:
            (N, K, h4, w4), with h4, w4 = ``archtools.space.propagate(H, W).head_hw``.
        """
        if x.dim() != 4 or x.shape[1] != IN_CHANNELS:
            raise ArchtoolsError(f"expected input (N, {IN_CHANNELS}, H, W), got {tuple(x.shape)}")
        if layer_weights is not None and len(layer_weights) != NUM_LAYERS:
            raise ArchtoolsError(f"expected {NUM_LAYERS} layer weights, got {len(layer_weights)}")
        x = self.stem(x)
        feats: list[Tensor] = []
        for i, layer in enumerate(self.layers):
            w = None if layer_weights is None else layer_weights[i]
            if i in self.recompute and torch.is_grad_enabled():
                contexts = partial(_recompute_contexts, layer)
                x = checkpoint(layer, x, w, use_reentrant=False, context_fn=contexts)
            else:
                x = layer(x, w)
            if i in FUSION_TAPS:
                feats.append(x)
        if isinstance(self.fusion, FusionChoice):
            fused = self.fusion(feats, fusion_weights)
        elif fusion_weights is not None:
            raise ArchtoolsError("fusion weights given but the network has a single fusion")
        else:
            fused = self.fusion(feats)
        return self.head(fused)


@contextlib.contextmanager
def _frozen_batch_norms(module: nn.Module) -> Iterator[None]:
    """Batch norms of ``module`` normalise as usual but leave their running statistics alone."""
    bns = [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    saved = [(m.momentum, None if m.num_batches_tracked is None else m.num_batches_tracked.clone())
             for m in bns]  # fmt: skip
    for m in bns:
        m.momentum = 0.0
    try:
        yield
    finally:
        for m, (momentum, tracked) in zip(bns, saved, strict=True):
            m.momentum = momentum
            if tracked is not None and m.num_batches_tracked is not None:
                m.num_batches_tracked.copy_(tracked)


@torch.no_grad()
def balance_fusion_inputs(net: Network, x: Tensor) -> list[float]:
    """Rescale the fusion's four 1x1 projections so that each output has unit std on ``x``.

    A data-dependent initialisation (in the manner of LSUV, Mishkin & Matas 2016), part of the
    training recipe, not of the architecture: it changes no shape, FLOPs or parameter count.
    Why: a layer's output is the sum of its candidates (SPEC section 2), and every
    stride-1 candidate adds its input back, so a layer keeping three such candidates triples
    the identity path; at initialisation the deepest tap (S6, 2x2 at a 64x64 input) can then
    reach the fusion's sum at 30-50x the scale of the finest (S1), and the heatmap starts as an
    upsampled 2x2 map that the network must first learn to turn down (the committed study's
    slowest run). Balanced, the four taps start alike. Batch-norm statistics are left as they
    were (the forward pass runs in training mode with frozen running statistics).

    Args:
        net: a discrete network (a single fusion).
        x: (N, 3, H, W) images, e.g. the first training batch.

    Returns:
        The factor each projection was scaled by, finest first (1 / its output's std).

    Raises:
        ArchtoolsError: for a network holding several fusions (a supernet).

    Example:
        >>> import torch
        >>> from archtools.space import Arch
        >>> _ = torch.manual_seed(0)
        >>> net = build_network(Arch(masks=(1 | 1 << 18,) * 16, fusion=0), keypoints=9).train()
        >>> x = torch.randn(2, 3, 32, 32)
        >>> scales = balance_fusion_inputs(net, x)
        >>> stds = []
        >>> hooks = [p.register_forward_hook(lambda m, i, o: stds.append(round(float(o.std()), 3)))
        ...          for p in net.fusion.proj]
        >>> with torch.no_grad():
        ...     _ = net(x)
        >>> len(scales), stds
        (4, [1.0, 1.0, 1.0, 1.0])
    """
    fusion = net.fusion
    if not isinstance(fusion, FusionBase):
        raise ArchtoolsError("balancing the fusion's inputs needs a network with one fusion")
    stds: list[float] = []
    hooks = [p.register_forward_hook(lambda _m, _i, out: stds.append(float(out.float().std())))
             for p in fusion.proj]  # fmt: skip
    try:
        with _frozen_batch_norms(net):
            net(x)
    finally:
        for h in hooks:
            h.remove()
    scales = [1.0 / s if s > 0 else 1.0 for s in stds]
    for proj, k in zip(fusion.proj, scales, strict=True):
        assert isinstance(proj, nn.Conv2d)
        proj.weight.mul_(k)
        if proj.bias is not None:
            proj.bias.mul_(k)
    return scales


def _recompute_contexts(
    layer: nn.Module,
) -> tuple[contextlib.AbstractContextManager[None], contextlib.AbstractContextManager[None]]:
    """Checkpoint contexts: the forward pass as usual, the recomputation with frozen BN stats."""
    return contextlib.nullcontext(), _frozen_batch_norms(layer)


class SpecLike(Protocol):
    """What :func:`build_network` needs of a spec (e.g. ``archtools.spec.ArchSpec``)."""

    keypoints: int

    def to_arch(self) -> Arch:
        """The spec's architecture."""
        ...


def build_network(spec_or_arch: Arch | SpecLike, keypoints: int | None = None) -> Network:
    """Build the discrete network of an architecture or a spec.

    Args:
        spec_or_arch: an :class:`Arch` (then ``keypoints`` is required) or an object with
            ``.to_arch()`` and ``.keypoints`` (an ``ArchSpec``).
        keypoints: number of heatmaps; for a spec, overrides its ``keypoints``.

    Returns:
        The network (in training mode, as ``nn.Module`` starts).

    Raises:
        ArchtoolsError: for a missing or bad keypoint count or an object that is neither.

    Example:
        >>> from archtools.space import Arch
        >>> len(build_network(Arch((1,) * 16, 2), keypoints=11).layers)
        16
    """
    if isinstance(spec_or_arch, Arch):
        if keypoints is None:
            raise ArchtoolsError("build_network(Arch) needs keypoints")
        return Network(spec_or_arch, keypoints)
    if not (hasattr(spec_or_arch, "to_arch") and hasattr(spec_or_arch, "keypoints")):
        raise ArchtoolsError(
            f"expected an Arch or a spec with to_arch() and keypoints, got "
            f"{type(spec_or_arch).__name__}"
        )
    k = spec_or_arch.keypoints if keypoints is None else keypoints
    return Network(spec_or_arch.to_arch(), k)


def build_all_candidates_network(keypoints: int) -> Network:
    """Every layer holds all 19 candidates; the fusion is a :class:`FusionChoice` of all four.

    With no weights, forward sums every candidate and every fusion, so one fvcore trace gives
    every per-candidate figure by module path (``layers.<i>.blocks.<name>``,
    ``fusion.options.<name>``, ``stem``, ``head``).

    Example:
        >>> net = build_all_candidates_network(9)
        >>> len(net.layers[3].blocks), list(net.fusion.options)[-1]
        (19, 'attention')
    """
    return Network(None, keypoints)
