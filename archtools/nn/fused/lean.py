"""The lean training path of the fast layer: a hand-written backward that keeps conv outputs only.

Under autograd, one inverted-bottleneck candidate keeps about five tensors of its expansion
width for the backward pass (each BN's input, each SiLU's input, each conv's input, the
Squeeze-Excite product), and the fused layer adds concatenation copies and gradient
accumulations on top. :class:`LeanExpand` computes the expansion part of a chunk (candidates
sharing the depthwise kernel K; see :mod:`archtools.nn.fused.layer`) as ONE autograd function:

    z1 (the Ghost-expansion 1x1 output) -> BN + SiLU = prim -> cheap depthwise -> c1
    -> BN + SiLU = cheap;  main depthwise KxK of prim and of cheap -> d_p, d_c
    -> BN + SiLU -> Squeeze-Excite -> Ghost-projection 1x1 -> z2

and saves only the raw outputs of its convolutions (``z1``, ``c1``, ``d_p``, ``d_c``), the
per-channel batch statistics and the (small) pooled vectors. Its backward recomputes each
BN + SiLU from the saved raw tensor (elementwise passes; no matrix product is run twice)
and applies the backward kernels directly (the native ones of :mod:`archtools.nn.fused.kernels`
on float32, aten's ``native_batch_norm_backward``, ``silu_backward`` and
``convolution_backward`` otherwise). No concatenation of the expansion is ever made: the
main depthwise conv runs on the primary half and on the cheap half of every candidate's
expansion separately (a depthwise conv is per channel), and the Ghost cheap convs of
kernel 3 run as kernel 5 with zero-padded weights (their weight gradient is computed as a
3x3 one on their channel range), so each stage is one op. A merged chunk
(:data:`archtools.nn.fused.layer.MERGE_PX`) pads its main depthwise kernels to the largest the
same way (``LeanSpec.main_groups``).

Three refinements for the large early layers:

- on planes of at least :data:`DW_ACT_MIN_PX` pixels the three depthwise convs run in
  :func:`~archtools.nn.fused.kernels.dw_act`, which applies the BN + SiLU of their input on the
  fly and sums the batch statistics of their output as it writes it: ``prim`` and ``cheap``
  are never stored in the forward pass (the backward makes them for the weight gradients);

- narrow projections (at most :data:`FUSED_Q` outputs per candidate) run Squeeze-Excite
  scaling, projection and their backward in native kernels that recompute the activation
  of ``d_p`` / ``d_c`` on the fly: about nine passes (reads and writes) over each of them
  per step instead of about thirty, and no per-candidate products;
- with ``LeanSpec.recompute`` (chunks above ``checkpoint_mb``, :mod:`archtools.nn.fused.layer`)
  only the chunk's input is kept and the backward recomputes the four convolutions from
  it (a whole recomputation would also redo every statistic, SE and projection).

The function is exact: the same arithmetic as the naive blocks up to float summation order
(float64: ~1e-14 relative on whole layers; the tests require 1e-10). BN running statistics
are updated once per forward, as each module's own forward would. It is used for CPU
training steps with gradients when every candidate's expansion and output width are even
(true throughout ``fpgnas-v1``); anything else takes the autograd path of :mod:`archtools.nn.fused.layer`.

Example:
    >>> import torch
    >>> from archtools.nn.blocks import MixedLayer
    >>> from archtools.space import LAYERS
    >>> naive = MixedLayer(LAYERS[2], ["k5_e3_g3", "k5_e6_g5"]).double().train()
    >>> x = torch.randn(4, 24, 8, 8, dtype=torch.float64, requires_grad=True)
    >>> from archtools.nn.fused.layer import FastMixedLayer
    >>> lean = FastMixedLayer.from_mixed(naive, checkpoint="lean")
    >>> w = torch.tensor([0.3, 0.7], dtype=torch.float64)
    >>> ga = torch.autograd.grad(lean(x, w).square().sum(), x)[0]
    >>> gb = torch.autograd.grad(naive(x, w).square().sum(), x)[0]
    >>> bool(torch.allclose(ga, gb, atol=1e-9))
    True
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from archtools.nn.fused import kernels
from archtools.nn.fused.ops import (
    CHANNELS_LAST,
    bn_momentum,
    depthwise_weight_grad,
    from_rows,
    seg_mm,
    to_rows,
)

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


def _stats(rows: Tensor, parts: Sequence[BNPart], eps: float) -> tuple[Tensor, Tensor]:
    """Batch (mean, inverse std) of ``rows``; advances the parts' running statistics.

    On CPU float32 with the native kernels (:mod:`archtools.nn.fused.kernels`) one statistics
    pass; otherwise aten's batch-norm kernel. Either way the running statistics then advance
    as ``BatchNorm2d.forward`` does (unbiased variance,
    :func:`~archtools.nn.fused.ops.bn_momentum`).
    """
    if _native(rows):
        return _given_stats(*kernels.bn_stats(rows), parts, eps, rows.shape[0])
    _, mean, invstd = _aten.native_batch_norm(rows, None, None, None, None, True, 0.0, eps)
    _advance_running(parts, mean, invstd.pow(-2) - eps, rows.shape[0])
    return mean, invstd


def _given_stats(
    mean: Tensor | None, var: Tensor | None, parts: Sequence[BNPart], eps: float, count: int
) -> tuple[Tensor, Tensor]:
    """:func:`_stats` from a batch mean and biased variance of ``count`` rows summed elsewhere
    (:func:`~archtools.nn.fused.kernels.bn_stats`, :func:`~archtools.nn.fused.kernels.dw_act`)."""
    assert mean is not None and var is not None
    _advance_running(parts, mean, var, count)
    return mean, torch.rsqrt(var + eps)


DW_ACT_MIN_PX = 256
"""Chunks whose input has at least this many pixels (16x16; at 128x128 input, layers 0-4)
run their depthwise convs through :func:`~archtools.nn.fused.kernels.dw_act`: each conv applies
its input's BN + SiLU on the fly and sums its output's statistics as it writes it (three
passes over memory fewer than activation, oneDNN conv and statistics; the Ghost cheap conv
and the main depthwise conv of the primary half read the expansion in one pass; figures
in :func:`~archtools.nn.fused.kernels.dw_act`). At 4x4 the padding dominates its rows (6.3 against 2.7 ms
for a (8, 9600, 4, 4) pair), and at 8x8 a step's layers were no faster (layer 8: 10%
slower), hence the threshold (``reports/bench-supernet.md``)."""


def _affine(gamma: Tensor, beta: Tensor, mean: Tensor, invstd: Tensor) -> tuple[Tensor, Tensor]:
    """(scale, shift) of a batch norm with the given statistics."""
    scale = gamma * invstd
    return scale, beta - mean * scale


def _norm(rows: Tensor, gamma: Tensor, beta: Tensor, mean: Tensor, invstd: Tensor) -> Tensor:
    """``BN(rows)`` from given batch statistics, one elementwise pass."""
    scale, shift = _affine(gamma, beta, mean, invstd)
    return torch.addcmul(shift, rows, scale)


def _bn_act(
    rows: Tensor,
    gamma: Tensor,
    beta: Tensor,
    parts: Sequence[BNPart],
    eps: float,
) -> tuple[Tensor, Tensor, Tensor]:
    """``silu(BN(rows))`` with batch statistics (:func:`_stats`), and those statistics.

    Returns:
        (activation, batch mean, batch inverse standard deviation).
    """
    mean, invstd = _stats(rows, parts, eps)
    return _act(rows, gamma, beta, mean, invstd), mean, invstd


def _advance_running(parts: Sequence[BNPart], mean: Tensor, var: Tensor, count: int) -> None:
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


def _dw(x4: Tensor, w: Tensor, stride: int) -> Tensor:
    out = F.conv2d(x4, w, None, stride, w.shape[-1] // 2, 1, x4.shape[1])
    return out.contiguous(memory_format=CHANNELS_LAST)


def _dw_back(g4: Tensor, x4: Tensor, w: Tensor, stride: int) -> tuple[Tensor, Tensor]:
    """(input gradient, weight gradient) of a depthwise conv, pad K // 2."""
    k = w.shape[-1]
    p = k // 2
    gw = depthwise_weight_grad(g4, x4, k, stride, p)
    return _dw_input_grad(g4, x4, w, stride), gw


