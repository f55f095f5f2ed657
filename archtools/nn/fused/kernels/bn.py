"""Batch norm + SiLU over rows: statistics, activation, pooled mean and the two-pass backward.

The rows are a channels-last tensor's pixels, (R, C) float32 C-contiguous on the CPU; each
function checks its arguments (:func:`~archtools.nn.fused.kernels._lib.check`) and raises
:class:`~archtools.errors.ArchtoolsError` naming the one that is wrong. The exponential of
the SiLU is a Cephes-style polynomial (~1e-7 relative).
"""

from __future__ import annotations

import time

import torch
from torch import Tensor

from archtools.errors import ArchtoolsError
from archtools.nn.fused.kernels._lib import _seconds, check, check_status, lib_or_raise, par, vec


def _rows(rows: object, name: str, fn: str) -> tuple[Tensor, int, int]:
    t = check(rows, name, fn, shape=(None, None))
    r, c = t.shape
    if r < 1 or c < 1:
        raise ArchtoolsError(f"{fn}: {name} is empty (shape {tuple(t.shape)})")
    return t, int(r), int(c)


def bn_stats(rows: Tensor) -> tuple[Tensor, Tensor]:
    """Per-column mean and biased variance of a contiguous float32 (R, C) matrix.

    One pass: sums of ``x - x[0]`` and its square (the first row as a shift, so
    ``E[x^2] - E[x]^2`` does not cancel), in float over blocks of 32 rows, then in float64.

    Example:
        >>> x = torch.randn(1000, 3) + 100.0
        >>> from archtools.nn.fused.kernels import available
        >>> m, v = bn_stats(x) if available() else (x.mean(0), x.var(0, unbiased=False))
        >>> bool(torch.allclose(v, x.var(0, unbiased=False), rtol=1e-4))
        True
    """
    rows, r, c = _rows(rows, "rows", "bn_stats")
    lib = lib_or_raise()
    t0 = time.perf_counter()
    s = torch.zeros(c, dtype=torch.float64)
    sq = torch.zeros(c, dtype=torch.float64)
    check_status(lib.bn_stats(rows.data_ptr(), s.data_ptr(), sq.data_ptr(), r, c, par(r * c)),
                 "bn_stats")  # fmt: skip
    d = s / r
    mean = rows[0].double() + d
    var = (sq / r - d * d).clamp_(min=0.0)
    _seconds["bn"] += time.perf_counter() - t0
    return mean.float(), var.float()


def silu_affine(rows: Tensor, scale: Tensor, shift: Tensor) -> Tensor:
    """``silu(rows * scale + shift)`` (per column), one pass; float32 (R, C) contiguous."""
    rows, r, c = _rows(rows, "rows", "silu_affine")
    sc, sh = vec(scale, "scale", "silu_affine", c), vec(shift, "shift", "silu_affine", c)
    lib = lib_or_raise()
    t0 = time.perf_counter()
    out = torch.empty_like(rows)
    rc = lib.silu_affine(rows.data_ptr(), out.data_ptr(), sc.data_ptr(), sh.data_ptr(), r, c,
                         par(r * c))  # fmt: skip
    check_status(rc, "silu_affine")
    _seconds["bn"] += time.perf_counter() - t0
    return out


def samples_of(r: int, n: int, fn: str) -> int:
    """Rows per sample of ``r`` rows holding ``n`` samples (an error where they do not divide)."""
    if n < 1 or r % n:
        raise ArchtoolsError(f"{fn}: {r} rows do not hold n={n} samples of equal size")
    return r // n


def silu_pool(rows: Tensor, scale: Tensor, shift: Tensor, n: int) -> Tensor:
    """Per-sample column means (n, C) of ``silu(rows * scale + shift)``, without writing it.

    ``rows`` (R, C) float32 contiguous holds ``n`` samples of ``R / n`` consecutive rows
    (channels-last pixels). Sums in float over blocks of 64 rows, then in float64.

    Example:
        >>> from archtools.nn.fused.kernels import available
        >>> z = torch.randn(12, 5)
        >>> sc, sh = torch.rand(5), torch.randn(5)
        >>> ref = torch.nn.functional.silu(z * sc + sh).view(3, 4, 5).mean(1)
        >>> ok = not available() or torch.allclose(silu_pool(z, sc, sh, 3), ref, atol=1e-6)
        >>> ok
        True
    """
    rows, r, c = _rows(rows, "rows", "silu_pool")
    hw = samples_of(r, n, "silu_pool")
    sc, sh = vec(scale, "scale", "silu_pool", c), vec(shift, "shift", "silu_pool", c)
    lib = lib_or_raise()
    t0 = time.perf_counter()
    pool = torch.zeros(n, c, dtype=torch.float64)
    check_status(lib.silu_pool(rows.data_ptr(), sc.data_ptr(), sh.data_ptr(), pool.data_ptr(),
                               r, c, n, hw, par(r * c)), "silu_pool")  # fmt: skip
    _seconds["bn"] += time.perf_counter() - t0
    return (pool / hw).float()


def check_ends(ends: object, fn: str, width: int) -> Tensor:
    """Cumulative segment ends (int64, increasing, the last ``width``), contiguous."""
    e = check(ends, "ends", fn, shape=(None,), dtype=torch.int64, contiguous=False).contiguous()
    if e.numel() < 1 or int(e[-1]) != width or bool((e[1:] <= e[:-1]).any()) or int(e[0]) < 1:
        raise ArchtoolsError(
            f"{fn}: ends must increase from >= 1 to the column count {width}, got {e.tolist()}"
        )
    return e


