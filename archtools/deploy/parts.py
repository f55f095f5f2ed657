"""The network cut into parts that export and time alone: stem, candidates, adds, fusion, head.

A :class:`Part` is a module, the example inputs it runs on and a name that says where it sits
(``stem``, ``layer 3 candidate k5_e3_g3``, ``layer 3 add``, ``fusion attention``, ``head``).
Two sources of parts: :func:`space_parts` builds every part of the space at one resolution
(freshly initialised; what a latency table measures, keyed as :mod:`archtools.flops.latency_table`
keys them), and :func:`network_parts` cuts a built network (its own weights; what an export
failure is narrowed down with and what the per-part breakdown of a measurement times).

Example:
    >>> parts = space_parts(64, 64, 9)
    >>> parts[0].name, parts[1].name
    ('overhead', 'stem')
    >>> len({p.key for p in parts})  # layers of equal shapes share their parts
    242
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from archtools.flops.latency_table import (
    OVERHEAD_KEY,
    add_key,
    candidate_key,
    fusion_key,
    head_key,
    stem_key,
)
from archtools.nn import (
    FusionBase,
    FusionChoice,
    Head,
    MixedLayer,
    Network,
    Stem,
    make_block,
    make_fusion,
)
from archtools.space.candidates import CANDIDATE_NAMES, FUSION_NAMES
from archtools.space.macro import FUSION_CHANNELS, FUSION_TAPS, IN_CHANNELS
from archtools.space.shapes import LayerShape, NetworkShapes, propagate


@dataclass
class Part:
    """A module that exports and runs alone.

    Attributes:
        name: where it sits in the network (used in error messages and breakdowns).
        key: its latency-table key (empty for the parts of a network).
        module: the module, in eval mode.
        inputs: example inputs (batch 1 unless built otherwise).
    """

    name: str
    key: str
    module: nn.Module
    inputs: tuple[Tensor, ...]


class Add(nn.Module):
    """``a + b``: the cost of combining two candidates' outputs in one layer."""

    def forward(self, a: Tensor, b: Tensor) -> Tensor:
        """Add."""
        return a + b


class Overhead(nn.Module):
    """``x + 1`` on one number: what one runtime call costs beyond the work."""

    def forward(self, x: Tensor) -> Tensor:
        """Add one."""
        return x + 1.0


class FusionPart(nn.Module):
    """A fusion taking its four inputs as separate arguments (exporters take tensors, not lists).

    Example:
        >>> from archtools.nn import make_fusion
        >>> f = FusionPart(make_fusion("se"))
        >>> xs = [torch.zeros(1, c, 4, 4) for c in (24, 40, 112, 320)]
        >>> f(*xs).shape
        torch.Size([1, 64, 4, 4])
    """

    def __init__(self, fusion: FusionBase | FusionChoice) -> None:
        super().__init__()
        self.fusion = fusion

    def forward(self, a: Tensor, b: Tensor, c: Tensor, d: Tensor) -> Tensor:
        """Fuse the four maps."""
        return self.fusion([a, b, c, d])


def _rand(batch: int, c: int, hw: tuple[int, int], gen: torch.Generator) -> Tensor:
    return torch.randn(batch, c, *hw, generator=gen)


def fusion_inputs(shapes: NetworkShapes, batch: int, gen: torch.Generator) -> tuple[Tensor, ...]:
    """Random inputs of the fusion's four taps at these shapes."""
    return tuple(_rand(batch, c, hw, gen) for c, hw in shapes.fusion_inputs)


def stem_part(s: NetworkShapes, batch: int, gen: torch.Generator) -> Part:
    """The stem at these shapes."""
    return Part("stem", stem_key(s), Stem(), (_rand(batch, IN_CHANNELS, s.input_hw, gen),))