def _dw_input_grad(g4: Tensor, x4: Tensor, w: Tensor, stride: int) -> Tensor:
    """Input gradient of a depthwise conv (pad K // 2), channels-last.

    At stride 1 it is the forward conv of ``g4`` with the flipped kernel, which oneDNN runs
    15-40% faster than its backward-data kernel (measured on this project's CPU); on large
    planes (:data:`DW_ACT_MIN_PX`) the native :func:`~archtools.nn.fused.kernels.dw_act` runs it.
    """
    k, c = w.shape[-1], x4.shape[1]
    p = k // 2
    if stride == 1:
        g4 = g4.contiguous(memory_format=CHANNELS_LAST)
        n, _, h, wd = g4.shape
        if h * wd >= DW_ACT_MIN_PX and _native(g4):  # native, streaming stores
            flipped = [(w.flip(-1, -2), 1)]
            [(gx, _, _)] = kernels.dw_act(to_rows(g4), (n, h, wd), None, None, flipped, False)
            return from_rows(gx, n, h, wd)
        return _dw(g4, w.flip(-1, -2), 1)
    gx = _aten.convolution_backward(
        g4, x4, w, None, [stride] * 2, [p, p], [1, 1], False, [0, 0], c, [True, False, False]
    )[0]
    return gx.contiguous(memory_format=CHANNELS_LAST)


