"""The chunks of a fused layer and their two forward paths (autograd, and lean).

A :class:`Chunk` is the inverted-bottleneck candidates of one layer that share the depthwise
kernel K (or, merged, all of them; :mod:`archtools.nn.fused.layer`). :func:`chunk_forward`
computes ``sum_i w_i * ghost2_i(se_i(dw_i(ghost1_i(x))))`` over a chunk with torch ops under
autograd (any device, every ``checkpoint`` mode, evaluation); :func:`lean_chunk_forward`
computes the same through the hand-written backward of :mod:`archtools.nn.fused.lean`
(CPU training steps). :class:`Ghost` and :class:`Block` are typed views of the naive
modules' parts, whose parameters both paths read (concatenated on the fly, so gradients flow
back to them).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from archtools.nn.blocks import InvertedBottleneck
from archtools.nn.fused.lean import BNPart, LeanExpand, LeanSpec
from archtools.nn.fused.ops import (
    batch_norm_cat,
    conv1x1,
    depthwise_conv,
    from_rows,
    seg_linear,
    to_rows,
)
from archtools.nn.fused.options import FusedOptions
from archtools.nn.fused.tail import LeanTail, TailSpec
from archtools.nn.ops import GhostModule, SqueezeExcite


@dataclass(frozen=True)
class Ghost:
    """Typed view of a :class:`GhostModule`'s parts."""

    primary: nn.Conv2d
    primary_bn: nn.BatchNorm2d
    cheap: nn.Conv2d
    cheap_bn: nn.BatchNorm2d
    cout: int

    @classmethod
    def of(cls, g: GhostModule) -> Ghost:
        p, c = g.primary, g.cheap
        return cls(_conv(p[0]), _bn(p[1]), _conv(c[0]), _bn(c[1]), g.cout)

    @property
    def width(self) -> int:
        """Primary (= cheap) channels."""
        return self.primary.out_channels

    @property
    def kernel(self) -> int:
        """Cheap kernel Kg."""
        return kernel_of(self.cheap)


@dataclass(frozen=True)
class Block:
    """Typed view of an :class:`InvertedBottleneck`'s parts."""

    g1: Ghost
    dw: nn.Conv2d
    dw_bn: nn.BatchNorm2d
    se: SqueezeExcite
    g2: Ghost
    residual: bool

    @classmethod
    def of(cls, b: InvertedBottleneck) -> Block:
        return cls(
            Ghost.of(b.ghost1), _conv(b.dw[0]), _bn(b.dw[1]), b.se, Ghost.of(b.ghost2),
            b.residual,
        )  # fmt: skip

    @property
    def mid(self) -> int:
        """Expansion width."""
        return self.dw.in_channels


def _conv(m: nn.Module) -> nn.Conv2d:
    return cast(nn.Conv2d, m)


def _bn(m: nn.Module) -> nn.BatchNorm2d:
    return cast(nn.BatchNorm2d, m)


def kernel_of(conv: nn.Conv2d) -> int:
    """A square conv's kernel size."""
    return int(conv.kernel_size[0])


@dataclass(frozen=True)
class Chunk:
    """Inverted-bottleneck candidates of one layer sharing the depthwise kernel K."""

    positions: tuple[int, ...]  # indices into the layer's blocks (canonical order)
    blocks: tuple[Block, ...]

    def by_ghost_kernel(self) -> list[list[int]]:
        """Chunk-local indices grouped by the Ghost cheap kernel, in first-seen order."""
        groups: dict[int, list[int]] = {}
        for i, b in enumerate(self.blocks):
            groups.setdefault(b.g1.kernel, []).append(i)
        return list(groups.values())

    @property
    def mid_total(self) -> int:
        """Sum of the expansion widths of the chunk."""
        return sum(b.mid for b in self.blocks)


def _bias(conv: nn.Conv2d) -> Tensor:
    return cast(Tensor, conv.bias)