def candidate_part(ls: LayerShape, name: str, batch: int, gen: torch.Generator) -> Part:
    """One candidate on one layer, fed a random input of the layer's input shape."""
    x = _rand(batch, ls.layer.cin, ls.in_hw, gen)
    blk = make_block(name, ls.layer)
    return Part(f"layer {ls.layer.index} candidate {name}", candidate_key(ls, name), blk, (x,))


def add_part(ls: LayerShape, batch: int, gen: torch.Generator) -> Part:
    """One addition of two outputs of a layer."""
    y = _rand(batch, ls.layer.cout, ls.out_hw, gen)
    return Part(f"layer {ls.layer.index} add", add_key(ls), Add(), (y, y.clone()))


def fusion_part(s: NetworkShapes, k: int, batch: int, gen: torch.Generator) -> Part:
    """Fusion ``k`` on random taps of these shapes."""
    mod = FusionPart(make_fusion(k))
    return Part(f"fusion {FUSION_NAMES[k]}", fusion_key(k, s), mod, fusion_inputs(s, batch, gen))


def head_part(s: NetworkShapes, keypoints: int, batch: int, gen: torch.Generator) -> Part:
    """The head with ``keypoints`` heatmaps."""
    x = _rand(batch, FUSION_CHANNELS, s.head_hw, gen)
    return Part("head", head_key(s, keypoints), Head(keypoints), (x,))


def overhead_part() -> Part:
    """The trivial model whose run time is one call's overhead."""
    return Part("overhead", OVERHEAD_KEY, Overhead(), (torch.zeros(1, 1),))


def space_parts(
    height: int, width: int, keypoints: int, batch: int = 1, seed: int = 0
) -> list[Part]:
    """Every part of the space at one resolution, one per table key (first occurrence kept).

    Order: overhead, stem, per layer its 19 candidates then its add, the 4 fusions, the head.
    """
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    s = propagate(height, width)
    parts = [overhead_part(), stem_part(s, batch, gen)]
    seen = {p.key for p in parts}
    for ls in s.layers:
        for name in CANDIDATE_NAMES:
            if candidate_key(ls, name) not in seen:
                parts.append(candidate_part(ls, name, batch, gen))
                seen.add(parts[-1].key)
        if add_key(ls) not in seen:
            parts.append(add_part(ls, batch, gen))
            seen.add(parts[-1].key)
    parts += [fusion_part(s, k, batch, gen) for k in range(len(FUSION_NAMES))]
    parts.append(head_part(s, keypoints, batch, gen))
    for p in parts:
        p.module.eval()
    return parts


def _trace(net: Network, x: Tensor) -> Iterator[tuple[str, nn.Module, tuple[Tensor, ...]]]:
    """The network's parts in order, each with the input it sees on ``x``."""
    with torch.no_grad():
        yield "stem", net.stem, (x,)
        h = net.stem(x)
        feats: list[Tensor] = []
        for i, layer in enumerate(net.layers):
            yield f"layer {i}", layer, (h,)
            h = layer(h)
            if i in FUSION_TAPS:
                feats.append(h)
        fusion = f"fusion {getattr(net.fusion, 'name', 'choice')}"
        yield fusion, FusionPart(net.fusion), tuple(feats)
        yield "head", net.head, (net.fusion(feats),)


def network_parts(net: Network, x: Tensor, split_layers: bool = False) -> list[Part]:
    """A built network's parts on input ``x``: stem, each layer, fusion, head (its weights).

    With ``split_layers`` each layer is given as its candidates one by one
    (``layer i candidate name``) followed by the layer as a whole (``layer i``), which is how
    an export failure is narrowed down to the part that fails.
    """
    parts: list[Part] = []
    for name, mod, inputs in _trace(net.eval(), x):
        if split_layers and isinstance(mod, MixedLayer):
            for cand, blk in mod.blocks.items():
                parts.append(Part(f"{name} candidate {cand}", "", blk, inputs))
        parts.append(Part(name, "", mod, inputs))
    return parts