def _ranged_dw_back(
    g4: Tensor, x4: Tensor, w: Tensor, groups: tuple[tuple[int, int], ...], stride: int
) -> tuple[Tensor, Tensor]:
    """:func:`_dw_back` of a depthwise conv whose narrower kernels are zero-padded to ``w``'s.

    ``groups``: ``(end channel, true kernel)`` of consecutive channel ranges (the Ghost cheap
    convs of kernels 3 and 5; the main depthwise convs of a merged chunk, kernels 3, 5 and 7).
    The weight gradient of a range with a narrower kernel is that kernel's (the padded taps'
    gradient is dropped by the padding's backward anyway), computed in place on the range by
    the native kernel; elsewhere the whole padded gradient is computed.
    """
    k = w.shape[-1]
    if len(groups) == 1 or x4.dtype != torch.float32 or not kernels.available():
        return _dw_back(g4, x4, w, stride)
    parts, lo = [], 0
    for hi, kk in groups:
        part = kernels.dw_weight_grad(g4, x4, kk, stride, kk // 2, (lo, hi))
        d = (k - kk) // 2
        parts.append(F.pad(part, [d, d, d, d]) if d else part)
        lo = hi
    return _dw_input_grad(g4, x4, w, stride), torch.cat(parts)


def _weight_grad_1x1(g: Tensor, x: Tensor) -> Tensor:
    """``g^T x`` (P, Cin): the weight gradient of a 1x1 conv from rows ``g`` (R, P), ``x`` (R, Cin).

    With many rows (R >= 4 P: the large early layers) MKL forms ``x^T g`` and a transposed
    copy faster than ``g^T x`` directly (32768 x 320 x 32: 4.2 against 7.8 ms here); with
    few rows and wide P the other way round (128 x 9600 x 320: 3.2 against 10.5 ms).
    """
    if g.shape[0] >= 4 * g.shape[1]:
        return torch.mm(x.t(), g).t().contiguous()
    return torch.mm(g.t(), x)


def _native(rows: Tensor) -> bool:
    """Whether the fused native BN + SiLU kernels take this (CPU float32) tensor."""
    return rows.dtype == torch.float32 and rows.device.type == "cpu" and kernels.available()


def _act(rows: Tensor, gamma: Tensor, beta: Tensor, mean: Tensor, invstd: Tensor) -> Tensor:
    """``silu(BN(rows))`` from given batch statistics (the backward's recompute)."""
    if _native(rows):
        return kernels.silu_affine(rows, *_affine(gamma, beta, mean, invstd))
    return F.silu(_norm(rows, gamma, beta, mean, invstd))


def _bn_act_back(
    ga: Tensor,
    rows: Tensor,
    gamma: Tensor,
    beta: Tensor,
    mean: Tensor,
    invstd: Tensor,
    eps: float,
    ga2: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Gradients (input, gamma, beta) of ``silu(BN(rows))`` with batch statistics.

    ``ga2``: a second gradient of the activation (one that feeds two convolutions), added to
    ``ga``; its memory may be reused for the result.
    """
    if _native(rows):
        return kernels.bn_silu_backward(ga, rows, gamma, beta, mean, invstd, ga2=ga2)
    if ga2 is not None:
        ga = ga + ga2
    gy = _aten.silu_backward(ga, _norm(rows, gamma, beta, mean, invstd))
    gz, gg, gb = _aten.native_batch_norm_backward(
        gy, rows, gamma, None, None, mean, invstd, True, eps, [True, True, True]
    )
    return gz, gg, gb


Half = tuple[Tensor, Tensor, Tensor, Tensor, Tensor]
"""One half (primary or cheap) of a chunk's main depthwise output: raw rows, gamma, beta,
batch mean, batch inverse std."""
HalfGrads = tuple[Tensor, Tensor, Tensor]
"""Gradients of a half: rows, gamma, beta."""
SEBack = Callable[[Tensor, Tensor], tuple[Tensor, Tensor, list[Tensor]]]
"""Squeeze-Excite backward: factor gradients -> (pooled halves' gradients, parameters')."""
FUSED_Q = 20
"""Projections with at most this many Ghost-primary outputs per candidate (``fpgnas-v1``
layers 0-3, the large ones) run Squeeze-Excite scaling, projection and their backward in the
native kernels (:func:`~archtools.nn.fused.kernels.proj_forward`): the activations of the main
depthwise BN + SiLU are recomputed on the fly and never stored. Wider ones are compute-bound
products that MKL serves better."""


def _conv_fused(rows: Tensor, h: int, w: int) -> bool:
    """Whether a chunk's depthwise convs run in :func:`~archtools.nn.fused.kernels.dw_act`."""
    return h * w >= DW_ACT_MIN_PX and _native(rows)


def _fused(spec: LeanSpec, rows: Tensor) -> bool:
    """Whether the chunk's SE + projection run in the native kernels."""
    return spec.q <= FUSED_Q and _native(rows)


def _halves(widths: Sequence[int], w2: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
    """Projection weights (q, P) of the primary and the cheap half, candidates side by side."""
    prim = torch.cat([w[:, :wi] for w, wi in zip(w2, widths, strict=True)], dim=1)
    cheap = torch.cat([w[:, wi:] for w, wi in zip(w2, widths, strict=True)], dim=1)
    return prim, cheap


def _fused_back(
    spec: LeanSpec,
    se: _SE,
    gz2r: Tensor,
    halves: tuple[Half, Half],
    w2: Sequence[Tensor],
    e_d: tuple[Tensor, Tensor],
    se_back: SEBack,
    n: int,
) -> tuple[list[Tensor], HalfGrads, HalfGrads, Sequence[Tensor]]:
    """Backward of SE, projection and the halves' BN + SiLU in the native kernels.

    Per half, :func:`~archtools.nn.fused.kernels.proj_backward` gives the per-sample products
    ``T[n, o, c]`` of the output gradient and the activation; the projection's weight
    gradient is ``sum_n e[n, c] T[n, o, c]`` and the SE factor's ``sum_o W[o, c] T[n, o, c]``;
    then one fused BN + SiLU backward computes the activation's gradient on the fly.

    Returns:
        (projection weight gradients per candidate, primary half's, cheap half's, SE's).
    """
    weights = _halves(spec.widths, w2)
    affs = [_affine(g, b, m, i) for _, g, b, m, i in halves]
    prods = [
        kernels.proj_backward(h[0], *aff, gz2r, se.ends, n)
        for h, aff in zip(halves, affs, strict=True)
    ]
    g_e = [(t * w).sum(1) for t, w in zip(prods, weights, strict=True)]
    g_w = [(t * e[:, None, :]).sum(0) for t, e in zip(prods, e_d, strict=True)]
    g_pp, g_pc, g_se = se_back(g_e[0], g_e[1])
    hw = gz2r.shape[0] // n
    out = [
        kernels.bn_silu_backward(
            None, rows, gamma, beta, mean, invstd, proj=(gz2r, w, se.ends, e, gpool / hw)
        )
        for (rows, gamma, beta, mean, invstd), w, e, gpool in zip(
            halves, weights, e_d, (g_pp, g_pc), strict=True
        )
    ]  # fmt: skip
    g_w2, lo = [], 0
    for hi in se.ends.tolist():
        g_w2.append(torch.cat([g_w[0][:, lo:hi], g_w[1][:, lo:hi]], dim=1))
        lo = hi
    return g_w2, out[0], out[1], g_se


def _unfused_back(
    spec: LeanSpec,
    se: _SE,
    gz2r: Tensor,
    halves: tuple[Half, Half],
    w2: Sequence[Tensor],
    e_d: tuple[Tensor, Tensor],
    se_back: SEBack,
    n: int,
) -> tuple[list[Tensor], HalfGrads, HalfGrads, Sequence[Tensor]]:
    """:func:`_fused_back` with aten ops: activations recomputed, one GEMM per candidate."""
    rows_p = halves[0][0]
    big_p, hw = rows_p.shape[1], rows_p.shape[0] // n
    acts = [_act(*h).view(n, hw, big_p) for h in halves]
    excited = [(a * e[:, None, :]).view(-1, big_p) for a, e in zip(acts, e_d, strict=True)]
    g_w2: list[Tensor] = []
    blocks: list[list[Tensor]] = [[], []]
    off = 0
    for i, (wi, w2i) in enumerate(zip(spec.widths, w2, strict=True)):
        seg = slice(off, off + wi)
        gi = gz2r[:, i * spec.q : (i + 1) * spec.q]
        g_w2.append(torch.cat([gi.t() @ x[:, seg] for x in excited], dim=1))
        blocks[0].append(gi @ w2i[:, :wi])
        blocks[1].append(gi @ w2i[:, wi:])
        off += wi
    del excited
    g_x = [torch.cat(b, dim=1).view(n, hw, big_p) for b in blocks]
    del blocks
    g_e = [(g * a).sum(1) for g, a in zip(g_x, acts, strict=True)]
    del acts
    g_pp, g_pc, g_se = se_back(g_e[0], g_e[1])
    out = []
    for g, e, gpool, h in zip(g_x, e_d, (g_pp, g_pc), halves, strict=True):
        g_a = g.mul_(e[:, None, :]).add_(gpool[:, None, :] / hw).view(-1, big_p)
        out.append(_bn_act_back(g_a, *h, spec.eps))
        del g_a
    return g_w2, out[0], out[1], g_se


class _SE:
    """Squeeze-Excite of the candidates from the pooled halves (small tensors, by hand)."""

    _cache: ClassVar[dict[tuple[tuple[int, ...], str], _SE]] = {}

    @classmethod
    def of(cls, widths: Sequence[int], device: torch.device) -> _SE:
        """The (cached) index tensors of one chunk's widths."""
        key = (tuple(widths), str(device))
        if key not in cls._cache:
            cls._cache[key] = cls(widths, device)
        return cls._cache[key]

    def __init__(self, widths: Sequence[int], device: torch.device) -> None:
        idx_p: list[int] = []
        idx_c: list[int] = []
        cat_order: list[int] = []  # candidate layout -> position in cat([p, c])
        total = sum(widths)
        off = moff = 0
        for w in widths:
            idx_p += range(moff, moff + w)
            idx_c += range(moff + w, moff + 2 * w)
            cat_order += [*range(off, off + w), *range(total + off, total + off + w)]
            off, moff = off + w, moff + 2 * w
        self.mids = [2 * w for w in widths]
        self.idx_p = torch.tensor(idx_p, device=device)
        self.idx_c = torch.tensor(idx_c, device=device)
        self.cat_order = torch.tensor(cat_order, device=device)
        self.ends = torch.tensor(widths).cumsum(0)  # the candidates' column ends in a half

    def forward(
        self, pp: Tensor, pc: Tensor, params: Sequence[Tensor], reduced: Sequence[int]
    ) -> tuple[Tensor, Tensor, tuple[Tensor, ...]]:
        """SE factors (N, P) of both halves from the pooled halves, and what backward needs.

        ``params``: per candidate ``reduce.weight (r, 2w), reduce.bias, expand.weight (2w,
        r), expand.bias``.
        """
        m = len(self.mids)
        wr, br, we, be = (list(params[j::4]) for j in range(4))
        pooled = torch.cat([pp, pc], dim=1).index_select(1, self.cat_order)
        a1 = seg_mm(pooled, self.mids, wr[:m], transpose=True).add_(torch.cat(br[:m]))
        hid = F.silu(a1)
        exc = seg_mm(hid, reduced, we[:m], transpose=True).add_(torch.cat(be[:m])).sigmoid_()
        saved = (pooled, a1, hid, exc)
        return exc.index_select(1, self.idx_p), exc.index_select(1, self.idx_c), saved

    def backward(
        self,
        g_ep: Tensor,
        g_ec: Tensor,
        saved: Sequence[Tensor],
        params: Sequence[Tensor],
        reduced: Sequence[int],
    ) -> tuple[Tensor, Tensor, list[Tensor]]:
        """Gradients of the pooled halves and of ``params`` (same order) from the factors'."""
        pooled, a1, hid, exc = saved
        m = len(self.mids)
        wr, we = list(params[0::4]), list(params[2::4])
        g_exc = torch.cat([g_ep, g_ec], dim=1).index_select(1, self.cat_order)
        g_a2 = g_exc.mul_(exc * (1.0 - exc))  # sigmoid'
        s1 = torch.sigmoid(a1)
        g_hid = seg_mm(g_a2, self.mids, we[:m])
        g_a1 = g_hid.mul_(s1 * (1.0 + a1 * (1.0 - s1)))  # silu'
        g_pooled = seg_mm(g_a1, list(reduced), wr[:m])
        grads: list[Tensor] = []
        o2 = o1 = 0
        for mid, r in zip(self.mids, reduced, strict=True):
            ga2, ga1 = g_a2[:, o2 : o2 + mid], g_a1[:, o1 : o1 + r]
            grads += [ga1.t() @ pooled[:, o2 : o2 + mid], ga1.sum(0),
                      ga2.t() @ hid[:, o1 : o1 + r], ga2.sum(0)]  # fmt: skip
            o2, o1 = o2 + mid, o1 + r
        return g_pooled.index_select(1, self.idx_p), g_pooled.index_select(1, self.idx_c), grads


class LeanExpand(torch.autograd.Function):
    """``x -> z2`` of a chunk with the lean backward (see the module docstring).

    Inputs: ``spec``; the chunk's input ``x`` (N, Cin, H, W) channels-last; the expansion
    1x1 weights ``w1`` (P, Cin) of the candidates side by side; the BN parameters and conv weights
    ``g1, b1, wc, gc, bc, wdp, wdc, gdp, bdp, gdc, bdc``; then per candidate the SE tensors
    ``reduce.weight (r, 2w), reduce.bias, expand.weight (2w, r), expand.bias`` and the
    projection weight ``(q, 2w)``. Output: ``z2`` (N, m q, Ho, Wo) channels-last.
    """

    @staticmethod
    def forward(ctx: Any, spec: LeanSpec, x: Tensor, w1: Tensor, *params: Tensor) -> Tensor:
        g1, b1, wc, gc, bc, wdp, wdc, gdp, bdp, gdc, bdc = params[:11]
        per = params[11:]
        se_params = [t for i in range(len(spec.widths)) for t in per[5 * i : 5 * i + 4]]
        w2 = per[4::5]
        n, _, h, w = x.shape
        big_p = w1.shape[0]
        s, eps = spec.stride, spec.eps
        xr = to_rows(x.contiguous(memory_format=CHANNELS_LAST))
        z1r = torch.mm(xr, w1.t())
        groups = spec.groups
        given: list[tuple[Tensor, Tensor]] = []
        if _conv_fused(z1r, h, w):  # c1 and d_p from prim in one pass, then d_c from cheap
            m1, i1 = _stats(z1r, groups[0], eps)
            (c1r, m_c1, v_c1), (dpr, m_dp, v_dp) = kernels.dw_act(
                z1r, (n, h, w), *_affine(g1, b1, m1, i1), [(wc, 1), (wdp, s)]
            )
            mc, ic = _given_stats(m_c1, v_c1, groups[1], eps, c1r.shape[0])
            [(dcr, m_dc, v_dc)] = kernels.dw_act(
                c1r, (n, h, w), *_affine(gc, bc, mc, ic), [(wdc, s)]
            )
            given = [_given_stats(m_dp, v_dp, groups[2], eps, dpr.shape[0]),
                     _given_stats(m_dc, v_dc, groups[3], eps, dcr.shape[0])]  # fmt: skip
            ho, wo = (h - 1) // s + 1, (w - 1) // s + 1
        else:
            prim, m1, i1 = _bn_act(z1r, g1, b1, groups[0], eps)
            prim4 = from_rows(prim, n, h, w)
            c1 = _dw(prim4, wc, 1)
            c1r = to_rows(c1)
            cheap, mc, ic = _bn_act(c1r, gc, bc, groups[1], eps)
            dp = _dw(prim4, wdp, s)
            dc = _dw(from_rows(cheap, n, h, w), wdc, s)
            del prim, prim4, cheap
            ho, wo = dp.shape[-2:]
            dpr, dcr = to_rows(dp), to_rows(dc)
        se = _SE.of(spec.widths, x.device)
        if _fused(spec, dpr):  # SE scale and projection in the kernels: a_p, a_c never stored
            (mdp, idp), (mdc, idc) = given or (_stats(dpr, groups[2], eps),
                                               _stats(dcr, groups[3], eps))  # fmt: skip
            aff_p, aff_c = _affine(gdp, bdp, mdp, idp), _affine(gdc, bdc, mdc, idc)
            pp, pc = kernels.silu_pool(dpr, *aff_p, n), kernels.silu_pool(dcr, *aff_c, n)
            ep, ec, se_saved = se.forward(pp, pc, se_params, spec.reduced)
            w_p, w_c = _halves(spec.widths, w2)
            z2 = kernels.proj_forward(dpr, *aff_p, ep, w_p, se.ends)
            kernels.proj_forward(dcr, *aff_c, ec, w_c, se.ends, out=z2)
        else:
            if given:
                (mdp, idp), (mdc, idc) = given
                ap, ac = _act(dpr, gdp, bdp, mdp, idp), _act(dcr, gdc, bdc, mdc, idc)
            else:
                ap, mdp, idp = _bn_act(dpr, gdp, bdp, groups[2], eps)
                ac, mdc, idc = _bn_act(dcr, gdc, bdc, groups[3], eps)
            ap, ac = ap.view(n, ho * wo, big_p), ac.view(n, ho * wo, big_p)
            pp, pc = ap.mean(1), ac.mean(1)
            ep, ec, se_saved = se.forward(pp, pc, se_params, spec.reduced)
            exp_rows = ap.mul_(ep[:, None, :]).view(-1, big_p)
            exc_rows = ac.mul_(ec[:, None, :]).view(-1, big_p)
            blocks, off = [], 0
            for wi, w2i in zip(spec.widths, w2, strict=True):
                seg = slice(off, off + wi)
                b = torch.mm(exp_rows[:, seg], w2i[:, :wi].t())
                blocks.append(b.addmm_(exc_rows[:, seg], w2i[:, wi:].t()))
                off += wi
            z2 = torch.cat(blocks, dim=1)
        bns = {id(p.bn): p.bn for g in spec.groups for p in g}.values()
        tracked = [b.num_batches_tracked for b in bns if b.num_batches_tracked is not None]
        if tracked:
            torch._foreach_add_(tracked, 1)
        ctx.spec, ctx.shape, ctx.se = spec, (n, big_p, h, w, ho, wo), se
        kept = (xr,) if spec.recompute else (xr, z1r, c1r, dpr, dcr)
        ctx.save_for_backward(*kept, m1, i1, mc, ic, mdp, idp, mdc, idc, ep, ec, *se_saved, w1,
                              *params)  # fmt: skip
        return from_rows(z2, n, ho, wo)

    @staticmethod
    def backward(ctx: Any, gz2: Tensor) -> tuple[Tensor | None, ...]:
        spec: LeanSpec = ctx.spec
        n, _, h, w, ho, wo = ctx.shape
        s = spec.stride
        saved = ctx.saved_tensors
        k = 1 if spec.recompute else 5
        m1, i1, mc, ic, mdp, idp, mdc, idc, ep, ec = saved[k : k + 10]
        se_saved, w1, params = saved[k + 10 : k + 14], saved[k + 14], saved[k + 15 :]
        g1, b1, wc, gc, bc, wdp, wdc, gdp, bdp, gdc, bdc = params[:11]
        xr = saved[0]
        prim4 = cheap4 = None
        if spec.recompute and _conv_fused(xr, h, w):  # the convolutions again, as forward
            z1r = torch.mm(xr, w1.t())
            (c1r, _, _), (dpr, _, _) = kernels.dw_act(
                z1r, (n, h, w), *_affine(g1, b1, m1, i1), [(wc, 1), (wdp, s)], False
            )
            [(dcr, _, _)] = kernels.dw_act(
                c1r, (n, h, w), *_affine(gc, bc, mc, ic), [(wdc, s)], False
            )
        elif spec.recompute:  # the convolutions again, from x and the saved statistics
            z1r = torch.mm(xr, w1.t())
            prim4 = from_rows(_act(z1r, g1, b1, m1, i1), n, h, w)
            c1r = to_rows(_dw(prim4, wc, 1))
            cheap4 = from_rows(_act(c1r, gc, bc, mc, ic), n, h, w)
            dpr, dcr = to_rows(_dw(prim4, wdp, s)), to_rows(_dw(cheap4, wdc, s))
        else:
            z1r, c1r, dpr, dcr = saved[1:5]
        per = params[11:]
        m, eps = len(spec.widths), spec.eps
        se_params = [t for i in range(m) for t in per[5 * i : 5 * i + 4]]
        w2 = per[4::5]
        gz2r = to_rows(gz2.contiguous(memory_format=CHANNELS_LAST))
        halves = ((dpr, gdp, bdp, mdp, idp), (dcr, gdc, bdc, mdc, idc))
        project_back = _fused_back if _fused(spec, dpr) else _unfused_back
        g_w2, (g_dp, g_gdp, g_bdp), (g_dc, g_gdc, g_bdc), g_se = project_back(
            spec,
            ctx.se,
            gz2r,
            halves,
            w2,
            (ep, ec),
            lambda g_ep, g_ec: ctx.se.backward(g_ep, g_ec, se_saved, se_params, spec.reduced),
            n,
        )
        del halves, dpr, dcr
        # main depthwise conv of both halves
        if prim4 is None:
            prim4 = from_rows(_act(z1r, g1, b1, m1, i1), n, h, w)
        mg = spec.main_groups
        g_prim, g_wdp = _ranged_dw_back(from_rows(g_dp, n, ho, wo), prim4, wdp, mg, s)
        del g_dp
        if cheap4 is None:
            cheap4 = from_rows(_act(c1r, gc, bc, mc, ic), n, h, w)
        g_cheap, g_wdc = _ranged_dw_back(from_rows(g_dc, n, ho, wo), cheap4, wdc, mg, s)
        del g_dc, cheap4
        # Ghost cheap conv
        g_c1, g_gc, g_bc = _bn_act_back(to_rows(g_cheap), c1r, gc, bc, mc, ic, eps)
        del g_cheap
        g_prim2, g_wc = _ranged_dw_back(from_rows(g_c1, n, h, w), prim4, wc, spec.cheap_groups, 1)
        del g_c1, prim4
        # prim feeds the main and the cheap depthwise conv: both input gradients, summed
        # inside the BN + SiLU backward (native: no separate pass for the sum)
        g_z1, g_g1, g_b1 = _bn_act_back(to_rows(g_prim), z1r, g1, b1, m1, i1, eps,
                                        to_rows(g_prim2))  # fmt: skip
        del g_prim, g_prim2, z1r
        g_x = from_rows(torch.mm(g_z1, w1), n, h, w) if ctx.needs_input_grad[1] else None
        g_w1 = _weight_grad_1x1(g_z1, xr) if ctx.needs_input_grad[2] else None
        per_grads: list[Tensor] = []
        for i in range(m):
            per_grads += [*g_se[4 * i : 4 * i + 4], g_w2[i]]
        return (
            None, g_x, g_w1,
            g_g1, g_b1, g_wc, g_gc, g_bc, g_wdp, g_wdc, g_gdp, g_bdp, g_gdc, g_bdc, *per_grads,
        )  # fmt: skip


@dataclass(frozen=True)
class TailSpec:
    """Static description of one lean chunk tail (see :class:`LeanTail`).

    Attributes:
        q: Ghost-primary width of each candidate's projection (its output is ``2 q``).
        cheap_kernel: kernel of the (padded) Ghost cheap conv.
        cheap_groups: ``(end channel, true kernel)`` of the cheap conv's channel ranges.
        eps: batch-norm epsilon.
        groups: BN parts of the two normalised tensors (``z2``, ``c2``).
    """

    q: int
    cheap_kernel: int
    cheap_groups: tuple[tuple[int, int], ...]
    eps: float
    groups: tuple[tuple[BNPart, ...], ...]


def _spread(w: Tensor, q: int) -> Tensor:
    """(m q, q) matrix whose block i is ``w_i`` times the identity: ``t @ it`` sums the m
    q-column blocks of ``t`` weighted by ``w`` (one product, no copy of ``t``)."""
    return torch.kron(w[:, None], torch.eye(q, dtype=w.dtype, device=w.device))


class LeanTail(torch.autograd.Function):
    """``z2 -> y``: the Ghost projections' BN, cheap conv and BN, and the weighted sum.

    Inputs: ``spec``; ``z2`` (N, m q, Ho, Wo) channels-last (:class:`LeanExpand`'s output);
    the candidates' weights ``w`` (m,); the BN parameters and the cheap conv weight
    ``g2, b2, wc2, gc2, bc2`` of the m candidates side by side (``wc2`` zero-padded to
    ``cheap_kernel``). Output: ``sum_i w_i [p2_i, c2_i]`` (N, 2 q, Ho, Wo) channels-last,
    ``p2 = BN(z2)``, ``c2 = BN(cheap(p2))``. Keeps ``z2``, the cheap conv's raw output and
    the statistics; the backward recomputes both normalisations (elementwise).
    """

    @staticmethod
    def forward(ctx: Any, spec: TailSpec, z2: Tensor, w: Tensor, *params: Tensor) -> Tensor:
        g2, b2, wc2, gc2, bc2 = params
        n, _, ho, wo = z2.shape
        q = spec.q
        z2r = to_rows(z2.contiguous(memory_format=CHANNELS_LAST))
        m2, i2 = _stats(z2r, spec.groups[0], spec.eps)
        p2 = _norm(z2r, g2, b2, m2, i2)
        c2r = to_rows(_dw(from_rows(p2, n, ho, wo), wc2, 1))
        mc, ic = _stats(c2r, spec.groups[1], spec.eps)
        c2n = _norm(c2r, gc2, bc2, mc, ic)
        bns = {id(p.bn): p.bn for g in spec.groups for p in g}.values()
        tracked = [b.num_batches_tracked for b in bns if b.num_batches_tracked is not None]
        if tracked:
            torch._foreach_add_(tracked, 1)
        k = _spread(w, q)
        y = torch.cat([torch.mm(p2, k), torch.mm(c2n, k)], dim=1)
        ctx.spec = spec
        ctx.save_for_backward(z2r, c2r, m2, i2, mc, ic, w, *params)
        return from_rows(y, n, ho, wo)

    @staticmethod
    def backward(ctx: Any, gy: Tensor) -> tuple[Tensor | None, ...]:
        spec: TailSpec = ctx.spec
        z2r, c2r, m2, i2, mc, ic, w, g2, b2, wc2, gc2, bc2 = ctx.saved_tensors
        m, q = z2r.shape[1] // spec.q, spec.q
        n, _, ho, wo = gy.shape
        gyr = to_rows(gy.contiguous(memory_format=CHANNELS_LAST))
        gp, gc = gyr[:, :q], gyr[:, q:]
        p2 = _norm(z2r, g2, b2, m2, i2)
        c2n = _norm(c2r, gc2, bc2, mc, ic)
        # g_w[i] = sum over rows and o of gy[r, o] t[r, i q + o]: diagonals of t^T gy
        g_w = (p2.t() @ gp).view(m, q, q).diagonal(dim1=1, dim2=2).sum(-1)
        g_w += (c2n.t() @ gc).view(m, q, q).diagonal(dim1=1, dim2=2).sum(-1)
        del c2n
        kt = _spread(w, q).t()
        g_c2, g_gc2, g_bc2 = _aten.native_batch_norm_backward(
            torch.mm(gc, kt), c2r, gc2, None, None, mc, ic, True, spec.eps, [True, True, True]
        )
        g_p2c, g_wc2 = _ranged_dw_back(from_rows(g_c2, n, ho, wo), from_rows(p2, n, ho, wo),
                                       wc2, spec.cheap_groups, 1)  # fmt: skip
        del g_c2, p2
        g_p2 = to_rows(g_p2c).addmm_(gp, kt)
        g_z2, g_g2, g_b2 = _aten.native_batch_norm_backward(
            g_p2, z2r, g2, None, None, m2, i2, True, spec.eps, [True, True, True]
        )
        return None, from_rows(g_z2, n, ho, wo), g_w, g_g2, g_b2, g_wc2, g_gc2, g_bc2
