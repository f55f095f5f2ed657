"""The search objective: task loss on heatmaps + lambda * ReLU(FLOPs_total - budget) (paper eq. 3).

**Why the hinge is measured in budgets by default.** The architecture step's gradient on a
candidate's weight ``w_li`` is ``dL_task/dw_li + lambda * F_li / U`` while the budget is
exceeded, with ``U`` 1 GFLOPs (``flops_unit: gflops``, the paper) or the budget (``flops_unit:
budget``, the default). AdamW moves each alpha by about its learning rate in the direction of
that sum's sign, so the budget binds when ``lambda * F_li / U`` outweighs the task gradient
(measured at 64 x 64 on the full space at initialisation, one validation batch of 4:
``|dL_task/dw|`` median 0.002, 90th percentile 0.046, largest 0.24). A candidate's FLOPs scale
with the input area: at 512 x 512 they are about 64 times those at 64 x 64 (:func:`hinge_scale`
reads them off the analytic tables). In GFLOPs with the paper's lambda 0.1 -> 1 the penalty per
unit weight at lambda 1 is ``F_li / 1e9``: median 0.04 (up to 1.2) at 512 x 512, where the paper
ran, but 64 times less at 64 x 64 (median 7e-4, up to 0.018), below the task gradient on most
candidates: there the paper's hinge does not bind. In budgets, ``F_li / B`` does not change with
the resolution when the budget is the same share of the supernet, so one lambda (10 -> 100)
gives a penalty per unit weight of median 0.4-1.4 at lambda 100 (README's 0.05 GFLOPs at 64 x
64; the paper's 10 and 5 GFLOPs at 512 x 512), above the task gradient (at that measurement: on
35 % of the candidates for the paper's hinge at lambda 1, on 95 % for this one at lambda 10, 97
% at 100): the budget binds at 64 x 64 as at 512 x 512, as far as the architecture learning rate
lets the alphas move (AdamW moves each by at most about its learning rate per step, whatever the
gradient's size). ``run.json`` records the choice (:func:`objective_summary`).

Task losses (on ``(N, K, h, w)`` predictions and Gaussian targets, keypoints weighted by their
visibility so that an absent keypoint counts for nothing):

- ``kl``: the KL divergence ``KL(q || p)`` between the spatially softmaxed heatmaps: ``p`` is
  the softmax of the predicted logits over the ``h * w`` cells, ``q`` the softmax of the log
  target, i.e. the target normalised to sum 1 (chosen here: a softmax of the raw Gaussian,
  whose peak is 1, would be almost flat). The paper's loss for LINEMOD.
- ``mse``: the mean squared error between predicted and target heatmaps (SPEED+).

FLOPs term: :class:`FlopsTerm` evaluates ``archtools.flops.expected_flops`` of the analytic
cost table (``archtools.flops.space_costs``) on the live weights, in float64, divided by 1e9:
``sum_{l,i} w_li F_li + sum_k p_k F_k + F_stem+head`` GFLOPs (SPEC section 5), differentiable
in the weights.

Example:
    >>> import torch
    >>> from archtools.flops import space_costs
    >>> term = FlopsTerm(space_costs(64, 64, 9))
    >>> w = torch.zeros(16, 19); w[:, 18] = 1.0
    >>> p = torch.tensor([1.0, 0.0, 0.0, 0.0])
    >>> c = term.costs
    >>> parts = int(c.candidate_flops[:, 18].sum() + c.fusion_flops[0]) + c.fixed_flops
    >>> abs(float(term(w, p)) - parts / 1e9) < 1e-12
    True
    >>> float(flops_penalty(torch.tensor(1.5), 1.0, 0.5))
    0.25
    >>> t = torch.rand(2, 3, 4, 4)
    >>> float(heatmap_loss(t.log(), t, torch.ones(2, 3), "kl")) < 1e-6
    True
"""

from __future__ import annotations

from typing import Any, Literal, cast

import numpy as np
import torch
from torch import Tensor

from archtools.errors import ArchtoolsError
from archtools.flops import GFLOP, SpaceCosts, expected_flops

TaskLoss = Literal["kl", "mse"]
TASK_LOSSES: tuple[str, ...] = ("kl", "mse")
_TINY = 1e-12


def _weighted_mean(per_map: Tensor, weights: Tensor) -> Tensor:
    """Mean of (N, K) values weighted by (N, K) keypoint weights (0 if all weights are 0)."""
    w = weights.to(per_map.dtype)
    return (per_map * w).sum() / w.sum().clamp_min(1.0)


def kl_heatmap_loss(pred: Tensor, target: Tensor, weights: Tensor) -> Tensor:
    """``KL(normalised target || spatial softmax of pred)`` per map, visibility-weighted mean."""
    n, k = pred.shape[:2]
    logp = torch.log_softmax(pred.float().reshape(n, k, -1), dim=-1)
    t = target.float().reshape(n, k, -1).clamp_min(0.0)
    q = t / t.sum(dim=-1, keepdim=True).clamp_min(_TINY)
    kl = (torch.xlogy(q, q) - q * logp).sum(dim=-1)
    return _weighted_mean(kl, weights)


def mse_heatmap_loss(pred: Tensor, target: Tensor, weights: Tensor) -> Tensor:
    """Mean squared error per map, visibility-weighted mean over maps."""
    n, k = pred.shape[:2]
    err = (pred.float() - target.float()).reshape(n, k, -1).pow(2).mean(dim=-1)
    return _weighted_mean(err, weights)