def check_projection(
    mult: object, weight: object, ends: object, r: int, c: int, fn: str, prefix: str = ""
) -> tuple[Tensor, Tensor, Tensor, int, int]:
    """A segmented projection's per-sample factor (n, C), weights (q, C) and column ends,
    checked and contiguous, with the sample count ``n`` and rows per sample of ``r`` rows.

    ``prefix`` starts the argument names in the errors (``"proj "``: the fused backward's
    ``proj`` tuple).
    """
    m = check(mult, f"{prefix}mult", fn, shape=(None, c), contiguous=False).contiguous()
    n = int(m.shape[0])
    hw = samples_of(r, n, fn)
    w = check(weight, f"{prefix}weight", fn, shape=(None, c), contiguous=False).contiguous()
    return m, w, check_ends(ends, fn, c), n, hw


def bn_silu_backward(
    ga: Tensor | None,
    rows: Tensor,
    gamma: Tensor,
    beta: Tensor,
    mean: Tensor,
    invstd: Tensor,
    proj: tuple[Tensor, Tensor, Tensor, Tensor, Tensor] | None = None,
    ga2: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Gradients (input, gamma, beta) of ``silu(BN(rows))`` with batch statistics, two passes.

    Args:
        ga: gradient of the activation, (R, C) float32 contiguous (None with ``proj``).
        rows: the BN input, (R, C) float32 contiguous.
        gamma: BN weight.
        beta: BN bias.
        mean: batch mean.
        invstd: batch ``1 / sqrt(var + eps)``.
        proj: ``(gz2, weight, ends, mult, gpool)``: the activation feeds
            :func:`~archtools.nn.fused.kernels.proj_forward` (times ``mult``) and a mean pool
            whose gradient, divided by the pixels per sample, is ``gpool`` (n, C); the
            activation's gradient ``mult * (gz2 projected back) + gpool`` is computed on the
            fly, never stored.
        ga2: a second gradient of the activation (same shape as ``ga``; not with
            ``proj``), added to ``ga`` in the first pass (no separate sum is stored). The
            input gradient is then written into ``ga2``'s memory, which the caller gives
            up (the activation feeds two convolutions: their input gradients are ``ga``
            and ``ga2``).

    Example:
        >>> from archtools.nn.fused.kernels import available
        >>> z = torch.randn(6, 4, dtype=torch.float64, requires_grad=True)
        >>> g, b = torch.rand(4) + 0.5, torch.randn(4)
        >>> ga, ga2 = torch.randn(6, 4), torch.randn(6, 4)
        >>> bn = torch.nn.functional.batch_norm
        >>> y = torch.nn.functional.silu(bn(z, None, None, g.double(), b.double(), True))
        >>> ref = torch.autograd.grad(y, z, (ga + ga2).double())[0].float()
        >>> zf = z.detach().float()
        >>> m, v = zf.mean(0), zf.var(0, unbiased=False)
        >>> inv = torch.rsqrt(v + 1e-5)
        >>> got = bn_silu_backward(ga, zf, g, b, m, inv, ga2=ga2.clone())[0] if available() else ref
        >>> bool(torch.allclose(got, ref, atol=1e-4))
        True
    """
    fn = "bn_silu_backward"
    rows, r, c = _rows(rows, "rows", fn)
    gamma, beta = vec(gamma, "gamma", fn, c), vec(beta, "beta", fn, c)
    mean, invstd = vec(mean, "mean", fn, c), vec(invstd, "invstd", fn, c)
    if proj is not None and ga2 is not None:
        raise ArchtoolsError(f"{fn}: ga2 is for a read gradient, not with proj")
    if proj is None and ga is None:
        raise ArchtoolsError(f"{fn}: give ga (or proj)")
    second = None if ga2 is None else check(ga2, "ga2", fn, shape=(r, c))
    pa: tuple[Tensor, Tensor, Tensor, Tensor, Tensor, int, int, int] | None = None
    if proj is None:
        ga = check(ga, "ga", fn, shape=(r, c))
    else:
        gz2_, weight_, ends_, mult_, gpool_ = proj
        mult, weight, ends, n, hw = check_projection(mult_, weight_, ends_, r, c, fn, "proj ")
        nseg, q = int(ends.shape[0]), int(weight.shape[0])
        gz2 = check(gz2_, "proj gz2", fn, shape=(r, nseg * q))
        gpool = check(gpool_, "proj gpool", fn, shape=(n, c), contiguous=False).contiguous()
        pa = (gz2, weight, ends, mult, gpool, nseg, q, hw)
    lib = lib_or_raise()
    t0 = time.perf_counter()
    scale = (gamma * invstd).contiguous()
    shift = (beta - mean * scale).contiguous()
    stats = [scale, shift, mean, gamma, invstd]
    s1 = torch.zeros(c, dtype=torch.float64)
    s2 = torch.zeros(c, dtype=torch.float64)
    gz = torch.empty_like(rows) if second is None else second
    tail = [gz.data_ptr(), s1.data_ptr(), s2.data_ptr(), r, c]
    if pa is None:
        assert ga is not None
        rc = lib.bnsilu_backward(ga.data_ptr(), None if second is None else second.data_ptr(),
                                 rows.data_ptr(), *[t.data_ptr() for t in stats], *tail,
                                 par(r * c))  # fmt: skip
    else:
        gz2, weight, ends, mult, gpool, nseg, q, hw = pa
        rc = lib.bnsilu_proj_backward(
            gz2.data_ptr(), weight.data_ptr(), ends.data_ptr(), mult.data_ptr(),
            gpool.data_ptr(), rows.data_ptr(), *[t.data_ptr() for t in stats], *tail, nseg, q,
            hw, par(r * c * q),
        )  # fmt: skip
    check_status(rc, fn)
    _seconds["bn"] += time.perf_counter() - t0
    return gz, (s2 * invstd.double()).to(gamma.dtype), s1.to(beta.dtype)
