"""Schedules of the search: gate eps, FLOPs weight lambda, architecture lr, Gumbel temperature.

Every schedule is a pure function of the step, so a resumed run recomputes it and a
checkpoint needs to hold nothing of it. Step ``s`` of ``n`` (1-based) is at progress
``t = (s - 1) / (n - 1)``: the first step gets ``start``, the last ``end``.

Kinds: ``constant`` (always ``start``), ``linear``, ``cosine`` (half a cosine, as
``torch.optim.lr_scheduler.CosineAnnealingLR``), ``exponential`` (geometric from ``start`` to
``end``; both must be > 0).

Defaults (SPEC section 9): lambda linear, 10 -> 100 on the hinge in units of the budget
(``flops_unit: budget``, the default) and the paper's 0.1 -> 1 on the hinge in GFLOPs
(``flops_unit: gflops``) (:data:`DEFAULT_LAMBDA`; why in :mod:`archtools.search.objective`);
architecture lr cosine 0.05 -> 0.002 with the budget unit, the paper's 1e-2 -> 1e-4 with the
GFLOPs unit (:data:`DEFAULT_LR_ARCH`: AdamW moves an alpha by about its learning rate per
step, and the paper's rate leaves a 200-step search 20 % over its budget); eps
exponential 0.1 -> 1e-3 for the polarized gate (start from the paper, end chosen here); the
Gumbel temperature exponential 5 -> 0.5 (FBNet starts at 5; the end is chosen here).

Example:
    >>> lam = Schedule(0.1, 1.0, "linear")
    >>> [round(lam.at(s, 5), 3) for s in range(1, 6)]
    [0.1, 0.325, 0.55, 0.775, 1.0]
    >>> lr = Schedule(1e-2, 1e-4, "cosine")
    >>> lr.at(1, 11), round(lr.at(6, 11), 6), lr.at(11, 11)
    (0.01, 0.00505, 0.0001)
    >>> round(Schedule(0.1, 0.001, "exponential").at(2, 3), 6)
    0.01
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

from archtools.errors import ArchtoolsError

DEFAULT_LAMBDA: dict[str, tuple[float, float]] = {"budget": (10.0, 100.0), "gflops": (0.1, 1.0)}
"""Default (start, end) of lambda for each FLOPs unit of the hinge."""
DEFAULT_LR_ARCH: dict[str, tuple[float, float]] = {"budget": (0.05, 0.002), "gflops": (1e-2, 1e-4)}
"""Default (start, end) of the architecture learning rate for each FLOPs unit: the paper's
(SPEC section 9) with its hinge in GFLOPs; a larger one with the hinge in budgets, so that a
short search reaches its budget (README "FLOPs budgets that bind", measured there)."""

ScheduleKind = Literal["constant", "linear", "cosine", "exponential", "logcosine"]
SCHEDULE_KINDS: tuple[str, ...] = get_args(ScheduleKind)


def progress(step: int, total: int) -> float:
    """``(step - 1) / (total - 1)`` clipped to [0, 1]; 0 for a one-step run."""
    if total <= 1:
        return 0.0
    return min(1.0, max(0.0, (step - 1) / (total - 1)))


@dataclass(frozen=True)
class Schedule:
    """A value going from ``start`` to ``end`` over the run.

    Attributes:
        start: value at the first step.
        end: value at the last step.
        kind: the shape (see the module docstring).
    """

    start: float
    end: float
    kind: ScheduleKind = "linear"

    def __post_init__(self) -> None:
        if self.kind not in SCHEDULE_KINDS:
            raise ArchtoolsError(f"unknown schedule kind {self.kind!r} (valid: {SCHEDULE_KINDS})")
        if self.kind in ("exponential", "logcosine") and not (self.start > 0 and self.end > 0):
            raise ArchtoolsError(
                f"an exponential schedule needs start and end > 0, got {self.start}, {self.end}"
            )

    def value(self, t: float) -> float:
        """The value at progress ``t`` in [0, 1]."""
        if self.kind == "constant":
            return self.start
        if self.kind == "linear":
            return self.start + (self.end - self.start) * t
        if self.kind == "cosine":
            return self.end + 0.5 * (self.start - self.end) * (1.0 + math.cos(math.pi * t))
        if self.kind == "logcosine":
            t = 0.5 * (1.0 - math.cos(math.pi * t))
        return self.start * (self.end / self.start) ** t

    def at(self, step: int, total: int) -> float:
        """The value at step ``step`` (1-based) of ``total``."""
        return self.value(progress(step, total))


@dataclass(frozen=True)
class SearchSchedules:
    """The four schedules of a search.

    Attributes:
        eps: the gate's sharpness (polarized eps; the sigmoid's 1 / scale).
        lam: weight lambda of the FLOPs hinge.
        lr_arch: learning rate of the architecture parameters.
        tau: Gumbel-softmax temperature of the fusion.
    """

    eps: Schedule
    lam: Schedule
    lr_arch: Schedule
    tau: Schedule

    def at(self, step: int, total: int) -> dict[str, float]:
        """All four values at a step: keys ``eps``, ``lambda``, ``lr_arch``, ``tau``."""
        t = progress(step, total)
        return {
            "eps": self.eps.value(t),
            "lambda": self.lam.value(t),
            "lr_arch": self.lr_arch.value(t),
            "tau": self.tau.value(t),
        }


LrScheduleKind = Literal["constant", "onecycle", "cosine"]
"""The shapes of the weights' learning rate (config key ``lr_schedule``)."""
ONECYCLE_DIV = 25.0
"""One-cycle: the first learning rate is ``peak / ONECYCLE_DIV`` (torch's ``div_factor``)."""
ONECYCLE_FINAL_DIV = 1e4
"""One-cycle: the last is the first ``/ ONECYCLE_FINAL_DIV`` (torch's ``final_div_factor``)."""


