"""Squeeze-Excite and the Ghost projection of a lean chunk, forward pieces and backward.

:class:`SE` computes the candidates' Squeeze-Excite factors from the pooled halves (small
tensors, by hand); :func:`fused_back` runs the backward of SE scaling, projection and the
halves' BN + SiLU in the native kernels (narrow projections, at most
``FusedOptions.native_proj_max_q`` outputs per candidate), :func:`unfused_back` the same
with aten ops.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor

from archtools.nn.fused import kernels
from archtools.nn.fused.lean_ops import LeanSpec, act, affine, bn_act_back
from archtools.nn.fused.ops import seg_mm

Half = tuple[Tensor, Tensor, Tensor, Tensor, Tensor]
"""One half (primary or cheap) of a chunk's main depthwise output: raw rows, gamma, beta,
batch mean, batch inverse std."""
HalfGrads = tuple[Tensor, Tensor, Tensor]
"""Gradients of a half: rows, gamma, beta."""
SEBack = Callable[[Tensor, Tensor], tuple[Tensor, Tensor, list[Tensor]]]
"""Squeeze-Excite backward: factor gradients -> (pooled halves' gradients, parameters')."""


def halves(widths: Sequence[int], w2: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
    """Projection weights (q, P) of the primary and the cheap half, candidates side by side."""
    prim = torch.cat([w[:, :wi] for w, wi in zip(w2, widths, strict=True)], dim=1)
    cheap = torch.cat([w[:, wi:] for w, wi in zip(w2, widths, strict=True)], dim=1)
    return prim, cheap


def fused_back(
    spec: LeanSpec,
    se: SE,
    gz2r: Tensor,
    parts: tuple[Half, Half],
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
    weights = halves(spec.widths, w2)
    affs = [affine(g, b, m, i) for _, g, b, m, i in parts]
    prods = [
        kernels.proj_backward(h[0], *aff, gz2r, se.ends, n)
        for h, aff in zip(parts, affs, strict=True)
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
            parts, weights, e_d, (g_pp, g_pc), strict=True
        )
    ]  # fmt: skip
    g_w2, lo = [], 0
    for hi in se.ends.tolist():
        g_w2.append(torch.cat([g_w[0][:, lo:hi], g_w[1][:, lo:hi]], dim=1))
        lo = hi
    return g_w2, out[0], out[1], g_se


def unfused_back(
    spec: LeanSpec,
    se: SE,
    gz2r: Tensor,
    parts: tuple[Half, Half],
    w2: Sequence[Tensor],
    e_d: tuple[Tensor, Tensor],
    se_back: SEBack,
    n: int,
) -> tuple[list[Tensor], HalfGrads, HalfGrads, Sequence[Tensor]]:
    """:func:`fused_back` with aten ops: activations recomputed, one GEMM per candidate."""
    rows_p = parts[0][0]
    big_p, hw = rows_p.shape[1], rows_p.shape[0] // n
    acts = [act(*h, spec.options).view(n, hw, big_p) for h in parts]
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
    for g, e, gpool, h in zip(g_x, e_d, (g_pp, g_pc), parts, strict=True):
        g_a = g.mul_(e[:, None, :]).add_(gpool[:, None, :] / hw).view(-1, big_p)
        out.append(bn_act_back(g_a, *h, spec.eps, spec.options))
        del g_a
    return g_w2, out[0], out[1], g_se


class SE:
    """Squeeze-Excite of the candidates from the pooled halves (small tensors, by hand)."""

    _cache: ClassVar[dict[tuple[tuple[int, ...], str], SE]] = {}

    @classmethod
    def of(cls, widths: Sequence[int], device: torch.device) -> SE:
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

