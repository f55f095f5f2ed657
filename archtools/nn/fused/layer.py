"""The fast supernet layer: the same function and parameters as :class:`MixedLayer`, fused.

:class:`FastMixedLayer` is a :class:`~archtools.nn.blocks.MixedLayer` (same ``blocks``, same
``state_dict`` keys, so weights load both ways) whose forward computes
``sum_i w_i * b_i(x)`` without running the candidates one by one. The inverted-bottleneck
candidates are taken in chunks of equal depthwise kernel K (at most 6 per layer: e x Kg):

1. the chunk's Ghost-expansion 1x1 convs (they all read ``x``) are ONE matrix product over a
   channels-last view, their BN + SiLU one batch norm over the concatenated channels;
2. the cheap depthwise convs are one conv per ghost kernel Kg; the main depthwise KxK conv
   is one conv over the chunk's concatenated expansions; their BN + SiLU one each;
3. Squeeze-Excite is one pool, two segmented matrix products and one multiply;
4. the Ghost projections are one segmented matrix product (one GEMM per candidate, no copy
   of the inputs), one BN, one cheap conv per Kg;
5. the weighted sum over the chunk is one contraction; identity residuals are added once,
   times the sum of their weights.

On small inputs (at most :data:`MERGE_PX` pixels, lean training steps) the three chunks of a
layer run as one, the depthwise kernels 3 and 5 zero-padded to 7.

The depthwise weight gradient on CPU goes through :func:`~archtools.nn.fused.ops.depthwise_conv`
(a native C kernel, :mod:`archtools.nn.fused.kernels`, for K > 3; oneDNN's depthwise kernel for
K = 3). What a training step keeps for its backward pass is set by ``checkpoint``:

- ``"lean"`` (the default; CPU training steps): each chunk is one
  :class:`~archtools.nn.fused.lean.LeanExpand` (expansion, depthwise convs, Squeeze-Excite,
  projection 1x1) and one :class:`~archtools.nn.fused.lean.LeanTail` (the projection's BN,
  cheap conv and BN, the weighted sum), each with a hand-written backward that keeps only
  the raw outputs of its convolutions and recomputes each BN (+ SiLU) from them (no copy of
  the expansion is made). A chunk whose expanded tensor exceeds ``checkpoint_mb`` (default
  16 MiB: the 64x64 layers 0 and 1 at 128x128 input) keeps only its input; its backward
  recomputes the expansion 1x1 and the three depthwise convs from it, but not the
  statistics, Squeeze-Excite or projection, which a whole recomputation would redo
  (``reports/bench-supernet.md`` measures both). :data:`KEEP_LARGEST` (off by default)
  lets the chunks of the largest depthwise kernels keep their conv outputs anyway (their
  7x7 convs cost the most to run again): memory for time. On other devices (and for odd
  widths, which ``fpgnas-v1`` does not have) ``"lean"`` trains as ``"all"``.
- ``"all"``: every chunk under activation checkpointing of the autograd path (only its
  input is kept; its forward is recomputed), a chunk whose expanded tensor exceeds
  ``split_mb`` (default 4 MiB) in pieces of consecutive candidates, so that the backward
  pass holds one piece's tensors at a time; ``"auto"``: only chunks above
  ``checkpoint_mb``; ``"none"``: plain autograd.

A recomputation leaves the batch-norm running statistics alone, so they advance exactly
once per step, as in the naive layer. Evaluation, and steps without gradients, take the
autograd path (nothing is kept).

Candidates can leave the computation (:meth:`FastMixedLayer.set_active`, driven by
:class:`~archtools.search.prune.CandidatePruner`); the layer then computes the sum over the
active ones only, and its step costs what they cost.

Example:
    >>> import torch
    >>> from archtools.space import LAYERS
    >>> naive = MixedLayer(LAYERS[2], ["k3_e1_g3", "k5_e3_g5", "skip"])
    >>> fast = FastMixedLayer.from_mixed(naive)
    >>> x, w = torch.randn(2, 24, 16, 16), torch.tensor([0.2, 0.5, 0.3])
    >>> torch.allclose(fast(x, w), naive(x, w), atol=1e-5)
    True
    >>> sorted(fast.state_dict()) == sorted(naive.state_dict())
    True
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint as torch_checkpoint

from archtools.errors import ArchtoolsError
from archtools.nn.blocks import InvertedBottleneck, MixedLayer, Skip
from archtools.nn.fused.lean import BNPart, LeanExpand, LeanSpec, LeanTail, TailSpec
from archtools.nn.fused.ops import (
    CHANNELS_LAST,
    batch_norm_cat,
    conv1x1,
    depthwise_conv,
    from_rows,
    seg_linear,
    to_rows,
)
from archtools.nn.ops import GhostModule, SqueezeExcite
from archtools.space.candidates import get_candidate
from archtools.space.macro import LayerDef

CheckpointMode = Literal["lean", "auto", "all", "none"]
CHECKPOINT_MODES: tuple[str, ...] = ("lean", "auto", "all", "none")
DEFAULT_CHECKPOINT_MB = 16.0
DEFAULT_CHECKPOINT: CheckpointMode = "lean"
"""``auto`` checkpoints a chunk whose expanded tensor (N x sum of mids x H x W floats at the
layer input) exceeds this many MiB."""
MERGE_PX = 64
"""Lean training steps run all inverted-bottleneck candidates of a layer as ONE chunk (the
depthwise kernels 3 and 5 zero-padded to 7) when the layer's input has at most this many
pixels (8x8; at 128x128 input, layers 5-15). There each op costs more in its fixed overhead
than in its arithmetic: one chunk instead of three is a third of the calls for 1.8x the
(small) main depthwise arithmetic; the depthwise weight gradients are still computed per
true kernel. ``reports/bench-supernet.md`` measures it."""
KEEP_LARGEST = 0
"""Under ``lean``, this many chunks of a layer, those of the largest depthwise kernels, keep
their conv outputs even above ``checkpoint_mb`` (the others recompute theirs). 1 keeps the
7x7 chunks of layers 0 and 1 at 128x128: more peak memory and, in ``archtools bench
supernet``, no speedup beyond the machine's noise (figures in ``reports/bench-supernet.md``).
Hence 0."""
DEFAULT_SPLIT_MB: float | None = 4.0
"""Finer recomputation: a checkpointed chunk whose expanded tensor exceeds this many MiB is
run as several checkpointed pieces (consecutive candidates, each piece under the limit where
one candidate allows), so the backward pass recomputes, and holds, one piece at a time
(None: never split)."""


@dataclass(frozen=True)
class _Ghost:
    """Typed view of a :class:`GhostModule`'s parts."""

    primary: nn.Conv2d
    primary_bn: nn.BatchNorm2d
    cheap: nn.Conv2d
    cheap_bn: nn.BatchNorm2d
    cout: int

    @classmethod
    def of(cls, g: GhostModule) -> _Ghost:
        p, c = g.primary, g.cheap
        return cls(_conv(p[0]), _bn(p[1]), _conv(c[0]), _bn(c[1]), g.cout)

    @property
    def width(self) -> int:
        """Primary (= cheap) channels."""
        return self.primary.out_channels

    @property
    def kernel(self) -> int:
        """Cheap kernel Kg."""
        return _k(self.cheap)