def chunk_forward(
    ch: Chunk, x: Tensor, w: Tensor, training: bool, update: bool, opts: FusedOptions
) -> Tensor:
    """``sum_i w_i * ghost2_i(se_i(dw_i(ghost1_i(x))))`` over a chunk (no residual).

    ``update``: advance the batch norms' running statistics (False for a recomputation).
    """
    blocks = ch.blocks
    n = x.shape[0]
    groups = ch.by_ghost_kernel()
    order = [i for g in groups for i in g]  # chunk-local indices, grouped by Kg
    # 1. Ghost expansion: primary 1x1 of every candidate as one product, BN + SiLU once
    g1 = [blocks[i].g1 for i in order]
    z = conv1x1(x, torch.cat([g.primary.weight.flatten(1) for g in g1]))
    prim = batch_norm_cat(z, [g.primary_bn for g in g1], training, update, act=True)
    prims = [g.width for g in g1]
    cheap: list[Tensor] = []
    sizes = [sum(blocks[i].g1.width for i in g) for g in groups]
    for grp, part in zip(groups, prim.split(sizes, dim=1), strict=True):
        mods = [blocks[i].g1 for i in grp]
        c = depthwise_conv(part, torch.cat([m.cheap.weight for m in mods]), 1, opts.native)
        cheap.append(batch_norm_cat(c, [m.cheap_bn for m in mods], training, update, act=True))
    p_of = dict(zip(order, prim.split(prims, dim=1), strict=True))
    c_of = dict(zip(order, torch.cat(cheap, dim=1).split(prims, dim=1), strict=True))
    pieces: list[Tensor] = []
    for i, b in enumerate(blocks):
        extra = b.g1.cout - b.g1.width
        pieces += [p_of[i], c_of[i] if extra == b.g1.width else c_of[i][:, :extra]]
    expanded = torch.cat(pieces, dim=1)
    # 2. main depthwise KxK over the concatenated expansions, BN + SiLU once
    stride = int(blocks[0].dw.stride[0])
    dw = depthwise_conv(expanded, torch.cat([b.dw.weight for b in blocks]), stride, opts.native)
    d = batch_norm_cat(dw, [b.dw_bn for b in blocks], training, update, act=True)
    ho, wo = d.shape[-2:]
    # 3. Squeeze-Excite, per candidate segment
    mids = [b.mid for b in blocks]
    pooled = F.adaptive_avg_pool2d(d, 1).flatten(1)
    se = [b.se for b in blocks]
    hid = seg_linear(pooled, mids, [s.reduce.weight for s in se])
    hid = F.silu(hid + torch.cat([_bias(s.reduce) for s in se]))
    red = [s.reduce.out_channels for s in se]
    exc = seg_linear(hid, red, [s.expand.weight for s in se])
    exc = torch.sigmoid(exc + torch.cat([_bias(s.expand) for s in se]))
    excited = d * exc[:, :, None, None]
    # 4. Ghost projection: one GEMM per candidate on its segment, then the shared tail
    g2 = [b.g2 for b in blocks]
    z2 = seg_linear(to_rows(excited), mids, [g.primary.weight for g in g2])
    return chunk_tail(ch, from_rows(z2, n, ho, wo), w, training, update, opts)


def chunk_tail(
    ch: Chunk, z2: Tensor, w: Tensor, training: bool, update: bool, opts: FusedOptions
) -> Tensor:
    """Ghost projection after its 1x1 (``z2``: N, m q, Ho, Wo): BN, cheap conv, weighted sum."""
    blocks = ch.blocks
    groups = ch.by_ghost_kernel()
    n, _, ho, wo = z2.shape
    g2 = [b.g2 for b in blocks]
    p2 = batch_norm_cat(z2, [g.primary_bn for g in g2], training, update)
    q = g2[0].width
    p2_of = p2.split([q] * len(blocks), dim=1)
    c2_of: list[Tensor] = list(p2_of)  # replaced below, group by group
    for grp in groups:
        inp = torch.cat([p2_of[i] for i in grp], dim=1) if len(grp) > 1 else p2_of[grp[0]]
        mods = [g2[i] for i in grp]
        c2 = depthwise_conv(inp, torch.cat([m.cheap.weight for m in mods]), 1, opts.native)
        c2 = batch_norm_cat(c2, [m.cheap_bn for m in mods], training, update)
        for i, t in zip(grp, c2.split([q] * len(grp), dim=1), strict=True):
            c2_of[i] = t
    # 5. weighted sum over the chunk: one contraction per Ghost half
    m = len(blocks)
    ysum = [  # under autocast the terms are in its dtype: the weights are cast to it
        torch.einsum("nhwmc,m->nchw", t.permute(0, 2, 3, 1).reshape(n, ho, wo, m, q), w.to(t.dtype))
        for t in (p2, torch.cat(c2_of, dim=1))
    ]
    return torch.cat([ysum[0], ysum[1][:, : g2[0].cout - q]], dim=1)


def runs(kernels: Sequence[int], widths: Sequence[int]) -> tuple[tuple[int, int], ...]:
    """``(end channel, kernel)`` of the consecutive runs of equal kernels over side-by-side
    channel ranges of ``widths``.

    Example:
        >>> runs([3, 3, 5, 3], [2, 4, 2, 1])
        ((6, 3), (8, 5), (9, 3))
    """
    runs: list[tuple[int, int]] = []
    end = 0
    for k, wd in zip(kernels, widths, strict=True):
        end += wd
        if runs and runs[-1][1] == k:
            runs[-1] = (end, k)
        else:
            runs.append((end, k))
    return tuple(runs)


def lean_ok(ch: Chunk) -> bool:
    """Whether :class:`~archtools.nn.fused.lean.LeanExpand` covers the chunk (even widths)."""
    return all(b.g1.cout == 2 * b.g1.width and b.g2.cout == 2 * b.g2.width for b in ch.blocks)


