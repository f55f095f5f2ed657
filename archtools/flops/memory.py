"""Analytic training memory of the network: parameters, gradients, optimiser, saved activations.

A training step holds the parameters, their gradients, the optimiser's state and, between the
forward and the backward pass, the tensors that autograd saves for the backward pass. This
module computes each from shapes alone (torch-free, beside the FLOPs of the same ops), layer
by layer, for the naive implementation of :mod:`archtools.nn` (the discrete network and the
naive supernet run the same modules); :mod:`archtools.flops.memplan` turns it into a plan.

What autograd saves, op by op (the rules of torch's derivatives, checked in
``tests/test_memory.py`` against a ``saved_tensors_hooks`` count of unique storages):

- a convolution saves its input (and its weight, a parameter, or under AMP the weight's
  half-precision copy, which counts here);
- batch norm in training saves its input and two per-channel float32 statistics;
- SiLU saves its input, sigmoid its output, a product both factors, ``amax`` its input and
  result; ``cat``, slicing, additions, means and bilinear resizing save no tensor;
- a Ghost module's output is a slice of its concatenation, so what saves it keeps the whole
  ``2 * ceil(cout / 2)`` channels;
- a weighted sum (supernet) saves each term, a plain sum (discrete network) none;
- the loss (MSE on the heatmaps) saves the head's output in float32 and the target.

A storage saved by several ops counts once, in the part where it is first saved: a layer's
input in that layer (the stem's output in layer 0, layer 15's output in the fusion).

Under AMP (``bf16`` or ``fp16`` autocast) activations are 2 bytes and the convolutions save
half-precision copies of their weights; parameters, gradients, optimiser state and the
batch-norm statistics stay float32.

Example:
    >>> m = training_memory(64, 64, 2)
    >>> m.param_count
    49865868
    >>> round(m.saved_activation_bytes / 2**20, 1), m.layers[1].name
    (241.4, 'layer0')
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from archtools.errors import ArchtoolsError
from archtools.flops.network_ops import (
    candidate_ops,
    fusion_ops,
    head_ops,
    stem_ops,
)
from archtools.flops.ops import Op, OpKind
from archtools.space.arch import Arch, names_from_mask
from archtools.space.candidates import (
    FULL_MASK,
    FUSION_NAMES,
    FUSION_SE_REDUCED,
    NUM_CANDIDATES,
    NUM_FUSIONS,
    get_candidate,
    ghost_primary,
    se_reduced,
)
from archtools.space.macro import FUSION_CHANNELS, FUSION_TAPS, IN_CHANNELS, NUM_LAYERS
from archtools.space.shapes import LayerShape, NetworkShapes, propagate

AMP_MODES: tuple[str, ...] = ("off", "bf16", "fp16")
"""Autocast modes: off (float32 activations), bf16 or fp16 (2-byte activations)."""
FLOAT32 = 4
HALF = 2
ADAMW_STATES = 2
"""Float32 tensors AdamW keeps per parameter (``exp_avg``, ``exp_avg_sq``)."""
BN_STAT_TENSORS = 2
"""Per-channel float32 tensors batch norm saves in training (mean and inverse std)."""

HW = tuple[int, int]


def _px(hw: HW) -> int:
    return hw[0] * hw[1]


def activation_bytes(amp: str) -> int:
    """Bytes of one activation element under an autocast mode.

    Example:
        >>> activation_bytes("off"), activation_bytes("bf16")
        (4, 2)
    """
    if amp not in AMP_MODES:
        raise ArchtoolsError(f"amp must be one of {', '.join(AMP_MODES)}, got {amp!r}")
    return FLOAT32 if amp == "off" else HALF


@dataclass
class PartMemory:
    """What autograd saves in one part of the network (stem, a layer, fusion, head, loss).

    Attributes:
        name: ``stem``, ``layer0`` .. ``layer15``, ``fusion``, ``head`` or ``loss``.
        act_elems: saved activation elements per sample (2 or 4 bytes each).
        f32_elems: saved float32 elements per sample that stay float32 under AMP (the loss).
        stat_bytes: batch-independent float32 bytes saved (batch-norm statistics).
        conv_params: convolution parameters (weights and biases) of the part; under AMP their
            half-precision copies are saved.
        input_elems: elements per sample of the part's input (what a recomputed part keeps).
    """

    name: str
    act_elems: int = 0
    f32_elems: int = 0
    stat_bytes: int = 0
    conv_params: int = 0
    input_elems: int = 0

    def saved_bytes(self, batch: int, amp: str) -> int:
        """Bytes this part saves for a batch under an autocast mode."""
        b = activation_bytes(amp)
        weights = HALF * self.conv_params if amp != "off" else 0
        return batch * (self.act_elems * b + self.f32_elems * FLOAT32) + self.stat_bytes + weights


class _Saver:
    """Accumulates one part's saved elements (helpers mirror the modules of archtools.nn)."""

    def __init__(self, part: PartMemory) -> None:
        self.part = part

    def act(self, channels: int, hw: HW, count: int = 1) -> None:
        self.part.act_elems += count * channels * _px(hw)

    def bn(self, channels: int, hw: HW, act: bool) -> None:
        """A BN on a conv's output (saved), + SiLU on the BN's output (saved)."""
        self.act(channels, hw, 2 if act else 1)
        self.part.stat_bytes += BN_STAT_TENSORS * channels * FLOAT32

    def ghost(self, cout: int, hw: HW, act: bool) -> None:
        """A Ghost module but its input (counted by the caller: it is shared) and its cat."""
        p = ghost_primary(cout)
        self.bn(p, hw, act)  # primary conv out (BN input), (BN out: the SiLU's input)
        self.act(p, hw)  # the primary half (SiLU or BN out): the cheap conv's input
        self.bn(p, hw, act)  # cheap conv out, (cheap BN out: the cheap SiLU's input)

    def se(self, channels: int, reduced: int) -> None:
        """Squeeze-Excite: pooled, reduced (SiLU input), SiLU out, sigmoid out; ``x`` counted."""
        self.act(channels, (1, 1), 2)  # pooled (reduce's input), sigmoid output (mul's factor)
        self.act(reduced, (1, 1), 2)  # reduce output (SiLU input), SiLU output (expand input)