_LOSSES = {"kl": kl_heatmap_loss, "mse": mse_heatmap_loss}


def heatmap_loss(pred: Tensor, target: Tensor, weights: Tensor, kind: str = "kl") -> Tensor:
    """The task loss ``kind`` (``kl`` or ``mse``) of predictions against targets.

    Args:
        pred: (N, K, h, w) predicted heatmaps (logits for ``kl``).
        target: (N, K, h, w) Gaussian targets.
        weights: (N, K) keypoint weights (1 visible, 0 absent).
        kind: ``kl`` or ``mse``.

    Raises:
        ArchtoolsError: unknown kind or mismatched shapes.
    """
    if kind not in _LOSSES:
        raise ArchtoolsError(f"unknown task loss {kind!r} (valid: {', '.join(TASK_LOSSES)})")
    if pred.shape != target.shape or tuple(weights.shape) != tuple(pred.shape[:2]):
        raise ArchtoolsError(
            f"loss shapes disagree: pred {tuple(pred.shape)}, target {tuple(target.shape)}, "
            f"weights {tuple(weights.shape)}"
        )
    return _LOSSES[kind](pred, target, weights)


class FlopsTerm:
    """Expected FLOPs (GFLOPs) of the supernet under live weights, from the analytic tables.

    Args:
        costs: the cost table at the search resolution (``archtools.flops.space_costs``).

    Attributes:
        costs: the table.
    """

    def __init__(self, costs: SpaceCosts) -> None:
        self.costs = costs

    def __call__(self, weights: Tensor, fusion_weights: Tensor) -> Tensor:
        """GFLOPs: ``sum w F + sum p F_fusion + F_fixed`` (0-d float64 tensor, differentiable)."""
        flops = expected_flops(self.costs, weights.double(), fusion_weights.double())
        return cast(Tensor, flops / GFLOP)

    @property
    def supernet_gflops(self) -> float:
        """GFLOPs of the whole supernet (every candidate, every fusion)."""
        return self.costs.supernet_flops / GFLOP


def hinge_scale(costs: SpaceCosts, budget_gflops: float, unit: str) -> dict[str, float]:
    """The hinge's gradient per unit weight and lambda, ``F_li / U``, over the candidates.

    Args:
        costs: the cost table at the search resolution.
        budget_gflops: the budget.
        unit: ``gflops`` (``U`` = 1 GFLOPs) or ``budget`` (``U`` = the budget).

    Returns:
        ``min``, ``median`` and ``max`` of ``F_li / U`` over the 16 x 19 candidates.

    Example:
        >>> from archtools.flops import space_costs
        >>> small, big = space_costs(64, 64, 9), space_costs(512, 512, 9)
        >>> a = hinge_scale(small, 0.1, "budget")["median"]
        >>> b = hinge_scale(big, 0.1 * big.supernet_flops / small.supernet_flops, "budget")
        >>> abs(b["median"] / a - 1) < 0.05  # the same share of the supernet: the same strength
        True
    """
    if unit not in FLOPS_UNITS:
        raise ArchtoolsError(f"unknown FLOPs unit {unit!r} (valid: {', '.join(FLOPS_UNITS)})")
    per = costs.candidate_flops.astype(float) / GFLOP / (budget_gflops if unit == "budget" else 1.0)
    return {"min": float(per.min()), "median": float(np.median(per)), "max": float(per.max())}


def objective_summary(
    costs: SpaceCosts,
    budget_gflops: float,
    unit: str,
    lambda_start: float,
    lambda_end: float,
    schedule: str,
) -> dict[str, Any]:
    """What ``run.json`` records of the FLOPs term: unit, lambda, its scale and why."""
    scale = hinge_scale(costs, budget_gflops, unit)
    why = (
        "excess over the budget divided by the budget: lambda * F_li / budget does not depend "
        "on the resolution, so the budget binds at 64x64 as at 512x512"
        if unit == "budget"
        else "the paper's hinge in GFLOPs: lambda * F_li / 1 GFLOPs binds only where candidates "
        "cost tenths of GFLOPs (512x512); at CPU sizes it is far weaker than the task gradient"
    )
    return {
        "flops_unit": unit,
        "hinge": "lambda * relu(flops - budget)" + (" / budget" if unit == "budget" else ""),
        "lambda": {"start": lambda_start, "end": lambda_end, "schedule": schedule},
        "penalty_per_weight_at_lambda_end": {k: round(v * lambda_end, 6) for k, v in scale.items()},
        "why": why,
    }


FlopsUnit = Literal["gflops", "budget"]
FLOPS_UNITS: tuple[str, ...] = ("gflops", "budget")


def flops_penalty(
    flops_gflops: Tensor, budget_gflops: float, lam: float, unit: str = "gflops"
) -> Tensor:
    """``lam * ReLU(flops - budget)``, the excess in GFLOPs (paper eq. 3) or in budgets.

    Args:
        flops_gflops: expected GFLOPs.
        budget_gflops: the budget in GFLOPs.
        lam: the weight lambda.
        unit: ``gflops`` (the paper) or ``budget`` (the excess divided by the budget: the same
            strength at every resolution; at 512 x 512 with a 10 GFLOPs budget it is the
            paper's hinge divided by 10).
    """
    if unit not in FLOPS_UNITS:
        raise ArchtoolsError(f"unknown FLOPs unit {unit!r} (valid: {', '.join(FLOPS_UNITS)})")
    excess = torch.relu(flops_gflops - budget_gflops)
    return lam * (excess / budget_gflops if unit == "budget" else excess)
