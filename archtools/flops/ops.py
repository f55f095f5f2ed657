"""Per-primitive cost records: pure functions of shapes.

Each primitive returns one :class:`Op` with the raw quantities (``macs``, the multiply-adds of
a convolution or linear layer; ``elems``, the element count the op's rule is stated in;
``params``) and the facts every counting dialect reads: bias, groups, batch-norm affine,
activation kind, module or functional call, upsampling size and input. A
:class:`~archtools.flops.conventions.Convention` turns an Op into FLOPs
(:mod:`archtools.flops.dialects` holds the rules; :mod:`archtools.verify` proves each against
its tool).

Shapes are batch 1. Formulas accept floats in ``macs``-producing arguments only through the
tables (weights multiply finished per-candidate figures), so all counts here are exact ints.

Example:
    >>> op = conv2d("c", cin=16, cout=32, kernel=3, out_hw=(8, 8), groups=1, bias=False)
    >>> op.macs == 32 * 16 * 9 * 64, op.params
    (True, 4608)
    >>> batchnorm2d("bn", 32, (8, 8)).elems
    2048
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class OpKind(str, Enum):
    """Kinds of primitive op; conventions assign each a rule."""

    conv = "conv"
    linear = "linear"
    batchnorm = "batchnorm"
    adaptive_avg_pool = "adaptive_avg_pool"
    upsample_bilinear = "upsample_bilinear"
    activation = "activation"
    elementwise = "elementwise"
    reduction = "reduction"


@dataclass(frozen=True)
class Op:
    """One primitive op at one place of the network (batch 1).

    Besides the raw quantities, an op records what any dialect's rule reads (the facts of how
    :mod:`archtools.nn` computes it), so every dialect is a pure function of the op list.

    Attributes:
        path: dotted location, e.g. ``layer3.k5_e3_g3.ghost1.primary.conv``.
        kind: the op kind.
        macs: multiply-adds M (conv and linear; 0 otherwise).
        elems: the element count the kind's rule is stated in (output elements of a conv,
            input elements for batch norm, activations and pooling, output elements for
            upsampling and element-wise ops, input elements of a reduction).
        params: learnable parameters (conv weight + bias; batch-norm weight + bias).
        bias: the conv or linear layer adds a bias (B = ``elems`` bias outputs).
        groups: convolution groups.
        input_grad: the conv's input requires grad in training (False for the first conv,
            whose input is the image).
        affine: batch norm with weight and bias.
        channels: channels of a batch norm (torchinfo counts per channel).
        act: activation kind: ``silu`` or ``sigmoid`` (``""`` for other kinds).
        call: ``module`` (an ``nn.Module`` such as ``nn.SiLU``) or ``functional``
            (``F.adaptive_avg_pool2d``, ``F.interpolate``, tensor operators).
        sized: an upsampling called with ``size=`` (False: ``scale_factor=``).
        out_hw: spatial output size (upsampling).
        in_elems: input elements (upsampling).
    """

    path: str
    kind: OpKind
    macs: int = 0
    elems: int = 0
    params: int = 0
    bias: bool = False
    groups: int = 1
    input_grad: bool = True
    affine: bool = True
    channels: int = 0
    act: str = ""
    call: str = "module"
    sized: bool = True
    out_hw: tuple[int, int] = (0, 0)
    in_elems: int = 0

    @property
    def bias_outputs(self) -> int:
        """B: the bias additions of a conv or linear layer (its output elements when biased)."""
        return self.elems if self.bias else 0


def _numel(c: int, hw: tuple[int, int]) -> int:
    return c * hw[0] * hw[1]


def conv2d(
    path: str,
    cin: int,
    cout: int,
    kernel: int,
    out_hw: tuple[int, int],
    *,
    groups: int = 1,
    bias: bool = False,
    input_grad: bool = True,
) -> Op:
    """A 2-D convolution (square kernel, ``nn.Conv2d``) producing ``cout`` x ``out_hw``."""
    weight = cout * (cin // groups) * kernel * kernel
    return Op(
        path,
        OpKind.conv,
        macs=weight * out_hw[0] * out_hw[1],
        elems=_numel(cout, out_hw),
        params=weight + (cout if bias else 0),
        bias=bias,
        groups=groups,
        input_grad=input_grad,
    )


def batchnorm2d(path: str, channels: int, hw: tuple[int, int], *, affine: bool = True) -> Op:
    """``nn.BatchNorm2d`` on ``channels`` x ``hw`` (the mode is the count's, not the op's)."""
    return Op(
        path,
        OpKind.batchnorm,
        elems=_numel(channels, hw),
        params=2 * channels if affine else 0,
        affine=affine,
        channels=channels,
    )


def adaptive_avg_pool(path: str, channels: int, in_hw: tuple[int, int]) -> Op:
    """``F.adaptive_avg_pool2d(x, 1)`` (functional) of ``channels`` x ``in_hw``."""
    return Op(path, OpKind.adaptive_avg_pool, elems=_numel(channels, in_hw), call="functional")


def upsample_bilinear(
    path: str,
    channels: int,
    out_hw: tuple[int, int],
    *,
    in_hw: tuple[int, int] = (0, 0),
    sized: bool = True,
) -> Op:
    """``F.interpolate(..., mode="bilinear")`` from ``in_hw`` to ``channels`` x ``out_hw``."""
    return Op(
        path,
        OpKind.upsample_bilinear,
        elems=_numel(channels, out_hw),
        call="functional",
        sized=sized,
        out_hw=out_hw,
        in_elems=_numel(channels, in_hw),
    )


def activation(path: str, channels: int, hw: tuple[int, int], act: str = "silu") -> Op:
    """An activation module (``nn.SiLU`` or ``nn.Sigmoid``) on ``channels`` x ``hw``."""
    return Op(path, OpKind.activation, elems=_numel(channels, hw), act=act)


def elementwise(path: str, channels: int, hw: tuple[int, int]) -> Op:
    """An element-wise binary operator (``+``, ``*``) with output ``channels`` x ``hw``."""
    return Op(path, OpKind.elementwise, elems=_numel(channels, hw), call="functional")


def reduction(path: str, channels: int, hw: tuple[int, int]) -> Op:
    """A reduction over channels (``torch.mean``, ``torch.amax``) of ``channels`` x ``hw``."""
    return Op(path, OpKind.reduction, elems=_numel(channels, hw), call="functional")
