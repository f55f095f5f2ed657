"""Fused building ops of the fast supernet layer (:mod:`archtools.nn.fused.layer`).

Each op computes, over channels concatenated from several candidates, exactly what the
per-candidate modules of :mod:`archtools.nn.ops` compute one by one, reading those modules'
own parameters (concatenated on the fly, so gradients flow back to them):

- :func:`conv1x1`: a 1x1 convolution as one matrix product over a channels-last view;
- :func:`batch_norm_cat`: batch norm (+ SiLU) over the channels of several ``BatchNorm2d``
  modules at once; in training mode their running statistics are updated as each module
  would update its own (or left alone, for a recomputation under checkpointing);
- :func:`depthwise_conv`: a depthwise convolution whose weight gradient on CPU avoids
  oneDNN's slow generic path for kernels wider than 3 (it computes the gradient in column
  strips of width <= 3, which oneDNN serves with its depthwise kernel);
- :func:`seg_linear`: block-diagonal linear map (one weight per channel segment) without
  building the block-diagonal matrix.

Under autocast (AMP) the two hand-written autograd functions run in the autocast dtype:
their wrappers cast the inputs to it (:func:`amp_dtype`) and call them with autocast off,
so forward and backward see one dtype (the weights' gradients are cast back by autograd),
as autocast's own ``conv2d`` and ``linear`` would compute them.

Example:
    >>> import torch
    >>> from torch import nn
    >>> x = torch.randn(2, 4, 9, 9, requires_grad=True)
    >>> w = torch.randn(4, 1, 5, 5, requires_grad=True)
    >>> ref = nn.functional.conv2d(x, w, padding=2, groups=4)
    >>> torch.allclose(depthwise_conv(x, w, 1), ref, atol=1e-5)
    True
    >>> gx, gw = torch.autograd.grad(depthwise_conv(x, w, 1).sum(), [x, w])
    >>> rx, rw = torch.autograd.grad(ref.sum(), [x, w])
    >>> torch.allclose(gw, rw, atol=1e-4) and torch.allclose(gx, rx, atol=1e-5)
    True
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from archtools.nn.fused import kernels

CHANNELS_LAST = torch.channels_last
STRIP = 3
"""Widest kernel column strip oneDNN's depthwise weight-gradient kernel takes on CPU."""