def _cos(start: float, end: float, pct: float) -> float:
    return end + (start - end) / 2.0 * (math.cos(math.pi * pct) + 1.0)


def lr_at(kind: str, peak: float, step: int, total: int, warmup: float = 0.3) -> float:
    """The weights' learning rate at step ``step`` (1-based) of ``total``: a pure function,
    so a resumed run recomputes it and no scheduler state is checkpointed.

    - ``constant``: ``peak`` throughout;
    - ``onecycle``: ``torch.optim.lr_scheduler.OneCycleLR`` (``max_lr=peak``,
      ``pct_start=warmup``, cosine annealing, ``div_factor`` 25, ``final_div_factor`` 1e4):
      step ``s`` gets the rate that scheduler sets after ``s - 1`` of its steps (a test holds
      the two equal);
    - ``cosine``: a linear warm-up over ``round(warmup * total)`` steps from ``peak / total``
      to ``peak``, then half a cosine to 0 at the step after the last.

    Example:
        >>> [round(lr_at("onecycle", 4e-3, s, 10), 6) for s in (1, 3, 4, 10)]
        [0.00016, 0.004, 0.003802, 0.0]
        >>> lr_at("cosine", 1.0, 1, 4, warmup=0.5), lr_at("cosine", 1.0, 3, 4, warmup=0.5)
        (0.5, 0.75)
    """
    if kind == "constant":
        return peak
    if kind == "onecycle":
        n = step - 1
        first = peak / ONECYCLE_DIV
        up_end = float(warmup * total) - 1.0
        if n <= up_end:
            return _cos(first, peak, n / up_end if up_end > 0 else 1.0)
        span = (total - 1) - up_end
        return _cos(peak, first / ONECYCLE_FINAL_DIV, (n - up_end) / span if span > 0 else 1.0)
    if kind == "cosine":
        w = round(warmup * total)
        if step <= w:
            return peak * step / w
        return _cos(peak, 0.0, (step - w) / (total - w + 1))
    raise ArchtoolsError(f"unknown learning-rate schedule {kind!r} (valid: {LR_SCHEDULES})")


LR_SCHEDULES: tuple[str, ...] = get_args(LrScheduleKind)
