"""Narrow Ghost projections fused with Squeeze-Excite and BN + SiLU (forward and backward).

A chunk half's rows ``z`` (R, C) float32 C-contiguous hold ``n`` samples of ``R / n``
channels-last pixels; their activation ``a = silu(z * scale + shift)`` is made row by row
in the kernel and never stored. Column segment ``i`` (``ends``: cumulative segment ends,
int64) is candidate ``i``; its ``q`` outputs are columns ``i q .. i q + q``.
"""

from __future__ import annotations

import time

import torch
from torch import Tensor

from archtools.errors import ArchtoolsError
from archtools.nn.fused.kernels._lib import _seconds, check, check_status, lib_or_raise, par, vec
from archtools.nn.fused.kernels.bn import _rows, check_ends, check_projection, samples_of


def proj_forward(
    rows: Tensor,
    scale: Tensor,
    shift: Tensor,
    mult: Tensor,
    weight: Tensor,
    ends: Tensor,
    out: Tensor | None = None,
) -> Tensor:
    """A narrow segmented projection of ``silu(rows * scale + shift) * mult`` (one pass).

    ``out[r, i q + o] = sum_{c in i} a[r, c] mult[n, c] weight[o, c]`` (``n``: the sample of
    row ``r``).

    Args:
        rows: (R, C) float32 contiguous, ``n`` samples of ``R / n`` rows.
        scale: (C,) per-column scale of the BN.
        shift: (C,) per-column shift.
        mult: (n, C) per-sample factor (Squeeze-Excite).
        weight: (q, C): column ``c`` holds the weights of ``c``'s candidate.
        ends: (segments,) int64 cumulative column ends.
        out: (R, segments q) float32 contiguous to add to (default: a new tensor).

    Returns:
        (R, segments q).
    """
    fn = "proj_forward"
    rows, r, c = _rows(rows, "rows", fn)
    sc, sh = vec(scale, "scale", fn, c), vec(shift, "shift", fn, c)
    m, w, e, _, hw = check_projection(mult, weight, ends, r, c, fn)
    q, nseg = int(w.shape[0]), int(e.shape[0])
    add = out is not None
    res = check(out, "out", fn, shape=(r, nseg * q)) if out is not None else None
    lib = lib_or_raise()
    t0 = time.perf_counter()
    if res is None:
        res = torch.empty(r, nseg * q, dtype=rows.dtype)
    args = [sc, sh, m, w, e]
    rc = lib.proj_forward(rows.data_ptr(), *[t.data_ptr() for t in args], res.data_ptr(), r, c,
                          nseg, q, hw, int(add), par(r * c * q))  # fmt: skip
    check_status(rc, fn)
    _seconds["bn"] += time.perf_counter() - t0
    return res


def proj_backward(
    rows: Tensor, scale: Tensor, shift: Tensor, gz2: Tensor, ends: Tensor, n: int
) -> Tensor:
    """Per-sample products (n, q, C) of :func:`proj_forward`'s output gradient and activation.

    ``out[n, o, c] = sum over the rows r of sample n of gz2[r, i q + o] * a[r, c]`` for ``c``
    in segment ``i``, ``a = silu(rows * scale + shift)``; from it the projection's weight
    gradient and the Squeeze-Excite factor's gradient are small contractions. ``gz2``:
    (R, segments q) float32 contiguous.
    """
    fn = "proj_backward"
    rows, r, c = _rows(rows, "rows", fn)
    sc, sh = vec(scale, "scale", fn, c), vec(shift, "shift", fn, c)
    hw = samples_of(r, n, fn)
    e = check_ends(ends, fn, c)
    nseg = int(e.shape[0])
    g = check(gz2, "gz2", fn, shape=(r, None))
    if g.shape[1] % nseg or g.shape[1] == 0:
        raise ArchtoolsError(f"{fn}: gz2 has {g.shape[1]} columns, not q for each of {nseg} ends")
    q = int(g.shape[1]) // nseg
    lib = lib_or_raise()
    t0 = time.perf_counter()
    tt = torch.zeros(n, q, c, dtype=rows.dtype)
    rc = lib.proj_backward(rows.data_ptr(), sc.data_ptr(), sh.data_ptr(), g.data_ptr(),
                           e.data_ptr(), tt.data_ptr(), r, c, n, nseg, q, hw,
                           par(r * c * q))  # fmt: skip
    check_status(rc, fn)
    _seconds["bn"] += time.perf_counter() - t0
    return tt
