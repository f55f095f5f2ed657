"""The lean tail of a chunk: the Ghost projections' BN, cheap conv and BN, and the weighted sum.

:class:`LeanTail` follows :class:`~archtools.nn.fused.lean.LeanExpand` (see
:mod:`archtools.nn.fused.lean`); it keeps ``z2``, the cheap conv's raw output and the batch
statistics, and its backward recomputes both normalisations (elementwise). Under autocast it
runs in float32 with autocast off, as ``LeanExpand`` does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from archtools.nn.fused.lean_ops import BNPart, dw, norm, ranged_dw_back, stats
from archtools.nn.fused.ops import CHANNELS_LAST, from_rows, to_rows
from archtools.nn.fused.options import DEFAULT_OPTIONS, FusedOptions

_aten = torch.ops.aten



@dataclass(frozen=True)
class TailSpec:
    """Static description of one lean chunk tail (see :class:`LeanTail`).

    Attributes:
        q: Ghost-primary width of each candidate's projection (its output is ``2 q``).
        cheap_kernel: kernel of the (padded) Ghost cheap conv.
        cheap_groups: ``(end channel, true kernel)`` of the cheap conv's channel ranges.
        eps: batch-norm epsilon.
        groups: BN parts of the two normalised tensors (``z2``, ``c2``).
        options: the code paths to take (:class:`~archtools.nn.fused.options.FusedOptions`).
    """

    q: int
    cheap_kernel: int
    cheap_groups: tuple[tuple[int, int], ...]
    eps: float
    groups: tuple[tuple[BNPart, ...], ...]
    options: FusedOptions = DEFAULT_OPTIONS


def _spread(w: Tensor, q: int) -> Tensor:
    """(m q, q) matrix whose block i is ``w_i`` times the identity: ``t @ it`` sums the m
    q-column blocks of ``t`` weighted by ``w`` (one product, no copy of ``t``)."""
    return torch.kron(w[:, None], torch.eye(q, dtype=w.dtype, device=w.device))


class LeanTail(torch.autograd.Function):
    """``z2 -> y``: the Ghost projections' BN, cheap conv and BN, and the weighted sum.

    Inputs: ``spec``; ``z2`` (N, m q, Ho, Wo) channels-last (``LeanExpand``'s output);
    the candidates' weights ``w`` (m,); the BN parameters and the cheap conv weight
    ``g2, b2, wc2, gc2, bc2`` of the m candidates side by side (``wc2`` zero-padded to
    ``cheap_kernel``). Output: ``sum_i w_i [p2_i, c2_i]`` (N, 2 q, Ho, Wo) channels-last,
    ``p2 = BN(z2)``, ``c2 = BN(cheap(p2))``. Keeps ``z2``, the cheap conv's raw output and
    the statistics; the backward recomputes both normalisations (elementwise).
    """

    @staticmethod
    @torch.amp.custom_fwd(device_type="cpu", cast_inputs=torch.float32)
    def forward(ctx: Any, spec: TailSpec, z2: Tensor, w: Tensor, *params: Tensor) -> Tensor:
        g2, b2, wc2, gc2, bc2 = params
        n, _, ho, wo = z2.shape
        q = spec.q
        z2r = to_rows(z2.contiguous(memory_format=CHANNELS_LAST))
        m2, i2 = stats(z2r, spec.groups[0], spec.eps, spec.options)
        p2 = norm(z2r, g2, b2, m2, i2)
        c2r = to_rows(dw(from_rows(p2, n, ho, wo), wc2, 1))
        mc, ic = stats(c2r, spec.groups[1], spec.eps, spec.options)
        c2n = norm(c2r, gc2, bc2, mc, ic)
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
    @torch.amp.custom_bwd(device_type="cpu")
    def backward(ctx: Any, gy: Tensor) -> tuple[Tensor | None, ...]:
        spec: TailSpec = ctx.spec
        z2r, c2r, m2, i2, mc, ic, w, g2, b2, wc2, gc2, bc2 = ctx.saved_tensors
        m, q = z2r.shape[1] // spec.q, spec.q
        n, _, ho, wo = gy.shape
        gyr = to_rows(gy.contiguous(memory_format=CHANNELS_LAST))
        gp, gc = gyr[:, :q], gyr[:, q:]
        p2 = norm(z2r, g2, b2, m2, i2)
        c2n = norm(c2r, gc2, bc2, mc, ic)
        # g_w[i] = sum over rows and o of gy[r, o] t[r, i q + o]: diagonals of t^T gy
        g_w = (p2.t() @ gp).view(m, q, q).diagonal(dim1=1, dim2=2).sum(-1)
        g_w += (c2n.t() @ gc).view(m, q, q).diagonal(dim1=1, dim2=2).sum(-1)
        del c2n
        kt = _spread(w, q).t()
        g_c2, g_gc2, g_bc2 = _aten.native_batch_norm_backward(
            torch.mm(gc, kt), c2r, gc2, None, None, mc, ic, True, spec.eps, [True, True, True]
        )
        g_p2c, g_wc2 = ranged_dw_back(from_rows(g_c2, n, ho, wo), from_rows(p2, n, ho, wo),
                                      wc2, spec.cheap_groups, 1, spec.options)  # fmt: skip
        del g_c2, p2
        g_p2 = to_rows(g_p2c).addmm_(gp, kt)
        g_z2, g_g2, g_b2 = _aten.native_batch_norm_backward(
            g_p2, z2r, g2, None, None, m2, i2, True, spec.eps, [True, True, True]
        )
        return None, from_rows(g_z2, n, ho, wo), g_w, g_g2, g_b2, g_wc2, g_gc2, g_bc2

