"""The op list of every part of the network, as pure functions of shapes.

A registry maps each candidate kind (``block``, ``skip``) and each fusion to a builder with one
signature, ``(prefix, cin, cout, stride, in_hw, out_hw, **params) -> list[Op]``; the
parameters come from the candidate registry (:mod:`archtools.space.candidates`), so there is no
``if/elif`` on names. Structure follows SPEC sections 1-3 (written independently of the
modules in :mod:`archtools.nn`; :mod:`archtools.verify` holds the two together).

Example:
    >>> from archtools.space import LAYERS, propagate
    >>> ls = propagate(64, 64).layers[0]
    >>> ops = candidate_ops(LAYERS[0], "k3_e1_g3", ls.in_hw, ls.out_hw)
    >>> ops[0].path
    'layer0.k3_e1_g3.ghost1.primary.conv'
"""

from __future__ import annotations

from collections.abc import Callable

from archtools.errors import unknown_name
from archtools.flops.ops import (
    Op,
    activation,
    adaptive_avg_pool,
    batchnorm2d,
    conv2d,
    elementwise,
    reduction,
    upsample_bilinear,
)
from archtools.space.candidates import (
    FUSION_NAMES,
    FUSION_SE_REDUCED,
    BlockCandidate,
    get_candidate,
    ghost_primary,
    se_reduced,
)
from archtools.space.macro import (
    FUSION_CHANNELS,
    HEAD_KERNEL,
    IN_CHANNELS,
    STEM_CHANNELS,
    STEM_KERNEL,
    LayerDef,
)
from archtools.space.shapes import NetworkShapes

HW = tuple[int, int]


def ghost_ops(prefix: str, cin: int, cout: int, kernel: int, hw: HW, act: bool) -> list[Op]:
    """GhostModule (ratio 2): 1x1 primary conv + BN (+act), depthwise cheap conv + BN (+act)."""
    p = ghost_primary(cout)
    ops = [
        conv2d(f"{prefix}.primary.conv", cin, p, 1, hw),
        batchnorm2d(f"{prefix}.primary.bn", p, hw),
        conv2d(f"{prefix}.cheap.conv", p, p, kernel, hw, groups=p),
        batchnorm2d(f"{prefix}.cheap.bn", p, hw),
    ]
    if act:
        ops += [
            activation(f"{prefix}.primary.act", p, hw),
            activation(f"{prefix}.cheap.act", p, hw),
        ]
    return ops


def se_ops(prefix: str, channels: int, reduced: int, hw: HW) -> list[Op]:
    """Squeeze-Excite: global pool, 1x1 conv (bias), SiLU, 1x1 conv (bias), sigmoid, multiply."""
    one = (1, 1)
    return [
        adaptive_avg_pool(f"{prefix}.pool", channels, hw),
        conv2d(f"{prefix}.reduce", channels, reduced, 1, one, bias=True),
        activation(f"{prefix}.act", reduced, one),
        conv2d(f"{prefix}.expand", reduced, channels, 1, one, bias=True),
        activation(f"{prefix}.gate", channels, one, act="sigmoid"),
        elementwise(f"{prefix}.mul", channels, hw),
    ]


def block_ops(
    prefix: str,
    cin: int,
    cout: int,
    stride: int,
    in_hw: HW,
    out_hw: HW,
    *,
    kernel: int,
    expansion: int,
    ghost_kernel: int,
) -> list[Op]:
    """Inverted bottleneck ``kK_eE_gG`` (SPEC section 2)."""
    mid = cin * expansion
    ops = ghost_ops(f"{prefix}.ghost1", cin, mid, ghost_kernel, in_hw, act=True)
    ops += [
        conv2d(f"{prefix}.dw.conv", mid, mid, kernel, out_hw, groups=mid),
        batchnorm2d(f"{prefix}.dw.bn", mid, out_hw),
        activation(f"{prefix}.dw.act", mid, out_hw),
    ]
    ops += se_ops(f"{prefix}.se", mid, se_reduced(cin), out_hw)
    ops += ghost_ops(f"{prefix}.ghost2", mid, cout, ghost_kernel, out_hw, act=False)
    if stride == 1 and cin == cout:
        ops.append(elementwise(f"{prefix}.residual", cout, out_hw))
    return ops


def skip_ops(prefix: str, cin: int, cout: int, stride: int, in_hw: HW, out_hw: HW) -> list[Op]:
    """``skip``: identity, or a 1x1 strided projection + BN when the shape changes."""
    if stride == 1 and cin == cout:
        return []
    return [
        conv2d(f"{prefix}.proj.conv", cin, cout, 1, out_hw),
        batchnorm2d(f"{prefix}.proj.bn", cout, out_hw),
    ]


CandidateBuilder = Callable[..., list[Op]]