def retain_freed_memory() -> bool:
    """Ask glibc's malloc to keep freed memory for reuse instead of unmapping it (process-wide).

    A fused step allocates and frees tensors of tens of MiB; by default glibc serves each with
    a fresh ``mmap`` and returns it with ``munmap``, so every step pays page faults (seconds of
    system time per step at 128x128, batch 8). This sets ``M_MMAP_MAX = 0`` and a 1 GiB
    ``M_TRIM_THRESHOLD``. Returns False (and does nothing) where glibc is not available.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_max = -1, -4
    done = bool(mallopt(m_mmap_max, 0)) and bool(mallopt(m_trim_threshold, 2**30))
    _ALLOCATOR["kept"] = _ALLOCATOR["kept"] or done
    return done


_ALLOCATOR = {"kept": False}
"""Whether this process has set the allocator (a ``mallopt`` is not taken back)."""


def allocator_settings(keep_freed_memory: bool) -> dict[str, bool]:
    """Apply a run's allocator setting; return what ``run.json`` records of it.

    ``keep_freed_memory`` True calls :func:`retain_freed_memory` (once is enough: later calls
    repeat the same ``mallopt``); False leaves the allocator alone. The setting is
    process-wide and cannot be taken back, so ``in_effect`` says whether this process has it,
    set by this run or an earlier one in the same process.

    Example:
        >>> allocator_settings(False)["keep_freed_memory"]
        False
    """
    if keep_freed_memory:
        retain_freed_memory()
    return {"keep_freed_memory": keep_freed_memory, "in_effect": _ALLOCATOR["kept"]}


def to_rows(x: Tensor) -> Tensor:
    """(N, C, H, W) -> (N*H*W, C); a view when ``x`` is channels-last."""
    n, c, h, w = x.shape
    return x.permute(0, 2, 3, 1).reshape(n * h * w, c)


def from_rows(y: Tensor, n: int, h: int, w: int) -> Tensor:
    """(N*H*W, C) -> (N, C, H, W) channels-last view."""
    return y.view(n, h, w, -1).permute(0, 3, 1, 2)


def conv1x1(x: Tensor, weight: Tensor) -> Tensor:
    """Bias-free 1x1 convolution (stride 1) as one matrix product; channels-last result."""
    n, _, h, w = x.shape
    return from_rows(F.linear(to_rows(x), weight.flatten(1)), n, h, w)


def bn_momentum(bn: nn.BatchNorm2d) -> float:
    """The running-statistics factor of ``bn``'s next training forward (as ``BatchNorm2d``).

    ``momentum``, or the cumulative average ``1 / (num_batches_tracked + 1)`` when it is None.

    Example:
        >>> bn_momentum(nn.BatchNorm2d(4)), bn_momentum(nn.BatchNorm2d(4, momentum=None))
        (0.1, 1.0)
    """
    if bn.momentum is not None:
        return float(bn.momentum)
    tracked = bn.num_batches_tracked
    return 1.0 / (float(tracked) + 1.0 if tracked is not None else 1.0)


def batch_norm_cat(
    z: Tensor,
    bns: Sequence[nn.BatchNorm2d],
    training: bool,
    update_stats: bool = True,
    act: bool = False,
) -> Tensor:
    """Batch norm of ``z`` whose channels are those of ``bns`` in order, then SiLU if ``act``.

    Args:
        z: (N, sum of the modules' features, H, W).
        bns: the modules whose parameters and statistics the channels use.
        training: batch statistics (and running-statistics update) or running statistics.
        update_stats: in training, update each module's running statistics and
            ``num_batches_tracked`` as its own forward would; False for a recomputation.
        act: apply SiLU.

    Returns:
        The normalised (and activated) tensor.
    """
    first = bns[0]
    weight = torch.cat([b.weight for b in bns])
    bias = torch.cat([b.bias for b in bns])
    mean = torch.cat([b.running_mean for b in bns if b.running_mean is not None])
    var = torch.cat([b.running_var for b in bns if b.running_var is not None])
    momentum = bn_momentum(first) if training and update_stats else 0.0
    y = F.batch_norm(z, mean, var, weight, bias, training, momentum, first.eps)
    if training and update_stats:
        sizes = [b.num_features for b in bns]
        with torch.no_grad():  # multi-tensor ops: one call for all the modules
            dst: list[Tensor] = []
            src: list[Tensor] = []
            for b, m, v in zip(bns, mean.split(sizes), var.split(sizes), strict=True):
                if b.running_mean is not None and b.running_var is not None:
                    dst += [b.running_mean, b.running_var]
                    src += [m, v]
            if dst:
                torch._foreach_copy_(dst, src)
            tracked = [b.num_batches_tracked for b in bns if b.num_batches_tracked is not None]
            if tracked:
                torch._foreach_add_(tracked, 1)
    return F.silu(y) if act else y


def amp_dtype(x: Tensor) -> torch.dtype | None:
    """The autocast dtype for ``x``'s device where autocast is on there, else None.

    Example:
        >>> with torch.autocast("cpu", dtype=torch.bfloat16):
        ...     amp_dtype(torch.zeros(1))
        torch.bfloat16
        >>> amp_dtype(torch.zeros(1)) is None
        True
    """
    kind = x.device.type
    if kind not in ("cpu", "cuda", "xpu", "mps") or not torch.is_autocast_enabled(kind):
        return None
    return torch.get_autocast_dtype(kind)


def depthwise_weight_grad(
    g: Tensor, x: Tensor, k: int, s: int, p: int, native: bool = True
) -> Tensor:
    """Weight gradient (C, 1, k, k) of a depthwise conv (stride s, pad p) on CPU.

    K <= 3: oneDNN's depthwise kernel. K > 3: the native kernel (:mod:`archtools.nn.fused.kernels`)
    for float32 where it is available and ``native`` allows it, else oneDNN's depthwise
    kernel in column strips of width <= 3 (its generic path for wide kernels is slow).

    Example:
        >>> x, g = torch.randn(1, 4, 6, 6), torch.randn(1, 4, 6, 6)
        >>> depthwise_weight_grad(g, x, 5, 1, 2).shape
        torch.Size([4, 1, 5, 5])
    """
    c = x.shape[1]
    if native and k > STRIP and x.dtype == torch.float32 and kernels.available():
        return kernels.dw_weight_grad(g, x, k, s, p)
    conv_bw = torch.ops.aten.convolution_backward
    mask = [False, True, False]
    if k <= STRIP:
        dummy = x.new_empty((c, 1, k, k))
        return conv_bw(g, x, dummy, None, [s, s], [p, p], [1, 1], False, [0, 0], c, mask)[1]
    wo = g.shape[-1]
    xp = F.pad(x, (p, p, 0, 0)).contiguous(memory_format=CHANNELS_LAST)
    parts = []
    for j0 in range(0, k, STRIP):
        wj = min(STRIP, k - j0)
        span = (wo - 1) * s + wj
        xs = xp[:, :, :, j0 : j0 + span].contiguous(memory_format=CHANNELS_LAST)
        dummy = x.new_empty((c, 1, k, wj))
        gw = conv_bw(g, xs, dummy, None, [s, s], [p, 0], [1, 1], False, [0, 0], c, mask)[1]
        parts.append(gw)
    return torch.cat(parts, dim=3)


class _DepthwiseConv(torch.autograd.Function):
    """Depthwise conv (no bias, pad k//2) with the strip weight gradient (CPU)."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, weight: Tensor, stride: int, native: bool) -> Tensor:
        pad = weight.shape[-1] // 2
        ctx.save_for_backward(x, weight)
        ctx.stride, ctx.pad, ctx.native = stride, pad, native
        return F.conv2d(x, weight, None, stride, pad, 1, x.shape[1])

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor | None, None, None]:
        x, weight = ctx.saved_tensors
        s, p, c = ctx.stride, ctx.pad, x.shape[1]
        grad = grad.contiguous(memory_format=CHANNELS_LAST)
        gx = gw = None
        if ctx.needs_input_grad[0]:
            gx = torch.ops.aten.convolution_backward(
                grad, x, weight, None, [s, s], [p, p], [1, 1], False, [0, 0], c,
                [True, False, False],
            )[0]  # fmt: skip
        if ctx.needs_input_grad[1]:
            gw = depthwise_weight_grad(grad, x, weight.shape[-1], s, p, ctx.native)
        return gx, gw, None, None


def depthwise_conv(x: Tensor, weight: Tensor, stride: int, native: bool = True) -> Tensor:
    """Depthwise ``k x k`` conv, pad ``k // 2``, no bias, as ``ConvBNAct``'s conv computes it.

    Args:
        x: (N, C, H, W).
        weight: (C, 1, k, k).
        stride: stride.
        native: the native weight gradient may run (:func:`depthwise_weight_grad`).

    Returns:
        (N, C, H', W'), channels-last on CPU; in the autocast dtype under autocast.
    """
    if x.device.type != "cpu":
        return F.conv2d(x, weight, None, stride, weight.shape[-1] // 2, 1, x.shape[1])
    dt = amp_dtype(x)
    if dt is not None:
        x, weight = x.to(dt), weight.to(dt)
    with torch.autocast("cpu", enabled=False):
        out: Tensor = _DepthwiseConv.apply(
            x.contiguous(memory_format=CHANNELS_LAST), weight, stride, native
        )
    return out


def seg_mm(
    x: Tensor, sizes: Sequence[int], weights: Sequence[Tensor], transpose: bool = False
) -> Tensor:
    """``cat_i(x_i @ W_i)`` (``W_i^T`` with ``transpose``) over the column segments ``x_i``.

    Example:
        >>> seg_mm(torch.ones(1, 3), [1, 2], [torch.ones(1, 2), torch.ones(2, 1)])
        tensor([[1., 1., 2.]])
    """
    parts = x.split(list(sizes), dim=1)
    return torch.cat(
        [xi @ (wi.t() if transpose else wi) for xi, wi in zip(parts, weights, strict=True)], dim=1
    )


class _SegLinear(torch.autograd.Function):
    """Rows (R, sum m_i) times block-diagonal [W_i^T]: (R, sum o_i), one GEMM per segment."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, sizes: list[int], *weights: Tensor) -> Tensor:
        ctx.save_for_backward(x, *weights)
        ctx.sizes = sizes
        return seg_mm(x, sizes, weights, transpose=True)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        x, *weights = ctx.saved_tensors
        xs = x.split(ctx.sizes, dim=1)
        gs = grad.split([w.shape[0] for w in weights], dim=1)
        gx = None
        if ctx.needs_input_grad[0]:
            gx = seg_mm(grad, [w.shape[0] for w in weights], weights)
        gws = [
            gi.t() @ xi if ctx.needs_input_grad[2 + j] else None
            for j, (gi, xi) in enumerate(zip(gs, xs, strict=True))
        ]
        return (gx, None, *gws)


def seg_linear(x: Tensor, sizes: list[int], weights: Sequence[Tensor]) -> Tensor:
    """``cat_i(x_i @ W_i^T)`` for the column segments ``x_i`` of ``x`` (sizes ``sizes``).

    Example:
        >>> x = torch.ones(3, 5)
        >>> seg_linear(x, [2, 3], [torch.ones(1, 2), torch.ones(2, 3)])
        tensor([[2., 3., 3.],
                [2., 3., 3.],
                [2., 3., 3.]])
    """
    ws = [w.flatten(1) for w in weights]
    dt = amp_dtype(x)
    if dt is None:
        out: Tensor = _SegLinear.apply(x, list(sizes), *ws)
        return out
    with torch.autocast(x.device.type, enabled=False):
        out = _SegLinear.apply(x.to(dt), list(sizes), *[w.to(dt) for w in ws])
    return out
