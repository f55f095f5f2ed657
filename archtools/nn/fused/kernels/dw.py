"""Depthwise convolutions: the weight gradient, and convs of a BN + SiLU activation.

:func:`dw_weight_grad` exists because oneDNN serves the depthwise weight gradient for
``K <= 3`` with a blocked kernel but falls back to a generic path for 5x5 and 7x7 (at a 4x4
input, a 7x7 weight gradient took ~120 ms where the 3x3 one took 0.4 ms). :func:`dw_act`
runs depthwise convs of a BN + SiLU activation without storing it (``csrc/dw_act.c``).

Example:
    >>> import torch
    >>> from archtools.nn.fused.kernels import available
    >>> x = torch.randn(2, 16, 9, 9).contiguous(memory_format=torch.channels_last)
    >>> g = torch.randn(2, 16, 9, 9).contiguous(memory_format=torch.channels_last)
    >>> ref = torch.ops.aten.convolution_backward(
    ...     g, x, x.new_empty(16, 1, 5, 5), None, [1, 1], [2, 2], [1, 1], False, [0, 0], 16,
    ...     [False, True, False])[1]
    >>> ok = not available() or torch.allclose(dw_weight_grad(g, x, 5, 1, 2), ref, atol=1e-4)
    >>> ok
    True
"""

from __future__ import annotations

import ctypes
import time
from collections.abc import Sequence

import torch
from torch import Tensor

from archtools.errors import ArchtoolsError
from archtools.nn.fused.kernels._lib import _seconds, check, check_status, lib_or_raise, par, vec
from archtools.nn.fused.kernels.bn import _rows


def dw_weight_grad(
    g: Tensor, x: Tensor, k: int, s: int, p: int, channels: tuple[int, int] | None = None
) -> Tensor:
    """Weight gradient (C, 1, k, k) of a depthwise conv (stride ``s``, pad ``p``, no dilation).

    Args:
        g: gradient of the output, (N, C, Ho, Wo), float32 on CPU, any layout (channels-last
            is read in place, others are copied into it).
        x: the conv's input, (N, C, H, W), float32 on CPU, any layout.
        k: kernel size.
        s: stride.
        p: padding.
        channels: ``(lo, hi)``: the gradient of channels ``lo:hi`` only (read in place from
            channels-last ``g`` and ``x``), shape (hi - lo, 1, k, k).

    Returns:
        (C, 1, k, k) float32 (or the channel range's).

    Raises:
        ArchtoolsError: a wrong dtype, device or shape of ``g`` or ``x``, or bad ``k``, ``s``,
            ``p`` or ``channels``.
        RuntimeError: when the native kernel is not available.
    """
    fn = "dw_weight_grad"
    x = check(x, "x", fn, shape=(None, None, None, None), contiguous=False)
    n, width, h, w = (int(d) for d in x.shape)
    if k < 1 or s < 1 or p < 0:
        raise ArchtoolsError(f"{fn}: needs k >= 1, s >= 1, p >= 0, got k={k} s={s} p={p}")
    ho, wo = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
    g = check(g, "g", fn, shape=(n, width, ho, wo), contiguous=False)
    lo, hi = channels if channels is not None else (0, width)
    if not 0 <= lo < hi <= width:
        raise ArchtoolsError(f"{fn}: channels must be 0 <= lo < hi <= {width}, got {(lo, hi)}")
    lib = lib_or_raise()
    t0 = time.perf_counter()
    c = hi - lo
    xc = x.permute(0, 2, 3, 1).contiguous()  # a view's storage when x is channels-last
    gc = g.permute(0, 2, 3, 1).contiguous()
    acc = torch.zeros(k * k, c, dtype=torch.float32)
    xp, gp = xc.data_ptr() + 4 * lo, gc.data_ptr() + 4 * lo
    rc = lib.dw_wgrad(xp, gp, acc.data_ptr(), n, h, w, c, width, ho, wo, k, s, p,
                      par(n * ho * wo * c * k * k))  # fmt: skip
    check_status(rc, fn)
    out = acc.t().reshape(c, 1, k, k).contiguous()
    _seconds["dw"] += time.perf_counter() - t0
    return out


class _DWConv(ctypes.Structure):
    """One conv of :func:`dw_act` (the C ``dwconv_t`` of ``archtools_kernels.h``)."""

    _fields_ = [("w", ctypes.c_void_p), ("out", ctypes.c_void_p), ("s", ctypes.c_void_p),
                ("sq", ctypes.c_void_p), ("K", ctypes.c_long), ("S", ctypes.c_long),
                ("Ho", ctypes.c_long), ("Wo", ctypes.c_long)]  # fmt: skip


DWOut = tuple[Tensor, Tensor | None, Tensor | None]
"""A conv of :func:`dw_act`: output rows, batch mean and biased variance (or None)."""