def _builder(c: BlockCandidate) -> tuple[CandidateBuilder, dict[str, int]]:
    if c.is_skip:
        return skip_ops, {}
    assert c.kernel is not None and c.expansion is not None and c.ghost_kernel is not None
    return block_ops, {"kernel": c.kernel, "expansion": c.expansion, "ghost_kernel": c.ghost_kernel}


def candidate_ops(layer: LayerDef, candidate: str | int, in_hw: HW, out_hw: HW) -> list[Op]:
    """Ops of one candidate on one layer."""
    c = get_candidate(candidate)
    fn, params = _builder(c)
    return fn(
        f"layer{layer.index}.{c.name}", layer.cin, layer.cout, layer.stride, in_hw, out_hw, **params
    )


def _fusion_common(prefix: str, shapes: NetworkShapes) -> list[Op]:
    out_hw = shapes.fusion_hw
    ops: list[Op] = []
    for i, (c, hw) in enumerate(shapes.fusion_inputs):
        ops.append(conv2d(f"{prefix}.proj{i}", c, FUSION_CHANNELS, 1, hw, bias=True))
        if i:  # the finest input is not resized
            ops.append(upsample_bilinear(f"{prefix}.resize{i}", FUSION_CHANNELS, out_hw, in_hw=hw))
    ops += [elementwise(f"{prefix}.sum{i}", FUSION_CHANNELS, out_hw) for i in range(1, 4)]
    return ops


def _fusion_simple(prefix: str, hw: HW) -> list[Op]:
    return []


def _fusion_dilated(prefix: str, hw: HW) -> list[Op]:
    c = FUSION_CHANNELS
    return [
        conv2d(f"{prefix}.conv", c, c, 3, hw),
        batchnorm2d(f"{prefix}.bn", c, hw),
        activation(f"{prefix}.act", c, hw),
    ]


def _fusion_se(prefix: str, hw: HW) -> list[Op]:
    return se_ops(f"{prefix}.se", FUSION_CHANNELS, FUSION_SE_REDUCED, hw)


def _fusion_attention(prefix: str, hw: HW) -> list[Op]:
    c = FUSION_CHANNELS
    return [
        reduction(f"{prefix}.mean", c, hw),
        reduction(f"{prefix}.max", c, hw),
        conv2d(f"{prefix}.conv", 2, 1, 7, hw, bias=True),
        activation(f"{prefix}.gate", 1, hw, act="sigmoid"),
        elementwise(f"{prefix}.mul", c, hw),
    ]


FUSION_BUILDERS: dict[str, Callable[[str, HW], list[Op]]] = {
    "simple": _fusion_simple,
    "dilated": _fusion_dilated,
    "se": _fusion_se,
    "attention": _fusion_attention,
}
assert tuple(FUSION_BUILDERS) == FUSION_NAMES, "fusion builders must follow FUSION_NAMES"


def fusion_ops(fusion: str | int, shapes: NetworkShapes) -> list[Op]:
    """Ops of one fusion candidate (its own projections and resizes included)."""
    name = FUSION_NAMES[fusion] if isinstance(fusion, int) else fusion
    if name not in FUSION_BUILDERS:
        raise unknown_name("fusion", name, FUSION_NAMES)
    prefix = f"fusion.{name}"
    return _fusion_common(prefix, shapes) + FUSION_BUILDERS[name](prefix, shapes.fusion_hw)


def stem_ops(shapes: NetworkShapes) -> list[Op]:
    """Stem: 3x3 conv stride 2 (no bias) 3 -> 32, BN, SiLU."""
    hw = shapes.stem_out
    return [
        conv2d("stem.conv", IN_CHANNELS, STEM_CHANNELS, STEM_KERNEL, hw, input_grad=False),
        batchnorm2d("stem.bn", STEM_CHANNELS, hw),
        activation("stem.act", STEM_CHANNELS, hw),
    ]


def head_ops(shapes: NetworkShapes, keypoints: int) -> list[Op]:
    """Head: depthwise 3x3 on 64 (no bias), BN, SiLU, then 1x1 conv 64 -> K with bias."""
    hw, c = shapes.head_hw, FUSION_CHANNELS
    return [
        conv2d("head.dw.conv", c, c, HEAD_KERNEL, hw, groups=c),
        batchnorm2d("head.dw.bn", c, hw),
        activation("head.dw.act", c, hw),
        conv2d("head.out", c, keypoints, 1, hw, bias=True),
    ]


def layer_sum_ops(layer: LayerDef, n_selected: int, out_hw: HW) -> list[Op]:
    """The additions that sum a layer's selected candidates (0 FLOPs under fvcore)."""
    return [
        elementwise(f"layer{layer.index}.sum{j}", layer.cout, out_hw) for j in range(1, n_selected)
    ]
