"""Exact per-layer subset sums of FLOPs, their moments, histograms and saddle-point tilt.

Output channels are fixed per layer, so a layer's FLOPs depend only on its own choice and the
FLOPs of a subset of candidates are the sum of theirs (SPEC section 5). The total FLOPs of an
architecture is ``fixed + fusion + sum_l s_l`` with independent per-layer terms ``s_l``; the
distribution over the space is the convolution of the per-layer distributions.

:class:`SpaceSums` holds, per layer, the exact integer FLOPs of every subset of the allowed
candidates (built by doubling: ``2**n`` int64 entries, index = compressed mask, entry 0 is the
empty subset and is never counted), in units of ``unit`` = the gcd of all candidate FLOPs.

Example:
    >>> from archtools.space import SearchSpace
    >>> ss = space_sums(SearchSpace.restricted(allowed=["k3_e1_g3", "skip"]), 64, 64)
    >>> [len(s) for s in ss.layer_sums][:3], ss.radix(0)
    ([4, 4, 4], 3)
    >>> layers = sum(ss.layer_mean_flops(i) for i in range(16))
    >>> ss.mean_flops() == ss.fixed_flops + layers + ss.fusion_mean_flops()
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from functools import cached_property, lru_cache

import numpy as np

from archtools.budget._certified import fdot
from archtools.flops.conventions import DEFAULT_CONVENTION
from archtools.flops.tables import DEFAULT_KEYPOINTS, SpaceCosts, space_costs
from archtools.space.candidates import NUM_CANDIDATES
from archtools.space.macro import NUM_LAYERS
from archtools.space.searchspace import SearchSpace

PILOT_BINS = 4096
"""Bins of coarse passes (the pilot count, the saddle point)."""


def subset_sums(values: np.ndarray | list[int]) -> np.ndarray:
    """The sums of all ``2**n`` subsets of ``values``, by doubling.

    Entry ``c`` is the sum of the values whose bit is set in ``c`` (entry 0 is the empty sum).

    Example:
        >>> subset_sums([1, 10, 100]).tolist()
        [0, 1, 10, 11, 100, 101, 110, 111]
    """
    vals = np.asarray(values, dtype=np.int64)
    out = np.empty(1 << len(vals), dtype=np.int64)
    out[0] = 0
    for i, v in enumerate(vals):
        m = 1 << i
        np.add(out[:m], v, out=out[m : 2 * m])
    return out


def subset_masks(allowed: int) -> np.ndarray:
    """The layer mask of every compressed index of ``allowed`` (the inverse of compression).

    Example:
        >>> subset_masks(0b1010).tolist()
        [0, 2, 8, 10]
    """
    bits = [1 << j for j in range(NUM_CANDIDATES) if allowed >> j & 1]
    out = np.empty(1 << len(bits), dtype=np.int64)
    out[0] = 0
    for i, b in enumerate(bits):
        m = 1 << i
        np.bitwise_or(out[:m], b, out=out[m : 2 * m])
    return out


@dataclass(frozen=True, eq=False)
class SpaceSums:
    """Exact subset sums of every layer of a space at one resolution.

    Attributes:
        space: the (possibly restricted) space.
        costs: the cost table they come from.
        unit: gcd of all allowed candidate FLOPs (>= 1); layer sums are in these units.
        layer_sums: per layer, int64 array of ``2**n_l`` sums in units (index = compressed
            mask; entry 0, the empty subset, is not an architecture and is never counted).
        fusion_flops: FLOPs of the allowed fusions (int64, in ``space.fusions`` order).
        fixed_flops: stem + head FLOPs.
    """

    space: SearchSpace
    costs: SpaceCosts
    unit: int
    layer_sums: tuple[np.ndarray, ...]
    fusion_flops: np.ndarray
    fixed_flops: int

    def radix(self, layer: int) -> int:
        """Number of non-empty subsets of ``layer``."""
        return len(self.layer_sums[layer]) - 1

    def layer_values(self, layer: int) -> np.ndarray:
        """The allowed candidates' FLOPs of ``layer`` in units."""
        a = self.space.allowed[layer]
        row = self.costs.candidate_flops[layer]
        return np.array([int(row[j]) // self.unit for j in range(NUM_CANDIDATES) if a >> j & 1])

    def layer_range(self, layer: int) -> tuple[int, int]:
        """(min, max) sum of a non-empty subset of ``layer``, in units."""
        v = self.layer_values(layer)
        return int(v.min()), int(v.sum())

    def layers_range(self) -> tuple[int, int]:
        """(min, max) of the sum over the 16 layers, in units."""
        lo_hi = [self.layer_range(i) for i in range(NUM_LAYERS)]
        return sum(x for x, _ in lo_hi), sum(y for _, y in lo_hi)

    def total_range(self) -> tuple[int, int]:
        """(min, max) total FLOPs of an architecture of the space."""
        lo, hi = self.layers_range()
        f = self.fusion_flops
        return self.fixed_flops + lo * self.unit + int(
            f.min()
        ), self.fixed_flops + hi * self.unit + int(f.max())

    def layer_mean_flops(self, layer: int) -> Fraction:
        """Exact mean FLOPs of a uniformly random non-empty subset of ``layer``.

        Each candidate is in ``2**(n-1)`` of the ``2**n - 1`` non-empty subsets.
        """
        v = self.layer_values(layer)
        n = len(v)
        return Fraction(2 ** (n - 1) * int(v.sum()) * self.unit, 2**n - 1)

    def layer_var_flops(self, layer: int) -> Fraction:
        """Exact variance of the FLOPs of a uniformly random non-empty subset of ``layer``.

        ``sum_S (sum_{i in S} f_i)**2 = 2**(n-2) (sum f_i**2 + (sum f_i)**2)`` over all subsets.
        """
        v = [int(x) * self.unit for x in self.layer_values(layer)]
        n = len(v)
        second = Fraction(2**n, 4) * (sum(x * x for x in v) + sum(v) ** 2) / (2**n - 1)
        return second - self.layer_mean_flops(layer) ** 2

    def fusion_mean_flops(self) -> Fraction:
        """Exact mean FLOPs of a uniformly random allowed fusion."""
        return Fraction(int(self.fusion_flops.sum()), len(self.fusion_flops))

    def mean_flops(self) -> Fraction:
        """Exact mean total FLOPs of a uniformly random architecture of the space."""
        return (
            self.fixed_flops
            + sum((self.layer_mean_flops(i) for i in range(NUM_LAYERS)), Fraction(0))
            + self.fusion_mean_flops()
        )

    def var_flops(self) -> Fraction:
        """Exact variance of the total FLOPs of a uniformly random architecture."""
        f = [int(x) for x in self.fusion_flops]
        mf = self.fusion_mean_flops()
        vf = sum(((Fraction(x) - mf) ** 2 for x in f), Fraction(0)) / Fraction(len(f))
        return sum((self.layer_var_flops(i) for i in range(NUM_LAYERS)), Fraction(0)) + vf

    @cached_property
    def sorted_layers(self) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        """Per layer, ``(sums, index)`` of the non-empty subsets sorted by FLOPs (``index`` is
        the compressed mask). Computed once per space and resolution."""
        out = []
        for s in self.layer_sums:
            order = np.argsort(s[1:], kind="stable")
            out.append((s[1:][order], order + 1))
        return tuple(out)

    def histograms(
        self, width: int, cap: int | None = None, reflect: bool = False
    ) -> tuple[list[np.ndarray], int]:
        """Floor-binned histograms of every layer's non-empty subsets.

        Args:
            width: bin width in units (>= 1).
            cap: drop bins above ``cap`` (a subset in a higher bin cannot fit the budget).
            reflect: bin ``max_l - s`` instead of ``s`` (``max_l`` = all candidates of the
                layer), which turns an upper tail of the FLOPs into a lower one.

        Returns:
            ``(hists, slack)``: per layer, float64 exact counts of the subsets with
            ``floor(s / width) == k``; and ``slack`` = the sum over layers of the largest
            remainder ``s - width * floor(s / width)`` (so ``sum s`` lies in
            ``[width * sum k, width * sum k + slack]``).
        """
        hists, slack = [], 0
        for s in self.layer_sums:
            x = s[-1] - s[1:] if reflect else s[1:]  # s[-1]: every candidate selected
            q = x // width  # (floor division by a scalar is much faster than divmod)
            slack += int((x - q * width).max())  # over all subsets: still a valid bound
            h = np.bincount(q)
            hists.append((h if cap is None else h[: cap + 1]).astype(np.float64))
        return hists, slack


@lru_cache(maxsize=4)
def _space_sums(
    space: SearchSpace, height: int, width: int, keypoints: int, convention: str
) -> SpaceSums:
    return sums_of(space, space_costs(height, width, keypoints, convention))


_BY_TABLE: dict[tuple[SearchSpace, int], tuple[SpaceCosts, SpaceSums]] = {}


def sums_of(space: SearchSpace, costs: SpaceCosts) -> SpaceSums:
    """The exact subset sums of ``space`` over any cost table (FLOPs, or a latency table's ns).

    The last table given is kept (by identity), so repeated calls on one table are cheap.
    """
    hit = _BY_TABLE.get((space, id(costs)))
    if hit is not None and hit[0] is costs:
        return hit[1]
    ss = _sums_of(space, costs)
    _BY_TABLE.clear()
    _BY_TABLE[(space, id(costs))] = (costs, ss)
    return ss


def _sums_of(space: SearchSpace, costs: SpaceCosts) -> SpaceSums:
    flops = [
        int(costs.candidate_flops[i, j])
        for i in range(NUM_LAYERS)
        for j in range(NUM_CANDIDATES)
        if space.allowed[i] >> j & 1
    ]
    unit = math.gcd(*flops) or 1
    sums = []
    for i in range(NUM_LAYERS):
        row = costs.candidate_flops[i]
        vals = [int(row[j]) // unit for j in range(NUM_CANDIDATES) if space.allowed[i] >> j & 1]
        s = subset_sums(vals)
        s.setflags(write=False)
        sums.append(s)
    fus = np.array([int(costs.fusion_flops[f]) for f in space.fusions], dtype=np.int64)
    fus.setflags(write=False)
    return SpaceSums(space, costs, unit, tuple(sums), fus, costs.fixed_flops)


def space_sums(
    space: SearchSpace | None,
    height: int,
    width: int,
    keypoints: int = DEFAULT_KEYPOINTS,
    convention: str = DEFAULT_CONVENTION,
    costs: SpaceCosts | None = None,
) -> SpaceSums:
    """The exact subset sums of ``space`` (default: the full space) at ``height`` x ``width``.

    Cached (a few entries: the full space takes 16 x 2**19 int64 = 64 MiB); arrays read-only.
    ``costs`` (e.g. a latency table's :class:`~archtools.flops.latency_table.LatencyCosts`)
    replaces the FLOPs table of the resolution and convention.
    """
    from archtools.flops.conventions import get_convention

    sp = SearchSpace.full() if space is None else space
    if costs is not None:
        return sums_of(sp, costs)
    return _space_sums(sp, height, width, keypoints, get_convention(convention).name)


def ceil_div(a: int, b: int) -> int:
    """Exact integer ceiling of ``a / b`` (``b > 0``).

    Example:
        >>> ceil_div(7, 2), ceil_div(-7, 2)
        (4, -3)
    """
    return -(-a // b)


def saddle_theta(
    ss: SpaceSums, width: int, target_units: float, hists: list[np.ndarray] | None = None
) -> float:
    """Tilt per unit at which the tilted mean of the total (layers + fusion) is ``target``.

    The minimiser of ``log Z(theta) + theta target`` (a Chernoff bound on the count): the tilt
    at which counting is most accurate and sampling keeps the most proposals. Solved by
    bisection on coarse histograms at ``width``; any value is correct for counting and sampling
    alike, it only sets accuracy and speed.

    Example:
        >>> from archtools.space import SearchSpace
        >>> s = space_sums(SearchSpace.full(), 64, 64)
        >>> lo, hi = s.layers_range()
        >>> low, high = lo + 0.3 * (hi - lo), lo + 0.7 * (hi - lo)
        >>> saddle_theta(s, 1000, low) > 0 > saddle_theta(s, 1000, high)
        True
    """
    if hists is None:
        hists, _ = ss.histograms(width)
    centres = [width * (np.arange(len(h)) + 0.5) for h in hists]
    fus = ss.fusion_flops.astype(np.float64) / ss.unit

    def mean(t: float) -> float:
        theta = t / width
        m = 0.0
        for h, c in zip([*hists, np.ones(len(fus))], [*centres, fus], strict=True):
            nz = h > 0
            e = -theta * (c[nz] - (c[nz].min() if theta >= 0 else c[nz].max()))
            wts = h[nz] * np.exp(e)
            m += fdot(wts, c[nz]) / float(wts.sum())
        return m

    lo, hi = -60.0, 60.0
    if target_units >= mean(lo):
        return lo / width
    if target_units <= mean(hi):
        return hi / width
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if mean(mid) > target_units:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi) / width
