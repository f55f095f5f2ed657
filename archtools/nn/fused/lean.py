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

- on planes of at least ``FusedOptions.native_conv_min_px`` pixels
  (:data:`~archtools.nn.fused.options.DW_ACT_MIN_PX`) the three depthwise convs run in
  :func:`~archtools.nn.fused.kernels.dw_act`, which applies the BN + SiLU of their input on the
  fly and sums the batch statistics of their output as it writes it: ``prim`` and ``cheap``
  are never stored in the forward pass (the backward makes them for the weight gradients);

- narrow projections (at most ``FusedOptions.native_proj_max_q`` outputs per candidate,
  :data:`~archtools.nn.fused.options.FUSED_Q`) run Squeeze-Excite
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
(true throughout ``fpgnas-v1``); anything else takes the autograd path of
:mod:`archtools.nn.fused.chunks`.

Under autocast (AMP) both functions run in float32 with autocast off
(``torch.amp.custom_fwd(cast_inputs=torch.float32)``): their native kernels take float32
only, and their outputs are float32 tensors that the next op casts as autocast does.

The pieces live beside it: :mod:`~archtools.nn.fused.lean_ops` (BN + SiLU, depthwise
convs), :mod:`~archtools.nn.fused.lean_se` (Squeeze-Excite and projection),
:mod:`~archtools.nn.fused.tail` (:class:`~archtools.nn.fused.tail.LeanTail`, the Ghost
projection's tail and the weighted sum).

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

from typing import Any

import torch
from torch import Tensor

from archtools.nn.fused import kernels
from archtools.nn.fused.lean_ops import (
    BNPart,
    LeanSpec,
    act,
    affine,
    bn_act,
    bn_act_back,
    dw,
    given_stats,
    ranged_dw_back,
    stats,
    weight_grad_1x1,
)
from archtools.nn.fused.lean_se import SE, fused_back, halves, unfused_back
from archtools.nn.fused.ops import CHANNELS_LAST, from_rows, to_rows
from archtools.nn.fused.options import FusedOptions

__all__ = ["BNPart", "LeanExpand", "LeanSpec"]


def conv_native(opts: FusedOptions, rows: Tensor, h: int, w: int) -> bool:
    """Whether a chunk's depthwise convs run in :func:`~archtools.nn.fused.kernels.dw_act`."""
    return h * w >= opts.native_conv_min_px and opts.uses_native(rows)


def proj_native(spec: LeanSpec, rows: Tensor) -> bool:
    """Whether the chunk's SE + projection run in the native kernels."""
    return spec.q <= spec.options.native_proj_max_q and spec.options.uses_native(rows)



class LeanExpand(torch.autograd.Function):
    """``x -> z2`` of a chunk with the lean backward (see the module docstring).

    Inputs: ``spec``; the chunk's input ``x`` (N, Cin, H, W) channels-last; the expansion
    1x1 weights ``w1`` (P, Cin) of the candidates side by side; the BN parameters and conv weights
    ``g1, b1, wc, gc, bc, wdp, wdc, gdp, bdp, gdc, bdc``; then per candidate the SE tensors
    ``reduce.weight (r, 2w), reduce.bias, expand.weight (2w, r), expand.bias`` and the
    projection weight ``(q, 2w)``. Output: ``z2`` (N, m q, Ho, Wo) channels-last.
    """

    @staticmethod
    @torch.amp.custom_fwd(device_type="cpu", cast_inputs=torch.float32)
    def forward(ctx: Any, spec: LeanSpec, x: Tensor, w1: Tensor, *params: Tensor) -> Tensor:
        g1, b1, wc, gc, bc, wdp, wdc, gdp, bdp, gdc, bdc = params[:11]
        per = params[11:]
        se_params = [t for i in range(len(spec.widths)) for t in per[5 * i : 5 * i + 4]]
        w2 = per[4::5]
        n, _, h, w = x.shape
        big_p = w1.shape[0]
        s, eps, opts = spec.stride, spec.eps, spec.options
        xr = to_rows(x.contiguous(memory_format=CHANNELS_LAST))
        z1r = torch.mm(xr, w1.t())
        groups = spec.groups
        given: list[tuple[Tensor, Tensor]] = []
        if conv_native(opts, z1r, h, w):  # c1 and d_p from prim in one pass, then d_c from cheap
            m1, i1 = stats(z1r, groups[0], eps, opts)
            (c1r, m_c1, v_c1), (dpr, m_dp, v_dp) = kernels.dw_act(
                z1r, (n, h, w), *affine(g1, b1, m1, i1), [(wc, 1), (wdp, s)]
            )
            mc, ic = given_stats(m_c1, v_c1, groups[1], eps, c1r.shape[0])
            [(dcr, m_dc, v_dc)] = kernels.dw_act(
                c1r, (n, h, w), *affine(gc, bc, mc, ic), [(wdc, s)]
            )
            given = [given_stats(m_dp, v_dp, groups[2], eps, dpr.shape[0]),
                     given_stats(m_dc, v_dc, groups[3], eps, dcr.shape[0])]  # fmt: skip
            ho, wo = (h - 1) // s + 1, (w - 1) // s + 1
        else:
            prim, m1, i1 = bn_act(z1r, g1, b1, groups[0], eps, opts)
            prim4 = from_rows(prim, n, h, w)
            c1 = dw(prim4, wc, 1)
            c1r = to_rows(c1)
            cheap, mc, ic = bn_act(c1r, gc, bc, groups[1], eps, opts)
            dp = dw(prim4, wdp, s)
            dc = dw(from_rows(cheap, n, h, w), wdc, s)
            del prim, prim4, cheap
            ho, wo = dp.shape[-2:]
            dpr, dcr = to_rows(dp), to_rows(dc)
        se = SE.of(spec.widths, x.device)
        if proj_native(spec, dpr):  # SE scale and projection in the kernels: a_p, a_c never stored
            (mdp, idp), (mdc, idc) = given or (stats(dpr, groups[2], eps, opts),
                                               stats(dcr, groups[3], eps, opts))  # fmt: skip
            aff_p, aff_c = affine(gdp, bdp, mdp, idp), affine(gdc, bdc, mdc, idc)
            pp, pc = kernels.silu_pool(dpr, *aff_p, n), kernels.silu_pool(dcr, *aff_c, n)
            ep, ec, se_saved = se.forward(pp, pc, se_params, spec.reduced)
            w_p, w_c = halves(spec.widths, w2)
            z2 = kernels.proj_forward(dpr, *aff_p, ep, w_p, se.ends)
            kernels.proj_forward(dcr, *aff_c, ec, w_c, se.ends, out=z2)
        else:
            if given:
                (mdp, idp), (mdc, idc) = given
                ap, ac = act(dpr, gdp, bdp, mdp, idp, opts), act(dcr, gdc, bdc, mdc, idc, opts)
            else:
                ap, mdp, idp = bn_act(dpr, gdp, bdp, groups[2], eps, opts)
                ac, mdc, idc = bn_act(dcr, gdc, bdc, groups[3], eps, opts)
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
    @torch.amp.custom_bwd(device_type="cpu")
    def backward(ctx: Any, gz2: Tensor) -> tuple[Tensor | None, ...]:
        spec: LeanSpec = ctx.spec
        n, _, h, w, ho, wo = ctx.shape
        s, opts = spec.stride, spec.options
        saved = ctx.saved_tensors
        k = 1 if spec.recompute else 5
        m1, i1, mc, ic, mdp, idp, mdc, idc, ep, ec = saved[k : k + 10]
        se_saved, w1, params = saved[k + 10 : k + 14], saved[k + 14], saved[k + 15 :]
        g1, b1, wc, gc, bc, wdp, wdc, gdp, bdp, gdc, bdc = params[:11]
        xr = saved[0]
        prim4 = cheap4 = None
        if spec.recompute and conv_native(opts, xr, h, w):  # the convolutions again, as forward
            z1r = torch.mm(xr, w1.t())
            (c1r, _, _), (dpr, _, _) = kernels.dw_act(
                z1r, (n, h, w), *affine(g1, b1, m1, i1), [(wc, 1), (wdp, s)], False
            )
            [(dcr, _, _)] = kernels.dw_act(
                c1r, (n, h, w), *affine(gc, bc, mc, ic), [(wdc, s)], False
            )
        elif spec.recompute:  # the convolutions again, from x and the saved statistics
            z1r = torch.mm(xr, w1.t())
            prim4 = from_rows(act(z1r, g1, b1, m1, i1, opts), n, h, w)
            c1r = to_rows(dw(prim4, wc, 1))
            cheap4 = from_rows(act(c1r, gc, bc, mc, ic, opts), n, h, w)
            dpr, dcr = to_rows(dw(prim4, wdp, s)), to_rows(dw(cheap4, wdc, s))
        else:
            z1r, c1r, dpr, dcr = saved[1:5]
        per = params[11:]
        m, eps = len(spec.widths), spec.eps
        se_params = [t for i in range(m) for t in per[5 * i : 5 * i + 4]]
        w2 = per[4::5]
        gz2r = to_rows(gz2.contiguous(memory_format=CHANNELS_LAST))
        halves = ((dpr, gdp, bdp, mdp, idp), (dcr, gdc, bdc, mdc, idc))
        project_back = fused_back if proj_native(spec, dpr) else unfused_back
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
            prim4 = from_rows(act(z1r, g1, b1, m1, i1, opts), n, h, w)
        mg = spec.main_groups
        g_prim, g_wdp = ranged_dw_back(from_rows(g_dp, n, ho, wo), prim4, wdp, mg, s, opts)
        del g_dp
        if cheap4 is None:
            cheap4 = from_rows(act(c1r, gc, bc, mc, ic, opts), n, h, w)
        g_cheap, g_wdc = ranged_dw_back(from_rows(g_dc, n, ho, wo), cheap4, wdc, mg, s, opts)
        del g_dc, cheap4
        # Ghost cheap conv
        g_c1, g_gc, g_bc = bn_act_back(to_rows(g_cheap), c1r, gc, bc, mc, ic, eps, opts)
        del g_cheap
        g_prim2, g_wc = ranged_dw_back(
            from_rows(g_c1, n, h, w), prim4, wc, spec.cheap_groups, 1, opts
        )
        del g_c1, prim4
        # prim feeds the main and the cheap depthwise conv: both input gradients, summed
        # inside the BN + SiLU backward (native: no separate pass for the sum)
        g_z1, g_g1, g_b1 = bn_act_back(to_rows(g_prim), z1r, g1, b1, m1, i1, eps, opts,
                                       to_rows(g_prim2))  # fmt: skip
        del g_prim, g_prim2, z1r
        g_x = from_rows(torch.mm(g_z1, w1), n, h, w) if ctx.needs_input_grad[1] else None
        g_w1 = weight_grad_1x1(g_z1, xr) if ctx.needs_input_grad[2] else None
        per_grads: list[Tensor] = []
        for i in range(m):
            per_grads += [*g_se[4 * i : 4 * i + 4], g_w2[i]]
        return (
            None, g_x, g_w1,
            g_g1, g_b1, g_wc, g_gc, g_bc, g_wdp, g_wdc, g_gdp, g_bdp, g_gdc, g_bdc, *per_grads,
        )  # fmt: skip