def dw_act(
    rows: Tensor,
    shape: tuple[int, int, int],
    scale: Tensor | None,
    shift: Tensor | None,
    convs: Sequence[tuple[Tensor, int]],
    stats: bool = True,
) -> list[DWOut]:
    """Depthwise convs (pad K // 2) of ``silu(rows * scale + shift)``, which is never stored.

    Outputs larger than 4 MiB are written with streaming stores in the AVX-512 build (they
    leave the caches before anything reads them again, and a plain store first reads each
    line in); on the AVX-512 CPU measured that is most of the gain: on (8, 320, 64, 64), 3x3
    with the activation and statistics, 7.1 ms against 12.1 ms for activation, oneDNN conv
    and statistics (``reports/bench-supernet.md``). With ``scale`` None the convs are of
    ``rows`` itself (the input gradient of a depthwise conv at stride 1 is one, with the
    flipped kernel).

    Each sample's activation is computed once, row by row, into a ring of rows, and every
    conv reads it there; with ``stats`` each output's per-channel batch mean and biased
    variance are summed as it is written (float over a row, float64 over rows). Against the
    activation, a oneDNN conv and :func:`~archtools.nn.fused.kernels.bn_stats` one after the
    other, three passes over memory fewer.

    Args:
        rows: (N*H*W, C) float32 contiguous: a channels-last (N, C, H, W) tensor's pixels.
        shape: (N, H, W).
        scale: per-channel scale (C,) of the activation's affine map, or None (no activation).
        shift: per-channel shift (C,) (ignored without ``scale``).
        convs: ``(weight (C, 1, K, K), stride)`` per conv, K odd, at most 15, stride 1 or 2.
        stats: whether to return the outputs' statistics.

    Returns:
        Per conv: (output rows (N*Ho*Wo, C), batch mean (C,) or None, biased variance or None).

    Raises:
        RuntimeError: when the native kernels are not available.
        ArchtoolsError: (a ValueError) a wrong dtype, device, layout or shape of an argument,
            an even kernel or one wider than 15, a stride other than 1 or 2, or no conv.

    Example:
        >>> import torch.nn.functional as F
        >>> from archtools.nn.fused.kernels import available
        >>> z = torch.randn(2 * 5 * 5, 20)
        >>> sc, sh, wt = torch.rand(20), torch.randn(20), torch.randn(20, 1, 3, 3)
        >>> a = F.silu(z * sc + sh).view(2, 5, 5, 20).permute(0, 3, 1, 2)
        >>> ref = F.conv2d(a, wt, None, 2, 1, 1, 20).permute(0, 2, 3, 1).reshape(-1, 20)
        >>> if available():
        ...     [(out, mean, var)] = dw_act(z, (2, 5, 5), sc, sh, [(wt, 2)])
        ... else:
        ...     out, mean = ref, ref.mean(0)
        >>> bool(torch.allclose(out, ref, atol=1e-5))
        True
        >>> bool(torch.allclose(mean, ref.mean(0), atol=1e-5))
        True
    """
    fn = "dw_act"
    rows, r, c = _rows(rows, "rows", fn)
    n, h, w = (int(d) for d in shape)
    if n * h * w != r:
        raise ArchtoolsError(f"{fn}: shape {tuple(shape)} does not match {r} rows")
    bad = [int(wt.shape[-1]) for wt, _ in convs if int(wt.shape[-1]) % 2 == 0 or wt.shape[-1] > 15]
    if bad or not convs:
        raise ArchtoolsError(f"{fn}: kernels must be odd and at most 15, got {bad or 'none'}")
    if any(stride not in (1, 2) for _, stride in convs):  # the rows' slack is sized for these
        raise ArchtoolsError(f"{fn}: strides must be 1 or 2, got {[st for _, st in convs]}")
    for i, (wt, _) in enumerate(convs):
        kk = int(wt.shape[-1])
        check(wt, f"convs[{i}] weight", fn, shape=(c, 1, kk, kk), contiguous=False)
    sc = vec(scale, "scale", fn, c) if scale is not None else None
    sh = vec(shift, "shift", fn, c) if shift is not None and sc is not None else None
    if sc is not None and sh is None:
        raise ArchtoolsError(f"{fn}: a scale needs a shift")
    lib = lib_or_raise()
    t0 = time.perf_counter()
    cp = (c + 15) // 16 * 16
    structs = (_DWConv * len(convs))()
    keep: list[Tensor] = []
    outs: list[tuple[Tensor, Tensor | None, Tensor | None]] = []
    for k, (wt, stride) in enumerate(convs):
        kk = int(wt.shape[-1])
        taps = rows.new_zeros(kk * kk, cp)
        taps[:, :c] = wt.detach().reshape(c, kk * kk).t()
        ho, wo = (h - 1) // stride + 1, (w - 1) // stride + 1
        out = rows.new_empty(n * ho * wo, c)
        s = torch.zeros(n, cp, dtype=torch.float64) if stats else None
        sq = torch.zeros(n, cp, dtype=torch.float64) if stats else None
        structs[k] = _DWConv(
            taps.data_ptr(), out.data_ptr(), s.data_ptr() if s is not None else None,
            sq.data_ptr() if sq is not None else None, kk, stride, ho, wo,
        )  # fmt: skip
        keep.append(taps)
        outs.append((out, s, sq))
    q = max(int(wt.shape[-1]) // 2 for wt, _ in convs)
    rc = lib.dw_act(rows.data_ptr(), sc.data_ptr() if sc is not None else None,
                    sh.data_ptr() if sh is not None else None, ctypes.addressof(structs),
                    len(convs), n, h, w, c, q, par(rows.numel() * 9))  # fmt: skip
    check_status(rc, fn)
    result: list[DWOut] = []
    for out, s, sq in outs:
        if s is None or sq is None:
            result.append((out, None, None))
            continue
        count = out.shape[0]
        mean = s.sum(0)[:c] / count
        var = (sq.sum(0)[:c] / count - mean * mean).clamp_(min=0.0)
        result.append((out, mean.float(), var.float()))
    _seconds["conv"] += time.perf_counter() - t0
    return result
