"""Exactly uniform sampling of the architectures within a FLOPs window, without binning.

Backward sampling through binned count tables would be uniform only over a binned set and costs
``O(bins)`` per sample and layer. :class:`BudgetSampler` instead proposes the fusion and 15
layers independently from the saddle-point tilt ``exp(-theta s)`` of each subset's FLOPs
(:func:`~archtools.budget.sums.saddle_theta`), draws the remaining layer exactly among
the subsets that put the total in the window (counted in its sorted sums), and keeps each
proposal with the probability that makes every architecture of the window equally likely.
No binning enters; every sample fits by construction and is checked in integers.

:func:`sample_specs_under_budget` wraps it as spec files (``archtools sample --budget-gflops``).

Example:
    >>> m, f = sample_under_budget(None, 5e9, 3, 512, 512, rng=0)
    >>> m.shape, f.shape
    ((3, 16), (3,))
    >>> specs = sample_specs_under_budget(2, 0, 64, 64, 9, budget_flops=20e6)
    >>> [s.name for s in specs], specs[0].meta["sampler"]
    (['sample_0000', 'sample_0001'], 'budget')
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from archtools.budget.sums import PILOT_BINS, ceil_div, saddle_theta, space_sums, subset_masks
from archtools.errors import ArchtoolsError, ArchtoolsFailure
from archtools.flops.conventions import DEFAULT_CONVENTION
from archtools.flops.tables import DEFAULT_KEYPOINTS, SpaceCosts
from archtools.space.arch import Arch
from archtools.space.candidates import FULL_MASK
from archtools.space.macro import NUM_LAYERS
from archtools.space.searchspace import SearchSpace

if TYPE_CHECKING:
    from archtools.spec import ArchSpec


@dataclass
class SampleStats:
    """Running totals of a :class:`BudgetSampler`: proposals drawn and accepted."""

    proposals: int = 0
    accepted: int = 0

    @property
    def acceptance(self) -> float:
        """Accepted / proposals."""
        return self.accepted / self.proposals if self.proposals else 0.0


class BudgetSampler:
    """Exactly uniform sampling of the architectures with ``min_flops <= F <= budget``.

    One layer ``L`` (the one with the best acceptance, chosen by a pilot) is sampled exactly;
    the fusion and the 15 other layers are proposed independently, subset ``c`` of layer ``l``
    with probability ``exp(-theta s_c) / Z_l``, so the partial FLOPs ``F'`` of a proposal has
    probability ``exp(-theta F') / Z``. Given ``F'``, the ``n(F')`` subsets of layer ``L`` that put
    the total in the window are counted exactly (a search in its sorted sums); the proposal is
    kept with probability ``n(F') exp(theta F') / M`` (``M`` = the maximum of that product,
    computed exactly over the breakpoints of ``n``) and layer ``L`` is then drawn uniformly
    among its ``n(F')`` fitting subsets. Every architecture of the window comes out with the same
    probability ``1 / (Z M)`` per proposal: uniform, and every sample fits by construction (it is
    still checked in integers). Proposals are restricted to the subsets that fit with every
    other part at its cheapest, a product set holding the whole window.

    How close to uniform in floating point: the proposal tables are float64 cumulative sums, so
    a subset's realised probability differs from the intended one by at most ~``2**19 * 2**-53``
    absolutely. Subsets whose probability is below ~1e-15 are distorted relatively (or never
    drawn), but since target <= proposal / acceptance, they carry at most
    ``15 * 2**19 * 1e-15 / acceptance`` (~1e-7 here) of the target mass: that bounds the total
    variation distance from uniform. The chi-square tests check uniformity outright.

    Example:
        >>> s = BudgetSampler(None, 6e9, 512, 512)
        >>> out = s.sample(100, rng=1)
        >>> bool((out.flops <= 6e9).all()), 0.05 < s.stats.acceptance <= 1
        (True, True)
    """

    def __init__(
        self,
        space: SearchSpace | None,
        budget_flops: int | float,
        height: int,
        width: int,
        keypoints: int = DEFAULT_KEYPOINTS,
        min_flops: int | float | None = None,
        convention: str = DEFAULT_CONVENTION,
        exact_layer: int | None = None,
        costs: SpaceCosts | None = None,
    ) -> None:
        sp = SearchSpace.full() if space is None else space
        self.space = sp
        self.budget = math.floor(budget_flops)
        self.min_flops = None if min_flops is None else math.ceil(min_flops)
        self.sums = ss = space_sums(sp, height, width, keypoints, convention, costs)
        tmin, tmax = ss.total_range()
        lo = tmin if self.min_flops is None else max(tmin, self.min_flops)
        if self.budget < lo or lo > tmax:
            raise ArchtoolsError(
                f"no architecture has {'' if self.min_flops is None else f'{self.min_flops} <= '}"
                f"FLOPs <= {self.budget} (the space spans {tmin}..{tmax} at {height}x{width})"
            )
        self.lo = lo
        mean = float(ss.mean_flops())
        target = self.budget if self.budget < mean else (lo if lo > mean else None)
        self.theta = 0.0
        if target is not None:
            w0 = max(1, ceil_div(ss.layers_range()[1] + 1, PILOT_BINS))
            self.theta = saddle_theta(ss, w0, (target - ss.fixed_flops) / ss.unit) / ss.unit
        mins = [ss.layer_range(i)[0] for i in range(NUM_LAYERS)]
        room = (self.budget - ss.fixed_flops - int(ss.fusion_flops.min())) // ss.unit - sum(mins)
        # log sum exp(-theta x) of each layer, then of the fusion
        self._log_z: list[float] = []
        self._layers = []
        for i, (s, index) in enumerate(ss.sorted_layers):
            n = int(np.searchsorted(s, mins[i] + room, side="right"))
            self._layers.append((self._cdf(s[:n] * float(ss.unit)), s[:n], index[:n]))
        fus = ss.fusion_flops.astype(np.float64)
        self._fusion_ok = np.flatnonzero(fus <= self.budget - ss.fixed_flops - ss.unit * sum(mins))
        self._fcdf = self._cdf(fus[self._fusion_ok])
        self._tables = [None if a == FULL_MASK else subset_masks(a) for a in sp.allowed]
        self.stats = SampleStats()
        self.exact_layer = 0
        self._log_m = [self._log_max(i) for i in range(NUM_LAYERS)]
        if exact_layer is not None:
            self.exact_layer = int(exact_layer)
        else:  # pilot: the layer whose exact handling keeps the most proposals
            idx, _, flops = self._propose(2048, np.random.default_rng(0))
            best = [float(np.mean(self._keep_prob(i, idx, flops)[0])) for i in range(NUM_LAYERS)]
            self.exact_layer = int(np.argmax(best))

    def _cdf(self, flops: np.ndarray) -> np.ndarray:
        """Normalised cumulative weights ``exp(-theta (x - ref))`` (``ref`` keeps them <= 1)."""
        ref = flops.min() if self.theta >= 0 else flops.max()
        cdf = np.cumsum(np.exp(-self.theta * (flops - ref)))
        self._log_z.append(math.log(cdf[-1]) - self.theta * float(ref))
        cdf /= cdf[-1]
        cdf[-1] = 1.0
        return cdf

    def count_estimate(self) -> tuple[float, float]:
        """Monte Carlo estimate of the window's size from the acceptance so far, and its s.e.

        Each proposal is kept with probability ``N exp(theta (fixed - F*)) / (Z M)``, so the
        acceptance times ``Z M exp(theta (F* - fixed))`` estimates ``N`` without bias: a check
        of :func:`~archtools.budget.count_under_budget` independent of any convolution.
        """
        p, m = self.stats.acceptance, self.stats.proposals
        if m == 0:
            raise ArchtoolsError("no proposals yet: sample first")
        f_star = self.budget if self.theta >= 0 else self.lo - 1
        log_z = sum(z for i, z in enumerate(self._log_z) if i != self.exact_layer)
        log_m = self._log_m[self.exact_layer]
        scale = math.exp(log_z + log_m + self.theta * (f_star - self.sums.fixed_flops))
        return p * scale, math.sqrt(p * (1 - p) / m) * scale

    def _log_max(self, layer: int) -> float:
        """log of ``M / exp(theta F*)``: the largest ``n(F') exp(theta (F' - F*))`` over ``F'``.

        ``theta >= 0``: ``n(F') <= N(B - F')`` (subsets with ``s <= y``), and ``N(y) exp(-theta y)``
        peaks at a sorted sum ``y = s_j``. ``theta < 0``: ``n <= R - N(A - 1 - F')`` and
        ``(R - N(y)) exp(-theta y)`` peaks at ``y = s_j - 1``. Exact over all breakpoints.
        """
        s = self._layers[layer][1]
        x = s.astype(np.float64) * self.sums.unit
        if self.theta >= 0:
            return float(np.max(np.log(np.searchsorted(s, s, side="right")) - self.theta * x))
        above = len(s) - np.searchsorted(s, s, side="left")
        return float(np.max(np.log(above) - self.theta * (x - 1)))

    def _keep_prob(
        self, layer: int, idx: np.ndarray, flops: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Keep probability of proposals when ``layer`` is drawn exactly; (prob, start, count)."""
        ss = self.sums
        s = self._layers[layer][1]
        rest = flops - ss.unit * ss.layer_sums[layer][idx[:, layer]]
        hi = np.searchsorted(s, (self.budget - rest) // ss.unit, side="right")
        start = (
            np.zeros(len(rest), dtype=np.int64)
            if self.min_flops is None
            else np.searchsorted(s, -((rest - self.min_flops) // ss.unit), side="left")
        )
        count = np.maximum(hi - start, 0)
        f_star = self.budget if self.theta >= 0 else self.lo - 1
        with np.errstate(divide="ignore"):
            log_p = (
                np.log(count) + self.theta * (rest - f_star).astype(np.float64) - self._log_m[layer]
            )
        return np.exp(np.minimum(log_p, 0.0)), start, count

    def _propose(
        self, m: int, gen: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``m`` proposals: (compressed indices (m, 16), fusion positions, exact FLOPs)."""
        ss = self.sums
        idx = np.empty((NUM_LAYERS, m), dtype=np.int64)
        total = np.zeros(m, dtype=np.int64)
        for layer, (cdf, sums, index) in enumerate(self._layers):
            p = np.searchsorted(cdf, gen.random(m), side="right")
            idx[layer] = index[p]
            total += sums[p]
        fi = self._fusion_ok[np.searchsorted(self._fcdf, gen.random(m), side="right")]
        flops = ss.fixed_flops + ss.fusion_flops[fi] + ss.unit * total
        return idx.T, fi, flops

    def sample(self, n: int, rng: np.random.Generator | int | None = None) -> BudgetSample:
        """Draw ``n`` architectures uniformly from the window.

        Args:
            n: number of architectures (>= 0).
            rng: a numpy Generator or a seed.

        Returns:
            The :class:`BudgetSample` (masks, fusions, exact FLOPs, proposals used).

        Raises:
            ArchtoolsFailure: when 10**8 proposals bring nothing (an empty narrow window).
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ArchtoolsError(f"number of samples must be an integer >= 0, got {n!r}")
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        ss, L = self.sums, self.exact_layer
        sums_l, index_l = self._layers[L][1], self._layers[L][2]
        got: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        have, proposals = 0, 0
        while have < n:
            if self.stats.proposals:
                m = int(min(200_000, 1.15 * (n - have) / max(self.stats.acceptance, 1e-4) + 256))
            else:
                m = min(4096, 1 + 4 * n)
            idx, fi, flops = self._propose(m, gen)
            prob, start, count = self._keep_prob(L, idx, flops)
            keep = gen.random(m) < prob
            idx, fi, flops, start, count = (
                idx[keep],
                fi[keep],
                flops[keep],
                start[keep],
                count[keep],
            )
            pos = start + (gen.random(len(count)) * count).astype(np.int64)
            pos = np.minimum(pos, start + count - 1)  # guards the (measure-zero) rounding up
            flops = flops + ss.unit * (sums_l[pos] - ss.layer_sums[L][idx[:, L]])
            idx[:, L] = index_l[pos]
            k = len(flops)
            self.stats.proposals += m
            self.stats.accepted += k
            proposals += m
            got.append((idx, fi, flops))
            have += k
            if have == 0 and proposals >= 10**8:
                raise ArchtoolsFailure(
                    "no architecture found in the FLOPs window after 1e8 proposals"
                )
        idx = np.concatenate([g[0] for g in got])[:n]
        fi = np.concatenate([g[1] for g in got])[:n]
        flops = np.concatenate([g[2] for g in got])[:n]
        lo = -(2**62) if self.min_flops is None else self.min_flops
        if not ((flops <= self.budget) & (flops >= lo)).all():  # by construction; checked anyway
            raise ArchtoolsFailure("internal error: a sample outside the FLOPs window")
        masks = np.empty_like(idx)
        for layer, table in enumerate(self._tables):
            masks[:, layer] = idx[:, layer] if table is None else table[idx[:, layer]]
        fusions = np.asarray(self.space.fusions, dtype=np.int64)[fi]
        return BudgetSample(masks, fusions, flops, proposals)


@dataclass(frozen=True)
class BudgetSample:
    """Architectures drawn by :class:`BudgetSampler`.

    Attributes:
        masks: (n, 16) int64 layer masks.
        fusions: (n,) int64 fusion indices.
        flops: (n,) int64 exact total FLOPs.
        proposals: proposals drawn to get them (those outside the window were resampled).
    """

    masks: np.ndarray
    fusions: np.ndarray
    flops: np.ndarray
    proposals: int


def sample_under_budget(
    space: SearchSpace | None,
    budget_flops: int | float,
    n: int,
    height: int,
    width: int,
    rng: np.random.Generator | int | None = None,
    min_flops: int | float | None = None,
    keypoints: int = DEFAULT_KEYPOINTS,
    convention: str = DEFAULT_CONVENTION,
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` architectures drawn uniformly from those with ``min_flops <= F <= budget``.

    Returns:
        ``(masks, fusions)``: (n, 16) int64 layer masks and (n,) int64 fusion indices, every
        one checked exactly against the window (see :class:`BudgetSampler`).
    """
    out = BudgetSampler(
        space, budget_flops, height, width, keypoints, min_flops, convention
    ).sample(n, rng)
    return out.masks, out.fusions


def sample_specs_under_budget(
    n: int,
    seed: int,
    height: int,
    width: int,
    keypoints: int,
    budget_flops: float,
    min_flops: float | None = None,
    convention: str = DEFAULT_CONVENTION,
    costs: SpaceCosts | None = None,
) -> list[ArchSpec]:
    """``n`` specs drawn uniformly among the architectures of fpgnas-v1 within a FLOPs budget.

    Like :func:`archtools.spec.sample_specs`, sample ``i`` depends only on ``(seed, i)``: it is
    the first architecture the budget sampler accepts from ``numpy.random.default_rng([seed, i])``.
    Each spec's ``meta`` records the sampler, seed, index, budget and its exact FLOPs.
    With ``costs`` (a latency table's, in ns) the budget and the recorded cost are in ns
    (``meta["unit"]``).
    """
    from archtools.spec import SAMPLE_NAME_FORMAT, ArchSpec  # pydantic: only when specs are made

    if n < 0 or seed < 0:
        raise ArchtoolsError(f"n and seed must be >= 0, got {n}, {seed}")
    sampler = BudgetSampler(
        None, budget_flops, height, width, keypoints, min_flops, convention=convention,
        costs=costs,
    )  # fmt: skip
    unit = getattr(costs, "unit", "flops")
    out = []
    for i in range(n):
        s = sampler.sample(1, np.random.default_rng([seed, i]))
        arch = Arch(tuple(int(x) for x in s.masks[0]), int(s.fusions[0]))
        meta = {
            "sampler": "budget",
            "seed": seed,
            "index": i,
            "budget_flops": int(budget_flops),
            "flops": int(s.flops[0]),
        }
        if unit != "flops":  # a latency table: the same sums, in its unit
            meta = {**{k: v for k, v in meta.items() if "flops" not in k}, "unit": unit,
                    f"budget_{unit}": int(budget_flops), unit: int(s.flops[0])}  # fmt: skip
        if min_flops is not None:
            meta["min_flops"] = int(min_flops)
        name = SAMPLE_NAME_FORMAT.format(index=i)
        out.append(
            ArchSpec.from_arch(
                arch, name=name, height=height, width=width, keypoints=keypoints, meta=meta
            )
        )
    return out