def _ops_params(ops: Sequence[Op]) -> tuple[int, int]:
    """(conv parameters, other parameters) of an op list (FLOPs records carry params)."""
    conv = sum(o.params for o in ops if o.kind is OpKind.conv)
    return conv, sum(o.params for o in ops) - conv


def _layer_part(shape: LayerShape, mask: int, weighted: bool) -> tuple[PartMemory, list[Op]]:
    lay = shape.layer
    part = PartMemory(f"layer{lay.index}", input_elems=lay.cin * _px(shape.in_hw))
    s = _Saver(part)
    s.act(lay.cin, shape.in_hw)  # the layer's input (every candidate's first conv saves it)
    ops: list[Op] = []
    for name in names_from_mask(mask):
        c = get_candidate(name)
        ops += candidate_ops(lay, name, shape.in_hw, shape.out_hw)
        out_c = lay.cout
        if c.is_skip:
            if lay.has_identity:
                continue  # identity: the term is the input (counted); a product saves it
            s.bn(lay.cout, shape.out_hw, act=False)  # projection conv out; BN out is the term
            if weighted:
                s.act(lay.cout, shape.out_hw)
            continue
        assert c.expansion is not None
        mid = lay.cin * c.expansion
        s.ghost(mid, shape.in_hw, act=True)
        s.act(2 * ghost_primary(mid), shape.in_hw)  # ghost1's cat: the dw conv's input
        s.bn(mid, shape.out_hw, act=True)  # dw conv out, BN out (SiLU input)
        s.act(mid, shape.out_hw)  # SiLU out: the SE product's factor
        s.se(mid, se_reduced(lay.cin))
        s.act(mid, shape.out_hw)  # SE out: ghost2's primary conv input
        s.ghost(out_c, shape.out_hw, act=False)
        if weighted:  # the term: ghost2's cat (a slice of it), or the residual sum
            s.act(lay.cout if lay.has_identity else 2 * ghost_primary(out_c), shape.out_hw)
    return part, ops


