"""Batch norm + SiLU and depthwise-conv pieces of the lean path (:mod:`archtools.nn.fused.lean`).

Each piece takes the layer's :class:`~archtools.nn.fused.options.FusedOptions`: on CPU
float32, where the options allow it and the native kernels are available
(:mod:`archtools.nn.fused.kernels`), the native kernel runs; otherwise aten's
(``native_batch_norm``, ``silu_backward``, ``convolution_backward``). Either way the batch
norms' running statistics advance as ``BatchNorm2d.forward`` advances them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from archtools.nn.fused import kernels
from archtools.nn.fused.ops import (
    CHANNELS_LAST,
    bn_momentum,
    depthwise_weight_grad,
    from_rows,
    to_rows,
)
from archtools.nn.fused.options import DEFAULT_OPTIONS, FusedOptions

_aten = torch.ops.aten


@dataclass(frozen=True)
class BNPart:
    """Channels ``lo:hi`` of a ``BatchNorm2d`` that a concatenated group holds, in order."""

    bn: nn.BatchNorm2d
    lo: int
    hi: int



@dataclass(frozen=True)
class LeanSpec:
    """Static description of one lean chunk call (shapes, kernels, BN bookkeeping).

    Attributes:
        widths: Ghost-primary width ``w_i`` of each candidate (its expansion is ``2 w_i``).
        reduced: Squeeze-Excite bottleneck width of each candidate.
        q: Ghost-primary width of the projection (its output is ``2 q``).
        kernel: main depthwise kernel K (the largest of a merged chunk, to which the
            others' weights are zero-padded).
        main_groups: ``(end channel, true kernel)`` of the main depthwise conv's channel
            ranges in a half (one range but in a merged chunk, whose candidates are ordered
            by K).
        cheap_kernel: kernel of the (padded) Ghost cheap conv.
        cheap_groups: ``(end channel, true kernel)`` of the cheap conv's channel ranges
            (consecutive runs of candidates with the same cheap kernel).
        stride: stride of the main depthwise conv.
        eps: batch-norm epsilon.
        groups: BN parts of the four normalised tensors (``z1``, ``c1``, ``d_p``, ``d_c``).
        recompute: keep only the chunk's input (and the batch statistics) for the backward
            pass, which recomputes ``z1``, ``c1``, ``d_p`` and ``d_c`` (the 1x1 product and
            three depthwise convs) from it.
        options: the code paths to take (:class:`~archtools.nn.fused.options.FusedOptions`).
    """

    widths: tuple[int, ...]
    reduced: tuple[int, ...]
    q: int
    kernel: int
    main_groups: tuple[tuple[int, int], ...]
    cheap_kernel: int
    cheap_groups: tuple[tuple[int, int], ...]
    stride: int
    eps: float
    groups: tuple[tuple[BNPart, ...], ...]
    recompute: bool = False
    options: FusedOptions = DEFAULT_OPTIONS



def stats(
    rows: Tensor, parts: Sequence[BNPart], eps: float, opts: FusedOptions
) -> tuple[Tensor, Tensor]:
    """Batch (mean, inverse std) of ``rows``; advances the parts' running statistics.

    On CPU float32 with the native kernels (:mod:`archtools.nn.fused.kernels`) one statistics
    pass; otherwise aten's batch-norm kernel. Either way the running statistics then advance
    as ``BatchNorm2d.forward`` does (unbiased variance,
    :func:`~archtools.nn.fused.ops.bn_momentum`).
    """
    if opts.uses_native(rows):
        return given_stats(*kernels.bn_stats(rows), parts, eps, rows.shape[0])
    _, mean, invstd = _aten.native_batch_norm(rows, None, None, None, None, True, 0.0, eps)
    advance_running(parts, mean, invstd.pow(-2) - eps, rows.shape[0])
    return mean, invstd


def given_stats(
    mean: Tensor | None, var: Tensor | None, parts: Sequence[BNPart], eps: float, count: int
) -> tuple[Tensor, Tensor]:
    """:func:`stats` from a batch mean and biased variance of ``count`` rows summed elsewhere
    (:func:`~archtools.nn.fused.kernels.bn_stats`, :func:`~archtools.nn.fused.kernels.dw_act`)."""
    assert mean is not None and var is not None
    advance_running(parts, mean, var, count)
    return mean, torch.rsqrt(var + eps)



def affine(gamma: Tensor, beta: Tensor, mean: Tensor, invstd: Tensor) -> tuple[Tensor, Tensor]:
    """(scale, shift) of a batch norm with the given statistics."""
    scale = gamma * invstd
    return scale, beta - mean * scale


def norm(rows: Tensor, gamma: Tensor, beta: Tensor, mean: Tensor, invstd: Tensor) -> Tensor:
    """``BN(rows)`` from given batch statistics, one elementwise pass."""
    scale, shift = affine(gamma, beta, mean, invstd)
    return torch.addcmul(shift, rows, scale)


def bn_act(
    rows: Tensor,
    gamma: Tensor,
    beta: Tensor,
    parts: Sequence[BNPart],
    eps: float,
    opts: FusedOptions,
) -> tuple[Tensor, Tensor, Tensor]:
    """``silu(BN(rows))`` with batch statistics (:func:`stats`), and those statistics.

    Returns:
        (activation, batch mean, batch inverse standard deviation).
    """
    mean, invstd = stats(rows, parts, eps, opts)
    return act(rows, gamma, beta, mean, invstd, opts), mean, invstd


def advance_running(parts: Sequence[BNPart], mean: Tensor, var: Tensor, count: int) -> None:
    """Advance each part's running statistics by the batch ``mean`` and biased ``var``.

    ``(1 - momentum) * running + momentum * batch``, as ``BatchNorm2d`` computes it, for all
    parts in two multi-tensor (``torch._foreach_*``) calls.
    """
    momentum = bn_momentum(parts[0].bn)
    unbiased = var * (count / max(count - 1, 1))
    running: list[Tensor] = []
    batch: list[Tensor] = []
    off = 0
    for p in parts:
        k = p.hi - p.lo
        rm, rv = p.bn.running_mean, p.bn.running_var
        if rm is not None and rv is not None:
            running += [rm[p.lo : p.hi], rv[p.lo : p.hi]]
            batch += [mean[off : off + k], unbiased[off : off + k]]
        off += k
    if running:
        torch._foreach_mul_(running, 1.0 - momentum)
        torch._foreach_add_(running, batch, alpha=momentum)



def dw(x4: Tensor, w: Tensor, stride: int) -> Tensor:
    """Depthwise conv (pad K // 2) of a channels-last tensor, channels-last."""
    out = F.conv2d(x4, w, None, stride, w.shape[-1] // 2, 1, x4.shape[1])
    return out.contiguous(memory_format=CHANNELS_LAST)


def dw_back(
    g4: Tensor, x4: Tensor, w: Tensor, stride: int, opts: FusedOptions
) -> tuple[Tensor, Tensor]:
    """(input gradient, weight gradient) of a depthwise conv, pad K // 2."""
    k = w.shape[-1]
    p = k // 2
    gw = depthwise_weight_grad(g4, x4, k, stride, p, opts.native)
    return dw_input_grad(g4, x4, w, stride, opts), gw


def dw_input_grad(g4: Tensor, x4: Tensor, w: Tensor, stride: int, opts: FusedOptions) -> Tensor:
    """Input gradient of a depthwise conv (pad K // 2), channels-last.

    At stride 1 it is the forward conv of ``g4`` with the flipped kernel, which oneDNN runs
    15-40% faster than its backward-data kernel (measured on the AVX-512 CPU); on large
    planes (``opts.native_conv_min_px``) the native :func:`~archtools.nn.fused.kernels.dw_act`
    runs it.
    """
    k, c = w.shape[-1], x4.shape[1]
    p = k // 2
    if stride == 1:
        g4 = g4.contiguous(memory_format=CHANNELS_LAST)
        n, _, h, wd = g4.shape
        if h * wd >= opts.native_conv_min_px and opts.uses_native(g4):  # native
            flipped = [(w.flip(-1, -2), 1)]
            [(gx, _, _)] = kernels.dw_act(to_rows(g4), (n, h, wd), None, None, flipped, False)
            return from_rows(gx, n, h, wd)
        return dw(g4, w.flip(-1, -2), 1)
    gx = _aten.convolution_backward(
        g4, x4, w, None, [stride] * 2, [p, p], [1, 1], False, [0, 0], c, [True, False, False]
    )[0]
    return gx.contiguous(memory_format=CHANNELS_LAST)


def ranged_dw_back(
    g4: Tensor,
    x4: Tensor,
    w: Tensor,
    groups: tuple[tuple[int, int], ...],
    stride: int,
    opts: FusedOptions,
) -> tuple[Tensor, Tensor]:
    """:func:`dw_back` of a depthwise conv whose narrower kernels are zero-padded to ``w``'s.

    ``groups``: ``(end channel, true kernel)`` of consecutive channel ranges (the Ghost cheap
    convs of kernels 3 and 5; the main depthwise convs of a merged chunk, kernels 3, 5 and 7).
    The weight gradient of a range with a narrower kernel is that kernel's (the padded taps'
    gradient is dropped by the padding's backward anyway), computed in place on the range by
    the native kernel; elsewhere the whole padded gradient is computed.
    """
    k = w.shape[-1]
    if len(groups) == 1 or not opts.uses_native(x4):
        return dw_back(g4, x4, w, stride, opts)
    parts, lo = [], 0
    for hi, kk in groups:
        part = kernels.dw_weight_grad(g4, x4, kk, stride, kk // 2, (lo, hi))
        d = (k - kk) // 2
        parts.append(F.pad(part, [d, d, d, d]) if d else part)
        lo = hi
    return dw_input_grad(g4, x4, w, stride, opts), torch.cat(parts)


def weight_grad_1x1(g: Tensor, x: Tensor) -> Tensor:
    """``g^T x`` (P, Cin): the weight gradient of a 1x1 conv from rows ``g`` (R, P), ``x`` (R, Cin).

    With many rows (R >= 4 P: the large early layers) MKL forms ``x^T g`` and a transposed
    copy faster than ``g^T x`` directly (32768 x 320 x 32: 4.2 against 7.8 ms on the AVX-512
    CPU); with
    few rows and wide P the other way round (128 x 9600 x 320: 3.2 against 10.5 ms).
    """
    if g.shape[0] >= 4 * g.shape[1]:
        return torch.mm(x.t(), g).t().contiguous()
    return torch.mm(g.t(), x)



def act(
    rows: Tensor, gamma: Tensor, beta: Tensor, mean: Tensor, invstd: Tensor, opts: FusedOptions
) -> Tensor:
    """``silu(BN(rows))`` from given batch statistics (the backward's recompute)."""
    if opts.uses_native(rows):
        return kernels.silu_affine(rows, *affine(gamma, beta, mean, invstd))
    return F.silu(norm(rows, gamma, beta, mean, invstd))


def bn_act_back(
    ga: Tensor,
    rows: Tensor,
    gamma: Tensor,
    beta: Tensor,
    mean: Tensor,
    invstd: Tensor,
    eps: float,
    opts: FusedOptions,
    ga2: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Gradients (input, gamma, beta) of ``silu(BN(rows))`` with batch statistics.

    ``ga2``: a second gradient of the activation (one that feeds two convolutions), added to
    ``ga``; its memory may be reused for the result.
    """
    if opts.uses_native(rows):
        return kernels.bn_silu_backward(ga, rows, gamma, beta, mean, invstd, ga2=ga2)
    if ga2 is not None:
        ga = ga + ga2
    gy = _aten.silu_backward(ga, norm(rows, gamma, beta, mean, invstd))
    gz, gg, gb = _aten.native_batch_norm_backward(
        gy, rows, gamma, None, None, mean, invstd, True, eps, [True, True, True]
    )
    return gz, gg, gb

