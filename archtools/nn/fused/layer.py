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
once per step, as in the naive layer. The code paths with native kernels are chosen by the
layer's :class:`~archtools.nn.fused.options.FusedOptions` (``options``); the chunks and
their forward paths are in :mod:`archtools.nn.fused.chunks`.

The forward pass never waits for the device: the weights of a chunk are gathered with
index tensors built once per set of active candidates on the layer's device (they move
with ``.to()``), never with Python lists (each would be a blocking host-to-device copy).
Under autocast the autograd path runs in the autocast dtype and the lean path in float32
(:mod:`archtools.nn.fused.lean`). Evaluation, and steps without gradients, take the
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

from collections.abc import Callable, Sequence
from typing import Literal, cast

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint as torch_checkpoint

from archtools.errors import ArchtoolsError
from archtools.nn.blocks import InvertedBottleneck, MixedLayer, Skip
from archtools.nn.fused.chunks import (
    Block,
    Chunk,
    chunk_forward,
    kernel_of,
    lean_chunk_forward,
    lean_ok,
    lean_order,
)
from archtools.nn.fused.ops import CHANNELS_LAST
from archtools.nn.fused.options import DEFAULT_OPTIONS, FusedOptions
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


class FastMixedLayer(MixedLayer):
    """A :class:`MixedLayer` with a fused, lean forward (same function, same parameters).

    Args:
        layer: the layer.
        names: candidate names (or indices) held.
        checkpoint: ``lean``, ``all`` (every chunk), ``auto`` (chunks whose expanded tensor
            exceeds ``checkpoint_mb``) or ``none``.
        checkpoint_mb: threshold of ``auto`` (and of ``lean``'s recomputation) in MiB.
        split_mb: under ``all`` and ``auto``, checkpointed chunks above this many MiB of
            expansion run in pieces.
        options: the code paths with native kernels (:class:`FusedOptions`).

    Attributes:
        active: one bool per held block (canonical order); False = left the computation.
        checkpoint: the checkpointing mode.
        checkpoint_mb: the ``auto`` threshold.
        options: the :class:`FusedOptions` every op of the layer is given.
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
        options: FusedOptions = DEFAULT_OPTIONS,
    ) -> None:
        super().__init__(layer, names)
        self._setup(checkpoint, checkpoint_mb, split_mb, options)

    def _setup(
        self, checkpoint: str, checkpoint_mb: float, split_mb: float | None, options: FusedOptions
    ) -> None:
        if checkpoint not in CHECKPOINT_MODES:
            raise ArchtoolsError(
                f"checkpoint must be one of {', '.join(CHECKPOINT_MODES)}, got {checkpoint!r}",
                where=f"layer {self.layer.index}",
            )
        self.checkpoint = checkpoint
        self.checkpoint_mb = float(checkpoint_mb)
        self.split_mb = None if split_mb is None else float(split_mb)
        self.options = options
        self.merge_px = MERGE_PX
        self.keep_largest = KEEP_LARGEST
        self.active: list[bool] = [True] * len(self.blocks)
        self._rebuild()

    @classmethod
    def from_mixed(
        cls,
        mixed: MixedLayer,
        checkpoint: CheckpointMode = DEFAULT_CHECKPOINT,
        checkpoint_mb: float = DEFAULT_CHECKPOINT_MB,
        split_mb: float | None = DEFAULT_SPLIT_MB,
        options: FusedOptions = DEFAULT_OPTIONS,
    ) -> FastMixedLayer:
        """A fast layer sharing ``mixed``'s blocks (the same parameter tensors, no copy)."""
        fast = cls.__new__(cls)
        nn.Module.__init__(fast)
        fast.layer = mixed.layer
        fast.blocks = mixed.blocks
        fast.train(mixed.training)
        fast._setup(checkpoint, checkpoint_mb, split_mb, options)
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
            self._rebuild()

    def _rebuild(self) -> None:
        """The chunks of the active blocks, their lean orders, and the index tensor of them.

        Every set of positions a forward pass gathers weights for (each chunk, the merged
        chunk, their lean orders, the residual candidates) is one slice of ``_index``, a
        long tensor on the layer's device (moved by :meth:`_apply`).
        """
        by_k: dict[int, list[tuple[int, InvertedBottleneck]]] = {}
        for j, (name, blk) in enumerate(self.blocks.items()):
            cand = get_candidate(name)
            if self.active[j] and not cand.is_skip and isinstance(blk, InvertedBottleneck):
                by_k.setdefault(cast(int, cand.kernel), []).append((j, blk))
        self._chunks = [
            Chunk(tuple(j for j, _ in v), tuple(Block.of(b) for _, b in v)) for v in by_k.values()
        ]
        chunks = self._chunks
        self._merged = (
            Chunk(
                tuple(j for ch in chunks for j in ch.positions),
                tuple(b for ch in chunks for b in ch.blocks),
            )
            if len(chunks) >= 2
            else None
        )
        every = [*chunks, *([self._merged] if self._merged is not None else [])]
        self._lean = {ch.positions: lean_order(ch) for ch in every}
        self._residual = tuple(j for ch in chunks if ch.blocks[0].residual for j in ch.positions)
        sets = {ch.positions for ch in every} | {ch.positions for ch in self._lean.values()}
        sets.add(self._residual)
        flat: list[int] = []
        self._slices: dict[tuple[int, ...], slice] = {}
        for pos in sorted(sets):
            self._slices[pos] = slice(len(flat), len(flat) + len(pos))
            flat += pos
        old = getattr(self, "_index", None)
        device = old.device if isinstance(old, Tensor) else _device_of(self)
        self._index = torch.tensor(flat, dtype=torch.long, device=device)

    def _apply(self, fn: Callable[[Tensor], Tensor], recurse: bool = True) -> FastMixedLayer:
        """``nn.Module._apply`` (``.to()``, ``.cuda()``, ...), moving ``_index`` along."""
        super()._apply(fn, recurse)
        self._index = fn(self._index)
        return self

    def _take(self, weights: Tensor, positions: tuple[int, ...]) -> Tensor:
        """``weights[positions]`` by an index tensor on the device (no host round trip)."""
        idx = self._index[self._slices[positions]]
        if idx.device != weights.device:  # a layer not moved with its weights: copy once
            self._index = self._index.to(weights.device)
            idx = self._index[self._slices[positions]]
        return weights.index_select(0, idx)

    def chunks(self) -> list[Chunk]:
        """The active inverted-bottleneck candidates grouped by depthwise kernel K."""
        return self._chunks

    def _chunks_for(self, x: Tensor) -> list[Chunk]:
        """:meth:`chunks`, or all of them as one where the lean step merges them."""
        chunks = self.chunks()
        if (
            self._merged is None
            or x.shape[-2] * x.shape[-1] > self.merge_px
            or not self._lean_step(x)
            or not all(lean_ok(ch) for ch in chunks)
        ):
            return chunks
        return [self._merged]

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

    def _wants_checkpoint(self, ch: Chunk, x: Tensor) -> bool:
        if self.checkpoint == "none" or not torch.is_grad_enabled():
            return False
        if self.checkpoint == "all":
            return True
        return self._mib(ch.mid_total, x) > self.checkpoint_mb

    def _pieces(self, ch: Chunk, x: Tensor) -> list[tuple[slice, Chunk]]:
        """``ch`` cut into consecutive pieces under ``split_mb`` (chunk-local range, piece)."""
        if self.split_mb is None or self._mib(ch.mid_total, x) <= self.split_mb:
            return [(slice(0, len(ch.blocks)), ch)]
        groups: list[list[int]] = [[]]
        for i, b in enumerate(ch.blocks):
            size = sum(ch.blocks[j].mid for j in groups[-1]) + b.mid
            if groups[-1] and self._mib(size, x) > self.split_mb:
                groups.append([])
            groups[-1].append(i)
        return [
            (
                slice(g[0], g[-1] + 1),
                Chunk(tuple(ch.positions[i] for i in g), tuple(ch.blocks[i] for i in g)),
            )
            for g in groups
        ]

    def _run_chunk(self, ch: Chunk, x: Tensor, weights: Tensor) -> Tensor:
        opts = self.options
        if self.checkpoint == "lean":
            if not (self.training and torch.is_grad_enabled()):
                return chunk_forward(ch, x, self._take(weights, ch.positions), self.training,
                                     True, opts)  # fmt: skip
            if not (self._lean_step(x) and lean_ok(ch)):  # elsewhere "lean" trains as "all"
                return self._run_pieces(ch, x, self._take(weights, ch.positions))
            big = self._mib(ch.mid_total, x) > self.checkpoint_mb
            lean = self._lean[ch.positions]
            w = self._take(weights, lean.positions)
            return lean_chunk_forward(lean, x, w, big and not self._keeps(ch), opts)
        w = self._take(weights, ch.positions)
        if not self._wants_checkpoint(ch, x):
            return chunk_forward(ch, x, w, self.training, True, opts)
        return self._run_pieces(ch, x, w)

    def _keeps(self, ch: Chunk) -> bool:
        """Whether ``ch`` is one of the :attr:`keep_largest` chunks of the largest kernels."""
        kernels = sorted({kernel_of(c.blocks[0].dw) for c in self.chunks()}, reverse=True)
        return kernel_of(ch.blocks[0].dw) in kernels[: self.keep_largest]

    def _run_pieces(self, ch: Chunk, x: Tensor, w: Tensor) -> Tensor:
        out: Tensor | None = None
        for local, piece in self._pieces(ch, x):
            y = self._checkpointed(piece, x, w[local])
            out = y if out is None else out + y
        assert out is not None
        return out

    def _checkpointed(self, ch: Chunk, x: Tensor, w: Tensor) -> Tensor:
        training, opts = self.training, self.options
        calls = [0]

        def run(xx: Tensor, ww: Tensor) -> Tensor:
            calls[0] += 1  # the first call is the forward; later ones recompute it
            return chunk_forward(ch, xx, ww, training, calls[0] == 1, opts)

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
        for ch in self._chunks_for(x):
            y = self._run_chunk(ch, x, weights)
            out = y if out is None else out + y
        if self._residual:
            assert out is not None
            out = out + self._take(weights, self._residual).sum() * x
        for j, blk in enumerate(self.blocks.values()):
            if self.active[j] and isinstance(blk, Skip):
                term = weights[j] * blk(x)
                out = term if out is None else out + term
        if out is None:  # pragma: no cover - set_active keeps one block
            raise ArchtoolsError("nothing to sum", where=where)
        return out


def _device_of(module: nn.Module) -> torch.device:
    """The device of ``module``'s first parameter (CPU for a module without any)."""
    for p in module.parameters():
        return p.device
    return torch.device("cpu")


def to_fast(
    net: nn.Module,
    checkpoint: CheckpointMode = DEFAULT_CHECKPOINT,
    checkpoint_mb: float = DEFAULT_CHECKPOINT_MB,
    split_mb: float | None = DEFAULT_SPLIT_MB,
    options: FusedOptions = DEFAULT_OPTIONS,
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
            layers[i] = FastMixedLayer.from_mixed(
                layer, checkpoint, checkpoint_mb, split_mb, options
            )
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