def _fusion_part(shapes: NetworkShapes, fusions: Sequence[int], weighted: bool) -> PartMemory:
    hw = shapes.fusion_hw
    c = FUSION_CHANNELS
    last = FUSION_TAPS[-1]
    part = PartMemory("fusion", input_elems=sum(ch * _px(h) for ch, h in shapes.fusion_inputs))
    s = _Saver(part)
    s.act(shapes.layers[last].layer.cout, shapes.layers[last].out_hw)  # the last tap
    for f in fusions:
        name = FUSION_NAMES[f]
        # the merged map m (projections summed; interpolation and sums save nothing) is
        # saved by what refines it; the refined output by the weighted sum
        if name == "simple":
            s.act(c, hw, 1 if weighted else 0)
        elif name == "dilated":
            s.act(c, hw)  # m: the conv's input
            s.bn(c, hw, act=True)
            s.act(c, hw, 1 if weighted else 0)
        elif name == "se":
            s.act(c, hw)  # m: the product's factor
            s.se(c, FUSION_SE_REDUCED)
            s.act(c, hw, 1 if weighted else 0)
        elif name == "attention":
            s.act(c, hw)  # m: amax's input and the product's factor
            s.act(1, hw, 4)  # amax result, cat (conv input, 2 ch), sigmoid output
            s.act(c, hw, 1 if weighted else 0)
        else:  # a fusion added to the space must be modelled here
            raise ArchtoolsError(f"no memory model for fusion {name!r}")
    return part