@dataclass(frozen=True)
class _Block:
    """Typed view of an :class:`InvertedBottleneck`'s parts."""

    g1: _Ghost
    dw: nn.Conv2d
    dw_bn: nn.BatchNorm2d
    se: SqueezeExcite
    g2: _Ghost
    residual: bool

    @classmethod
    def of(cls, b: InvertedBottleneck) -> _Block:
        return cls(
            _Ghost.of(b.ghost1), _conv(b.dw[0]), _bn(b.dw[1]), b.se, _Ghost.of(b.ghost2),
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


def _k(conv: nn.Conv2d) -> int:
    return int(conv.kernel_size[0])


@dataclass(frozen=True)
class _Chunk:
    """Inverted-bottleneck candidates of one layer sharing the depthwise kernel K."""

    positions: tuple[int, ...]  # indices into the layer's blocks (canonical order)
    blocks: tuple[_Block, ...]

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


def _chunk_forward(ch: _Chunk, x: Tensor, w: Tensor, training: bool, update: bool) -> Tensor:
    """``sum_i w_i * ghost2_i(se_i(dw_i(ghost1_i(x))))`` over a chunk (no residual)."""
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
        c = depthwise_conv(part, torch.cat([m.cheap.weight for m in mods]), 1)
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
    dw = depthwise_conv(expanded, torch.cat([b.dw.weight for b in blocks]), stride)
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
    return _chunk_tail(ch, from_rows(z2, n, ho, wo), w, training, update)


def _chunk_tail(ch: _Chunk, z2: Tensor, w: Tensor, training: bool, update: bool) -> Tensor:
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
        c2 = depthwise_conv(inp, torch.cat([m.cheap.weight for m in mods]), 1)
        c2 = batch_norm_cat(c2, [m.cheap_bn for m in mods], training, update)
        for i, t in zip(grp, c2.split([q] * len(grp), dim=1), strict=True):
            c2_of[i] = t
    # 5. weighted sum over the chunk: one contraction per Ghost half
    m = len(blocks)
    ysum = [
        torch.einsum("nhwmc,m->nchw", t.permute(0, 2, 3, 1).reshape(n, ho, wo, m, q), w)
        for t in (p2, torch.cat(c2_of, dim=1))
    ]
    return torch.cat([ysum[0], ysum[1][:, : g2[0].cout - q]], dim=1)


def _runs(kernels: Sequence[int], widths: Sequence[int]) -> tuple[tuple[int, int], ...]:
    """``(end channel, kernel)`` of the consecutive runs of equal kernels over side-by-side
    channel ranges of ``widths``.

    Example:
        >>> _runs([3, 3, 5, 3], [2, 4, 2, 1])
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


def _lean_ok(ch: _Chunk) -> bool:
    """Whether :class:`~archtools.nn.fused.lean.LeanExpand` covers the chunk (even widths)."""
    return all(b.g1.cout == 2 * b.g1.width and b.g2.cout == 2 * b.g2.width for b in ch.blocks)


def _lean_chunk_forward(ch: _Chunk, x: Tensor, w: Tensor, recompute: bool = False) -> Tensor:
    """:func:`_chunk_forward` in training, through the lean hand-written backward.

    The candidates are taken in the order of their depthwise kernel, then of their Ghost
    cheap kernel, so that each kernel is one channel range (or a few) of the zero-padded
    convs; a merged chunk (:attr:`FastMixedLayer.merge_px`) holds several depthwise
    kernels. ``recompute``: keep only the chunk's input; the backward recomputes the
    convolutions from it.
    """
    order = sorted(
        range(len(ch.blocks)), key=lambda i: (_k(ch.blocks[i].dw), ch.blocks[i].g1.kernel)
    )
    if order != list(range(len(ch.blocks))):
        ch = _Chunk(tuple(ch.positions[i] for i in order), tuple(ch.blocks[i] for i in order))
        w = w[order]
    blocks = ch.blocks
    widths = [b.g1.width for b in blocks]
    gk = max(b.g1.kernel for b in blocks)
    kmax = max(_k(b.dw) for b in blocks)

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
        main_groups=_runs([_k(b.dw) for b in blocks], widths),
        cheap_kernel=gk,
        cheap_groups=_runs([b.g1.kernel for b in blocks], widths),
        stride=int(blocks[0].dw.stride[0]),
        eps=float(blocks[0].dw_bn.eps),
        groups=(
            tuple(BNPart(b, 0, wi) for b, wi in zip(bn1, widths, strict=True)),
            tuple(BNPart(b, 0, wi) for b, wi in zip(bnc, widths, strict=True)),
            tuple(BNPart(b, 0, wi) for b, wi in zip(bnd, widths, strict=True)),
            tuple(BNPart(b, wi, 2 * wi) for b, wi in zip(bnd, widths, strict=True)),
        ),
        recompute=recompute,
    )
    w1 = torch.cat([b.g1.primary.weight.flatten(1) for b in blocks])
    z2 = cast(Tensor, LeanExpand.apply(spec, x, w1, *params))
    q = spec.q
    g2 = [b.g2 for b in blocks]
    tail = TailSpec(
        q=q,
        cheap_kernel=gk,
        cheap_groups=_runs([g.kernel for g in g2], [q] * len(g2)),
        eps=float(g2[0].primary_bn.eps),
        groups=(
            tuple(BNPart(g.primary_bn, 0, q) for g in g2),
            tuple(BNPart(g.cheap_bn, 0, q) for g in g2),
        ),
    )
    tail_params = [
        cat([g.primary_bn.weight for g in g2]), cat([g.primary_bn.bias for g in g2]),
        cat([pad(g.cheap.weight) for g in g2]),
        cat([g.cheap_bn.weight for g in g2]), cat([g.cheap_bn.bias for g in g2]),
    ]  # fmt: skip
    return cast(Tensor, LeanTail.apply(tail, z2, w, *tail_params))


class FastMixedLayer(MixedLayer):
    """A :class:`MixedLayer` with a fused, lean forward (same function, same parameters).

    Args:
        layer: the layer.
        names: candidate names (or indices) held.
        checkpoint: ``all`` (every chunk), ``auto`` (chunks whose expanded tensor exceeds
            ``checkpoint_mb``) or ``none``.
        checkpoint_mb: threshold of ``auto`` in MiB.
        split_mb: under ``all`` and ``auto``, checkpointed chunks above this many MiB of
            expansion run in pieces.

    Attributes:
        active: one bool per held block (canonical order); False = left the computation.
        checkpoint: the checkpointing mode.
        checkpoint_mb: the ``auto`` threshold.
        merge_px: lean CPU training steps run the layer as one chunk when its input has at
            most this many pixels (default :data:`MERGE_PX`; 0: never).
        keep_largest: under ``lean``, chunks of this many of the largest depthwise kernels
            keep their conv outputs above ``checkpoint_mb`` (default :data:`KEEP_LARGEST`;
            0: every large chunk recomputes).
    """

    def __init__(
        self,
        layer: LayerDef,
        names: Sequence[str | int],
        checkpoint: CheckpointMode = DEFAULT_CHECKPOINT,
        checkpoint_mb: float = DEFAULT_CHECKPOINT_MB,
        split_mb: float | None = DEFAULT_SPLIT_MB,
    ) -> None:
        super().__init__(layer, names)
        self._setup(checkpoint, checkpoint_mb, split_mb)

    def _setup(self, checkpoint: str, checkpoint_mb: float, split_mb: float | None) -> None:
        if checkpoint not in CHECKPOINT_MODES:
            raise ArchtoolsError(
                f"checkpoint must be one of {', '.join(CHECKPOINT_MODES)}, got {checkpoint!r}",
                where=f"layer {self.layer.index}",
            )
        self.checkpoint = checkpoint
        self.checkpoint_mb = float(checkpoint_mb)
        self.split_mb = None if split_mb is None else float(split_mb)
        self.merge_px = MERGE_PX
        self.keep_largest = KEEP_LARGEST
        self.active: list[bool] = [True] * len(self.blocks)
        self._chunks: list[_Chunk] | None = None
        self._merged: list[_Chunk] | None = None

    @classmethod
    def from_mixed(
        cls,
        mixed: MixedLayer,
        checkpoint: CheckpointMode = DEFAULT_CHECKPOINT,
        checkpoint_mb: float = DEFAULT_CHECKPOINT_MB,
        split_mb: float | None = DEFAULT_SPLIT_MB,
    ) -> FastMixedLayer:
        """A fast layer sharing ``mixed``'s blocks (the same parameter tensors, no copy)."""
        fast = cls.__new__(cls)
        nn.Module.__init__(fast)
        fast.layer = mixed.layer
        fast.blocks = mixed.blocks
        fast.train(mixed.training)
        fast._setup(checkpoint, checkpoint_mb, split_mb)
        return fast

    def set_active(self, active: Sequence[bool]) -> None:
        """Choose which held blocks take part (one bool per block, at least one True)."""
        flags = [bool(a) for a in active]
        where = f"layer {self.layer.index}"
        if len(flags) != len(self.blocks):
            raise ArchtoolsError(f"expected {len(self.blocks)} flags, got {len(flags)}", where)
        if not any(flags):
            raise ArchtoolsError("a layer needs at least one active candidate", where=where)
        if flags != self.active:
            self.active = flags
            self._chunks = self._merged = None

    def chunks(self) -> list[_Chunk]:
        """The active inverted-bottleneck candidates grouped by depthwise kernel K."""
        if self._chunks is None:
            by_k: dict[int, list[tuple[int, InvertedBottleneck]]] = {}
            for j, (name, blk) in enumerate(self.blocks.items()):
                cand = get_candidate(name)
                if self.active[j] and not cand.is_skip and isinstance(blk, InvertedBottleneck):
                    by_k.setdefault(cast(int, cand.kernel), []).append((j, blk))
            self._chunks = [
                _Chunk(tuple(j for j, _ in v), tuple(_Block.of(b) for _, b in v))
                for v in by_k.values()
            ]
        return self._chunks

    def _chunks_for(self, x: Tensor) -> list[_Chunk]:
        """:meth:`chunks`, or all of them as one where the lean step merges them."""
        chunks = self.chunks()
        if (
            len(chunks) < 2
            or x.shape[-2] * x.shape[-1] > self.merge_px
            or not self._lean_step(x)
            or not all(_lean_ok(ch) for ch in chunks)
        ):
            return chunks
        if self._merged is None:
            self._merged = [
                _Chunk(
                    tuple(j for ch in chunks for j in ch.positions),
                    tuple(b for ch in chunks for b in ch.blocks),
                )
            ]
        return self._merged

    def _lean_step(self, x: Tensor) -> bool:
        """Whether ``x`` takes the lean path (a CPU training step with gradients)."""
        return (
            self.checkpoint == "lean"
            and self.training
            and torch.is_grad_enabled()
            and x.device.type == "cpu"
            and x.shape[0] * x.shape[-2] * x.shape[-1] > 1
        )

    @staticmethod
    def _mib(mids: int, x: Tensor) -> float:
        return x.shape[0] * mids * x.shape[-2] * x.shape[-1] * x.element_size() / 2**20

    def _wants_checkpoint(self, ch: _Chunk, x: Tensor) -> bool:
        if self.checkpoint == "none" or not torch.is_grad_enabled():
            return False
        if self.checkpoint == "all":
            return True
        return self._mib(ch.mid_total, x) > self.checkpoint_mb

    def _pieces(self, ch: _Chunk, x: Tensor) -> list[tuple[list[int], _Chunk]]:
        """``ch`` cut into consecutive pieces under ``split_mb`` (chunk-local indices, piece)."""
        if self.split_mb is None or self._mib(ch.mid_total, x) <= self.split_mb:
            return [(list(range(len(ch.blocks))), ch)]
        groups: list[list[int]] = [[]]
        for i, b in enumerate(ch.blocks):
            size = sum(ch.blocks[j].mid for j in groups[-1]) + b.mid
            if groups[-1] and self._mib(size, x) > self.split_mb:
                groups.append([])
            groups[-1].append(i)
        return [
            (g, _Chunk(tuple(ch.positions[i] for i in g), tuple(ch.blocks[i] for i in g)))
            for g in groups
        ]

    def _run_chunk(self, ch: _Chunk, x: Tensor, w: Tensor) -> Tensor:
        if self.checkpoint == "lean":
            if not (self.training and torch.is_grad_enabled()):
                return _chunk_forward(ch, x, w, self.training, True)
            if not (self._lean_step(x) and _lean_ok(ch)):  # elsewhere "lean" trains as "all"
                return self._run_pieces(ch, x, w)
            big = self._mib(ch.mid_total, x) > self.checkpoint_mb
            return _lean_chunk_forward(ch, x, w, big and not self._keeps(ch))
        if not self._wants_checkpoint(ch, x):
            return _chunk_forward(ch, x, w, self.training, True)
        return self._run_pieces(ch, x, w)

    def _keeps(self, ch: _Chunk) -> bool:
        """Whether ``ch`` is one of the :attr:`keep_largest` chunks of the largest kernels."""
        kernels = sorted({_k(c.blocks[0].dw) for c in self.chunks()}, reverse=True)
        return _k(ch.blocks[0].dw) in kernels[: self.keep_largest]

    def _run_pieces(self, ch: _Chunk, x: Tensor, w: Tensor) -> Tensor:
        out: Tensor | None = None
        for local, piece in self._pieces(ch, x):
            wp = w[local] if len(local) < len(ch.blocks) else w
            y = self._checkpointed(piece, x, wp)
            out = y if out is None else out + y
        assert out is not None
        return out

    def _checkpointed(self, ch: _Chunk, x: Tensor, w: Tensor) -> Tensor:
        training = self.training
        calls = [0]

        def run(xx: Tensor, ww: Tensor) -> Tensor:
            calls[0] += 1  # the first call is the forward; later ones recompute it
            return _chunk_forward(ch, xx, ww, training, calls[0] == 1)

        out = torch_checkpoint(run, x, w, use_reentrant=False, preserve_rng_state=False)
        return cast(Tensor, out)

    def forward(self, x: Tensor, weights: Tensor | None = None) -> Tensor:
        """``sum_j w_j * b_j(x)`` over the active blocks (see :class:`MixedLayer`)."""
        where = f"layer {self.layer.index}"
        count = len(self.blocks)
        if weights is None:
            weights = x.new_ones(count)
        elif tuple(weights.shape) != (count,):
            raise ArchtoolsError(
                f"expected {count} weights, got shape {tuple(weights.shape)}", where=where
            )
        if x.device.type == "cpu":
            x = x.contiguous(memory_format=CHANNELS_LAST)
        out: Tensor | None = None
        residual: list[int] = []
        for ch in self._chunks_for(x):
            w = weights[list(ch.positions)]
            y = self._run_chunk(ch, x, w)
            out = y if out is None else out + y
            if ch.blocks[0].residual:
                residual += ch.positions
        if residual:
            assert out is not None
            out = out + weights[residual].sum() * x
        for j, blk in enumerate(self.blocks.values()):
            if self.active[j] and isinstance(blk, Skip):
                term = weights[j] * blk(x)
                out = term if out is None else out + term
        if out is None:  # pragma: no cover - set_active keeps one block
            raise ArchtoolsError("nothing to sum", where=where)
        return out


def to_fast(
    net: nn.Module,
    checkpoint: CheckpointMode = DEFAULT_CHECKPOINT,
    checkpoint_mb: float = DEFAULT_CHECKPOINT_MB,
    split_mb: float | None = DEFAULT_SPLIT_MB,
) -> nn.Module:
    """Swap every :class:`MixedLayer` in ``net.layers`` for a :class:`FastMixedLayer` in place.

    The fast layers share the naive layers' blocks, so parameters, buffers and ``state_dict``
    keys are unchanged. Returns ``net``.

    Example:
        >>> from archtools.nn.network import Network
        >>> net = to_fast(Network(None, 9, [["skip", "k3_e1_g3"]] * 16))
        >>> type(net.layers[0]).__name__
        'FastMixedLayer'
    """
    layers = cast(nn.ModuleList, net.layers)
    for i, layer in enumerate(layers):
        if isinstance(layer, MixedLayer) and not isinstance(layer, FastMixedLayer):
            layers[i] = FastMixedLayer.from_mixed(layer, checkpoint, checkpoint_mb, split_mb)
    return net


def to_naive(net: nn.Module) -> nn.Module:
    """Swap every :class:`FastMixedLayer` in ``net.layers`` back for a plain :class:`MixedLayer`."""
    layers = cast(nn.ModuleList, net.layers)
    for i, layer in enumerate(layers):
        if isinstance(layer, FastMixedLayer):
            naive = MixedLayer.__new__(MixedLayer)
            nn.Module.__init__(naive)
            naive.layer, naive.blocks = layer.layer, layer.blocks
            naive.train(layer.training)
            layers[i] = naive
    return net


def apply_live(layers: Sequence[nn.Module], live: Tensor) -> None:
    """Set each :class:`FastMixedLayer` in ``layers`` to run the blocks ``live`` (16 x 19) marks.

    Other layers (naive ones) are left alone: they keep running every block.
    """
    for i, layer in enumerate(layers):
        if isinstance(layer, FastMixedLayer):
            layer.set_active([bool(live[i, get_candidate(n).index]) for n in layer.names])