def lean_order(ch: Chunk) -> Chunk:
    """``ch`` with its candidates in the order of their depthwise kernel, then of their Ghost
    cheap kernel, so that each kernel is one channel range (or a few) of the zero-padded
    convs of :func:`lean_chunk_forward`."""
    order = sorted(
        range(len(ch.blocks)),
        key=lambda i: (kernel_of(ch.blocks[i].dw), ch.blocks[i].g1.kernel),
    )
    if order == list(range(len(ch.blocks))):
        return ch
    return Chunk(tuple(ch.positions[i] for i in order), tuple(ch.blocks[i] for i in order))


def lean_chunk_forward(
    ch: Chunk, x: Tensor, w: Tensor, recompute: bool, opts: FusedOptions
) -> Tensor:
    """:func:`chunk_forward` in training, through the lean hand-written backward.

    ``ch`` is in :func:`lean_order` and ``w`` holds its weights in that order; a merged chunk
    (:attr:`~archtools.nn.fused.layer.FastMixedLayer.merge_px`) holds several depthwise
    kernels. ``recompute``: keep only the chunk's input; the backward recomputes the
    convolutions from it.
    """
    blocks = ch.blocks
    widths = [b.g1.width for b in blocks]
    gk = max(b.g1.kernel for b in blocks)
    kmax = max(kernel_of(b.dw) for b in blocks)

    def cat(ts: list[Tensor]) -> Tensor:
        return torch.cat(ts) if len(ts) > 1 else ts[0]

    def pad(wt: Tensor, to: int = gk) -> Tensor:
        d = (to - wt.shape[-1]) // 2
        return F.pad(wt, [d, d, d, d]) if d else wt

    bn1 = [b.g1.primary_bn for b in blocks]
    bnc = [b.g1.cheap_bn for b in blocks]
    bnd = [b.dw_bn for b in blocks]
    params: list[Tensor] = [
        cat([b.weight for b in bn1]), cat([b.bias for b in bn1]),
        cat([pad(b.g1.cheap.weight) for b in blocks]),
        cat([b.weight for b in bnc]), cat([b.bias for b in bnc]),
        cat([pad(b.dw.weight[:wi], kmax) for b, wi in zip(blocks, widths, strict=True)]),
        cat([pad(b.dw.weight[wi:], kmax) for b, wi in zip(blocks, widths, strict=True)]),
        cat([b.weight[:wi] for b, wi in zip(bnd, widths, strict=True)]),
        cat([b.bias[:wi] for b, wi in zip(bnd, widths, strict=True)]),
        cat([b.weight[wi:] for b, wi in zip(bnd, widths, strict=True)]),
        cat([b.bias[wi:] for b, wi in zip(bnd, widths, strict=True)]),
    ]  # fmt: skip
    for b in blocks:
        se = b.se
        params += [
            se.reduce.weight.flatten(1), _bias(se.reduce), se.expand.weight.flatten(1),
            _bias(se.expand), b.g2.primary.weight.flatten(1),
        ]  # fmt: skip
    spec = LeanSpec(
        widths=tuple(widths),
        reduced=tuple(b.se.reduce.out_channels for b in blocks),
        q=blocks[0].g2.width,
        kernel=kmax,
        main_groups=runs([kernel_of(b.dw) for b in blocks], widths),
        cheap_kernel=gk,
        cheap_groups=runs([b.g1.kernel for b in blocks], widths),
        stride=int(blocks[0].dw.stride[0]),
        eps=float(blocks[0].dw_bn.eps),
        groups=(
            tuple(BNPart(b, 0, wi) for b, wi in zip(bn1, widths, strict=True)),
            tuple(BNPart(b, 0, wi) for b, wi in zip(bnc, widths, strict=True)),
            tuple(BNPart(b, 0, wi) for b, wi in zip(bnd, widths, strict=True)),
            tuple(BNPart(b, wi, 2 * wi) for b, wi in zip(bnd, widths, strict=True)),
        ),
        recompute=recompute,
        options=opts,
    )
    w1 = torch.cat([b.g1.primary.weight.flatten(1) for b in blocks])
    z2 = cast(Tensor, LeanExpand.apply(spec, x, w1, *params))
    q = spec.q
    g2 = [b.g2 for b in blocks]
    tail = TailSpec(
        q=q,
        cheap_kernel=gk,
        cheap_groups=runs([g.kernel for g in g2], [q] * len(g2)),
        eps=float(g2[0].primary_bn.eps),
        groups=(
            tuple(BNPart(g.primary_bn, 0, q) for g in g2),
            tuple(BNPart(g.cheap_bn, 0, q) for g in g2),
        ),
        options=opts,
    )
    tail_params = [
        cat([g.primary_bn.weight for g in g2]), cat([g.primary_bn.bias for g in g2]),
        cat([pad(g.cheap.weight) for g in g2]),
        cat([g.cheap_bn.weight for g in g2]), cat([g.cheap_bn.bias for g in g2]),
    ]  # fmt: skip
    return cast(Tensor, LeanTail.apply(tail, z2, w, *tail_params))