def _fixed_parts(shapes: NetworkShapes, keypoints: int) -> tuple[PartMemory, ...]:
    stem = PartMemory("stem", input_elems=IN_CHANNELS * _px(shapes.input_hw))
    s = _Saver(stem)
    s.act(IN_CHANNELS, shapes.input_hw)  # the image (under AMP: its half copy)
    s.bn(stem_ops(shapes)[0].elems // _px(shapes.stem_out), shapes.stem_out, act=True)
    head = PartMemory("head", input_elems=FUSION_CHANNELS * _px(shapes.head_hw))
    s = _Saver(head)
    s.act(FUSION_CHANNELS, shapes.head_hw)  # the fused map: the dw conv's input
    s.bn(FUSION_CHANNELS, shapes.head_hw, act=True)
    s.act(FUSION_CHANNELS, shapes.head_hw)  # SiLU out: the 1x1 conv's input
    loss = PartMemory("loss", f32_elems=2 * keypoints * _px(shapes.head_hw))  # output, target
    return stem, head, loss


@dataclass
class TrainingMemory:
    """The memory of a training step, by kind and by part (batch and AMP applied).

    Attributes:
        height, width, batch, keypoints, amp: what it is for.
        supernet: True for the weighted supernet (False: a discrete network).
        param_count: parameters (weights, and the architecture parameters of a supernet).
        param_bytes: float32 parameters.
        grad_bytes: float32 gradients (one per parameter).
        optimizer_bytes: AdamW state (two float32 tensors per parameter).
        buffer_bytes: batch-norm running statistics and counters.
        parts: the parts, in forward order (``stem``, ``layer0`` .. ``layer15``, ``fusion``,
            ``head``, ``loss``).
    """

    height: int
    width: int
    batch: int
    keypoints: int
    amp: str
    supernet: bool
    param_count: int
    param_bytes: int
    grad_bytes: int
    optimizer_bytes: int
    buffer_bytes: int
    parts: tuple[PartMemory, ...] = field(default_factory=tuple)

    @property
    def layers(self) -> tuple[PartMemory, ...]:
        """Alias of :attr:`parts` (``stem``, the 16 layers, ``fusion``, ``head``, ``loss``)."""
        return self.parts

    def part_bytes(self) -> dict[str, int]:
        """Saved bytes of each part."""
        return {p.name: p.saved_bytes(self.batch, self.amp) for p in self.parts}

    @property
    def saved_activation_bytes(self) -> int:
        """Bytes autograd saves between the forward and the backward pass."""
        return sum(self.part_bytes().values())

    @property
    def state_bytes(self) -> int:
        """Parameters, gradients, optimiser state and buffers."""
        return self.param_bytes + self.grad_bytes + self.optimizer_bytes + self.buffer_bytes


def _parse_fusions(fusions: Sequence[int] | None) -> tuple[int, ...]:
    out = tuple(range(len(FUSION_NAMES))) if fusions is None else tuple(sorted(set(fusions)))
    if not out or any(not 0 <= f < len(FUSION_NAMES) for f in out):
        raise ArchtoolsError(f"fusions must be distinct indices 0..3, got {fusions!r}")
    return out


def training_memory(
    height: int,
    width: int,
    batch: int,
    *,
    keypoints: int = 9,
    arch: Arch | None = None,
    allowed: Sequence[int] | None = None,
    fusions: Sequence[int] | None = None,
    amp: str = "off",
) -> TrainingMemory:
    """The memory of one training step of the naive implementation.

    Args:
        height: input height.
        width: input width.
        batch: images per step (per process).
        keypoints: heatmaps K.
        arch: a discrete network (each layer sums its selected candidates, no weights); None:
            the supernet (every held candidate and fusion, weighted).
        allowed: the supernet's held candidates, one mask per layer (default: all 19).
        fusions: the supernet's held fusions, indices (default: all four).
        amp: ``off``, ``bf16`` or ``fp16``.

    Returns:
        The figures (see :class:`TrainingMemory`).

    Raises:
        ArchtoolsError: bad batch, amp, masks or fusions.
    """
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ArchtoolsError(f"batch size must be a positive integer, got {batch!r}")
    activation_bytes(amp)
    shapes = propagate(height, width)
    weighted = arch is None
    if arch is not None:
        if allowed is not None or fusions is not None:
            raise ArchtoolsError("give an arch or the supernet's allowed/fusions, not both")
        masks: Sequence[int] = arch.masks
        fus: tuple[int, ...] = (arch.fusion,)
    else:
        masks = [FULL_MASK] * NUM_LAYERS if allowed is None else list(allowed)
        fus = _parse_fusions(fusions)
    if len(masks) != NUM_LAYERS or any(not 0 < m <= FULL_MASK for m in masks):
        raise ArchtoolsError(f"expected {NUM_LAYERS} non-empty candidate masks, got {masks!r}")
    stem, head, loss = _fixed_parts(shapes, keypoints)
    ops: list[Op] = [*stem_ops(shapes), *head_ops(shapes, keypoints)]
    stem.conv_params = _ops_params(stem_ops(shapes))[0]
    head.conv_params = _ops_params(head_ops(shapes, keypoints))[0]
    layers = []
    for shape, mask in zip(shapes.layers, masks, strict=True):
        part, lops = _layer_part(shape, mask, weighted)
        part.conv_params = _ops_params(lops)[0]
        ops += lops
        layers.append(part)
    fusion = _fusion_part(shapes, fus, weighted)
    fops = [o for f in fus for o in fusion_ops(f, shapes)]
    fusion.conv_params = _ops_params(fops)[0]
    ops += fops
    params = sum(o.params for o in ops)
    if weighted:
        params += NUM_LAYERS * NUM_CANDIDATES + NUM_FUSIONS  # alpha (16 x 19), fusion_alpha
    bns = [o for o in ops if o.kind is OpKind.batchnorm]
    buffers = sum(o.params * FLOAT32 + 8 for o in bns)  # running mean, var; int64 counter
    return TrainingMemory(
        height=height, width=width, batch=batch, keypoints=keypoints, amp=amp,
        supernet=weighted, param_count=params, param_bytes=FLOAT32 * params,
        grad_bytes=FLOAT32 * params, optimizer_bytes=ADAMW_STATES * FLOAT32 * params,
        buffer_bytes=buffers, parts=(stem, *layers, fusion, head, loss),
    )  # fmt: skip


def memory_dict(m: TrainingMemory) -> dict[str, Any]:
    """The figures as JSON-ready data (bytes; ``layers``: per-part saved bytes)."""
    return {
        "height": m.height, "width": m.width, "batch": m.batch, "amp": m.amp,
        "network": "supernet" if m.supernet else "discrete", "param_count": m.param_count,
        "param_bytes": m.param_bytes, "grad_bytes": m.grad_bytes,
        "optimizer_bytes": m.optimizer_bytes, "buffer_bytes": m.buffer_bytes,
        "saved_activation_bytes": m.saved_activation_bytes, "layers": m.part_bytes(),
        "total_bytes": m.state_bytes + m.saved_activation_bytes,
    }  # fmt: skip
