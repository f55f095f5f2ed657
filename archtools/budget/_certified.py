"""Certified convolutions of non-negative histograms, read as sums over windows of bins.

Both products below return, for a window of bins ``[lo, hi]``, a guaranteed (lower, upper)
bracket on the exact sum of the product histogram. The histograms are exact integer counts
(e.g. floor-binned subset sums, :mod:`archtools.budget.sums`); leading empty bins are
trimmed first (:func:`trim_leading`), which makes single-choice layers free.

* :func:`direct_chain`: ``np.convolve`` on float64. All terms are non-negative, so every entry
  carries a *relative* error of at most ``gamma_m = m u / (1 - m u)`` per step (``m`` terms,
  ``u = 2**-53``), whatever the summation order: accurate in the far tails, cost ``O(K**2)``.
* :func:`tilted_fft_chain`: exponential tilting plus one FFT product. Each histogram is
  multiplied by ``exp(-theta k)`` and normalised to a probability vector ``a_l`` (the tilt
  commutes with convolution, ``tilt(x * y) = tilt(x) * tilt(y)``), the 16 spectra are
  multiplied and transformed back once. Tilting at the saddle point of the budget puts the
  mass of the tilted product where the count is read, so the FFT's absolute error becomes a
  small relative one there. The error of every entry is bounded by the textbook radix-2 FFT
  bound (Higham, *Accuracy and Stability of Numerical Algorithms*, 2nd ed., Thm 24.2, with
  twiddles accurate to ``u``; ``eps_F = m eta / (1 - m eta)``, ``eta = u + gamma_4 (sqrt 2 + u)``)
  carried through the product: ``|z_hat - z|_inf <= eps_F sum_l |a_l|_2 + (eps_F + 16 sqrt5 u)``
  (complex products err by at most ``sqrt5 u``, Brent-Percival-Zimmermann 2007), multiplied by
  a safety factor of 100 because numpy's pocketfft is mixed radix and real-input. The cyclic
  transform of length ``N`` aliases the mass at indices ``>= N`` onto the start; that mass is
  non-negative, and as counted in a window it is at most the smaller of ``P(S >= N)`` under the
  tilted product (Chernoff: ``exp(-lambda N) prod_l E[exp(lambda b_l)]``) and, for a positive
  tilt, the exact ``exp(-theta (hi + N)) E[exp(theta S)] / (1 - exp(-theta N))``
  (:meth:`TiltedProduct.alias_bound`), which lets ``N`` stay close to the number of bins read.
  The tests check both products against exact integer convolutions.

Example:
    >>> h = [np.array([0.0, 1.0, 1.0]), np.array([3.0, 0.0, 1.0])]
    >>> lo, hi = tilted_fft_chain(h, 0.2, cap=4).window(0, 4)
    >>> lo <= 8 <= hi, direct_chain(h, cap=4).window(0, 4)[0] <= 8
    (True, True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

U = 2.0**-53
"""Unit roundoff of float64."""
FFT_SAFETY = 100.0
"""Factor applied to the textbook radix-2 FFT error bound (numpy's FFT is mixed radix)."""
REL_SLACK = 1e-9
"""Relative slack for all entrywise roundings that the bounds do not track one by one
(exp, normalisation, window sums, log/exp of the scale); the true figure is below 1e-12."""


def fdot(a: np.ndarray, b: np.ndarray) -> float:
    """Dot product without BLAS (OpenBLAS threads stall on a shared, loaded machine)."""
    return float(np.einsum("i,i->", a, b))


def _gamma(m: int) -> float:
    return m * U / (1 - m * U)


@dataclass(frozen=True)
class DirectProduct:
    """The product histogram from :func:`direct_chain`, with a relative error bound.

    ``values[j]`` is bin ``offset + j`` (leading empty bins are not stored).
    """

    values: np.ndarray
    rel_err: float
    offset: int = 0

    def window(self, lo: int, hi: int) -> tuple[float, float]:
        """Bracket on ``sum(H[lo..hi])`` (clipped to the computed range)."""
        lo, hi = max(lo - self.offset, 0), min(hi - self.offset, len(self.values) - 1)
        if hi < lo:
            return 0.0, 0.0
        s = float(self.values[lo : hi + 1].sum())
        r = self.rel_err + _gamma(hi - lo + 1) + REL_SLACK
        return s * (1 - r), s * (1 + r)


def direct_chain(hists: list[np.ndarray], cap: int) -> DirectProduct:
    """Convolve non-negative histograms with ``np.convolve``, truncating at bin ``cap``.

    Example:
        >>> p = direct_chain([np.array([1.0, 1.0]), np.array([0.0, 2.0, 1.0])], cap=10)
        >>> p.offset, p.values.tolist(), p.window(0, 10)[0] <= 6 <= p.window(0, 10)[1]
        (1, [2.0, 3.0, 1.0], True)
    """
    trimmed, offset = trim_leading(hists, cap)
    if not trimmed:
        return DirectProduct(np.zeros(0), 0.0, offset)
    cap -= offset
    order = sorted(trimmed, key=len)
    acc = order[0]
    rel = 0.0
    for h in order[1:]:
        terms = min(len(acc), len(h))
        acc = np.convolve(acc, h)[: cap + 1]
        rel = (1 + rel) * (1 + _gamma(terms + 1)) - 1
    return DirectProduct(acc, rel, offset)


def trim_leading(hists: list[np.ndarray], cap: int) -> tuple[list[np.ndarray], int]:
    """Drop each histogram's leading empty bins; keep what can reach bin ``cap``.

    Returns:
        ``(trimmed, offset)``: the product of the trimmed histograms, shifted by ``offset`` (the
        sum of the dropped lengths), is the product of the originals; ``trimmed`` is empty when
        even the first non-empty bins add up beyond ``cap``.

    Example:
        >>> t, off = trim_leading([np.array([0.0, 0.0, 1.0, 2.0]), np.array([0.0, 5.0])], 10)
        >>> [a.tolist() for a in t], off
        ([[1.0, 2.0], [5.0]], 3)
    """
    if not all(h.any() for h in hists):
        return [], cap + 1  # an empty factor: the product is empty
    firsts = [int(np.argmax(h > 0)) for h in hists]
    offset = sum(firsts)
    if offset > cap:
        return [], offset
    return [h[f : f + cap - offset + 1] for h, f in zip(hists, firsts, strict=True)], offset


def fast_length(n: int) -> int:
    """Smallest ``2**a 3**b 5**c >= n`` (sizes numpy's FFT handles fastest).

    Example:
        >>> fast_length(1000001), fast_length(7)
        (1012500, 8)
    """
    best = 1 << max(0, (n - 1).bit_length())
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            m = p35
            while m < n:
                m *= 2
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best


def fft_error_bound(n: int) -> float:
    """Textbook relative error bound ``eps_F`` of a radix-2 FFT of length ``n`` (Higham 24.2).

    Example:
        >>> 1e-15 < fft_error_bound(2**20) < 1e-13
        True
    """
    m = max(1, math.ceil(math.log2(n)))
    eta = U + _gamma(4) * (math.sqrt(2) + U)
    return m * eta / (1 - m * eta)


@dataclass(frozen=True)
class TiltedProduct:
    """The tilted product from :func:`tilted_fft_chain`.

    With ``P`` the exact tilted product, ``H[k] = exp(log_scale + theta k) P[k]``. The computed
    cyclic ``values`` satisfy ``P[k] - abs_err <= values[k] - alias[k] <= P[k] + abs_err`` with
    ``alias[k] = sum_{m >= 1} P[k + m n] >= 0``; the alias is bounded per window
    (:meth:`alias_bound`).

    Attributes:
        values: computed tilted product, bins ``0..cap``.
        theta: tilt per bin.
        log_scale: see above.
        abs_err: entrywise error bound of ``values``.
        n: length of the cyclic transform.
        log_total: log of the total count of the (truncated) inputs, ``prod_l sum_k h_l[k]``.
        tail_mass: Chernoff bound on ``P(S >= n)`` under the tilted product (1 if unused).
    """

    values: np.ndarray
    theta: float
    log_scale: float
    abs_err: float
    n: int
    log_total: float
    tail_mass: float
    offset: int = 0

    def alias_bound(self, hi: int) -> float:
        """Bound on ``sum_{k <= hi} alias[k] exp(theta (k - hi))`` (alias weighted as counted).

        Two bounds, the smaller is used: the weights are <= 1, so ``P(S >= n)``; and, for
        ``theta > 0``, mass from ``S = k + m n`` is weighted ``exp(theta (S - m n - hi)) <=
        exp(-theta hi) exp(theta (S - m n))``, whose sum over ``m`` is
        ``exp(-theta hi) E[exp(theta S)] exp(-theta n) / (1 - exp(-theta n))`` with
        ``E[exp(theta S)] = exp(log_total - log_scale)`` exactly.
        """
        if self.tail_mass == 0.0:  # the transform was long enough: no aliasing
            return 0.0
        best = self.tail_mass
        if self.theta > 0:
            tn = self.theta * self.n
            log_a = (
                self.log_total - self.log_scale - self.theta * hi - tn - math.log(-math.expm1(-tn))
            )
            best = min(best, math.exp(min(log_a, 0.0)))
        return best * 2  # slack for the float evaluation of the bound

    @cached_property
    def _weighted(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """(ref, weights, weighted upper values, weighted lower values) over all bins."""
        ref = len(self.values) - 1 if self.theta >= 0 else 0  # weights <= 1 everywhere
        wts = np.exp(self.theta * (np.arange(len(self.values), dtype=np.float64) - ref))
        up = np.maximum(self.values, 0.0) * wts
        low = np.maximum(self.values - self.abs_err, 0.0) * wts
        return ref, wts, up, low

    def window(self, lo: int, hi: int) -> tuple[float, float]:
        """Bracket on ``sum(H[lo..hi])``."""
        lo, hi = max(lo - self.offset, 0), min(hi - self.offset, len(self.values) - 1)
        if hi < lo:
            return 0.0, 0.0
        ref, wts, up, low = self._weighted
        shift = self.theta * (ref - hi) if self.theta >= 0 else 0.0  # window-relative weights
        if shift > 600:  # the shared weights would underflow on this window: its own weights
            ref = hi
            wts = np.exp(self.theta * (np.arange(lo, hi + 1, dtype=np.float64) - hi))
            v = self.values[lo : hi + 1]
            up, low = np.maximum(v, 0.0) * wts, np.maximum(v - self.abs_err, 0.0) * wts
            lo, hi, shift = 0, hi - lo, 0.0
        # weights that underflow to 0 are < 1e-300 each: add them back to the upper bound
        upper = (
            float(up[lo : hi + 1].sum())
            + self.abs_err * float(wts[lo : hi + 1].sum())
            + (hi - lo + 1) * 1e-300
        )
        lower = float(low[lo : hi + 1].sum()) - self.alias_bound(hi) * math.exp(-shift)
        scale = self.log_scale + self.theta * ref
        hi_v = math.exp(scale + math.log(upper)) * (1 + REL_SLACK)
        lo_v = math.exp(scale + math.log(lower)) * (1 - REL_SLACK) if lower > 0 else 0.0
        return lo_v, hi_v


def _log_tail_bound(arrays: list[np.ndarray], lam: float, n: int) -> float:
    """log of the Chernoff bound ``exp(-lam n) prod_l E[exp(lam b_l)]`` on ``P(S >= n)``."""
    kmax = max(len(a) for a in arrays)
    v = np.exp(lam * (np.arange(kmax, dtype=np.float64) - (kmax - 1)))
    total = -lam * n
    for a in arrays:
        # terms that underflow add at most 1e-300 each: keep the bound an upper bound
        total += lam * (kmax - 1) + math.log(max(fdot(a, v[: len(a)]), 0.0) + len(a) * 1e-300)
    return total


def tilted_fft_chain(
    hists: list[np.ndarray], theta: float, cap: int, rel_target: float = 1e-9
) -> TiltedProduct:
    """Convolve histograms by one FFT product after tilting by ``exp(-theta k)``.

    Args:
        hists: non-negative histograms (exact counts).
        theta: tilt per bin (the saddle point of the budget is a good choice; any value is
            correct, only the accuracy depends on it).
        cap: only bins ``0..cap`` of the product are wanted.
        rel_target: the transform length is chosen so that the alias bound is about this
            fraction of a window sum at ``cap`` (only speed and accuracy depend on it).

    Returns:
        The :class:`TiltedProduct` with its error bounds.

    Example:
        >>> p = tilted_fft_chain([np.array([1.0, 1.0]), np.array([0.0, 2.0, 1.0])], 0.3, 10)
        >>> lo, hi = p.window(1, 2); lo <= 5 <= hi and hi - lo < 1e-6
        True
    """
    trimmed, offset = trim_leading(hists, cap)
    if not trimmed:
        return TiltedProduct(np.zeros(0), theta, 0.0, 0.0, 1, 0.0, 0.0, offset)
    cap -= offset
    arrays, log_scale, log_total, mean, var = [], 0.0, 0.0, 0.0, 0.0
    kk = np.arange(max(len(h) for h in trimmed), dtype=np.float64)
    kk2 = kk * kk
    for h in trimmed:
        pos = h > 0
        first, last = int(np.argmax(pos)), len(h) - 1 - int(np.argmax(pos[::-1]))
        ref = first if theta >= 0 else last
        a = np.zeros(len(h))
        # only on the support, so that exp never overflows (its argument is <= 0 there)
        a[first : last + 1] = h[first : last + 1] * np.exp(-theta * (kk[first : last + 1] - ref))
        z = float(a.sum())
        a /= z
        log_scale += math.log(z) - theta * ref
        log_total += math.log(float(h.sum()))
        m1 = fdot(a, kk[: len(a)])
        mean += m1
        var += max(fdot(a, kk2[: len(a)]) - m1 * m1, 0.0)
        arrays.append(a)
    linear = sum(len(a) - 1 for a in arrays) + 1
    sigma = max(math.sqrt(var), 1.0)
    z_tail = math.sqrt(2 * math.log(1 / rel_target)) + 1
    n_margin = int(mean + z_tail * sigma) + 64  # P(S >= n) ~ a Gaussian tail at z_tail sigma
    need = n_margin
    if theta > 0:
        # smallest n with the theta alias bound below rel_target of a rough window sum at cap
        z_cap = (cap - mean) / sigma
        log_win = -0.5 * z_cap * z_cap - math.log(sigma * 2.5066) + math.log(min(1 / theta, sigma))
        log_ratio = log_total - log_scale - theta * cap - log_win - math.log(rel_target)
        need = min(need, max(cap + 1, math.ceil(log_ratio / theta) + 1))
    n = fast_length(min(linear, max(cap + 1, need)))
    tail = 0.0 if n >= linear else 1.0
    if tail and (theta <= 0 or n >= n_margin):
        lam0 = max((n - mean) / (sigma * sigma), 1e-12)
        tail = math.exp(min(0.0, _log_tail_bound(arrays, lam0, n)))
    spec = np.fft.rfft(arrays[0], n)
    for a in arrays[1:]:
        spec *= np.fft.rfft(a, n)
    values = np.fft.irfft(spec, n)[: cap + 1]
    eps_f = fft_error_bound(n)
    norms2 = sum(math.sqrt(fdot(a, a)) for a in arrays)
    abs_err = (
        FFT_SAFETY
        * (1 + 1e-6)
        * (eps_f * norms2 + (eps_f + len(arrays) * math.sqrt(5) * U) * (1 + 1e-6))
    )
    return TiltedProduct(values, theta, log_scale, abs_err, n, log_total, tail, offset)
