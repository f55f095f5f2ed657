"""Pruning closed gates out of the fast supernet's computation (and out of its FLOPs term).

A :class:`CandidatePruner` watches the live candidate weights (16 x 19, as
``Supernet.candidate_weights()`` gives them): a held candidate whose weight stays below
``threshold`` for ``patience`` consecutive updates leaves the computation for good. Its
:attr:`~CandidatePruner.live` mask (16 x 19 bool) is what the expected-FLOPs term multiplies
the weights by, so a pruned candidate costs nothing there either; :meth:`apply` tells the
network's :class:`~archtools.nn.fused.layer.FastMixedLayer` s which blocks to run. A layer always
keeps at least one candidate (its largest weight). The state (counters and mask) goes into
checkpoints through :meth:`state_dict` / :meth:`load_state_dict` (on the CPU).
:meth:`update` runs on the weights' device and copies nothing to the host: the trainer applies
the new mask to the supernet on the device at once (the weight of a pruned candidate is 0 from
that step), and tells the fast layers which blocks to skip when the step's values come off the
device anyway (every ``log_every`` steps: until then they still run a pruned block, at weight
0, the same function).

Example:
    >>> import torch
    >>> held = torch.ones(16, 19, dtype=torch.bool)
    >>> p = CandidatePruner(held, threshold=0.05, patience=2)
    >>> w = torch.full((16, 19), 0.5); w[:, 0] = 0.01
    >>> bool(p.update(w)), bool(p.update(w)), int(p.live.sum())
    (False, True, 288)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from archtools.errors import ArchtoolsError
from archtools.nn.fused.layer import apply_live
from archtools.space.selection import DEFAULT_PRUNE_PATIENCE, DEFAULT_PRUNE_THRESHOLD


class CandidatePruner:
    """Decides which held candidates have closed for good.

    Args:
        held: (16, 19) bool, the candidates the supernet holds.
        threshold: a weight below this counts as closed.
        patience: consecutive closed updates before a candidate is pruned (>= 1).

    Attributes:
        live: (16, 19) bool, held and not pruned.
        below: (16, 19) int, consecutive updates below the threshold.
    """

    def __init__(
        self,
        held: Tensor,
        threshold: float = DEFAULT_PRUNE_THRESHOLD,
        patience: int = DEFAULT_PRUNE_PATIENCE,
    ) -> None:
        if not 0.0 <= threshold < 1.0:
            raise ArchtoolsError(f"prune threshold must be in [0, 1), got {threshold}")
        if patience < 1:
            raise ArchtoolsError(f"prune patience must be >= 1, got {patience}")
        self.threshold = float(threshold)
        self.patience = int(patience)
        self.live = held.detach().clone().bool()
        self.below = torch.zeros(self.live.shape, dtype=torch.long, device=self.live.device)

    @torch.no_grad()
    def update(self, weights: Tensor) -> Tensor:
        """Count closed gates, prune those closed for ``patience`` updates.

        All on the weights' device, with no copy to the host (no device sync): the state
        moves to that device on the first update, and the answer is a tensor.

        Returns:
            A 0-dim bool tensor on the device: whether :attr:`live` changed.
        """
        w = weights.detach().float()
        if w.shape != self.live.shape:
            raise ArchtoolsError(f"expected weights {tuple(self.live.shape)}, got {tuple(w.shape)}")
        if self.live.device != w.device:
            self.live, self.below = self.live.to(w.device), self.below.to(w.device)
        closed = (w < self.threshold) & self.live
        self.below = torch.where(closed, self.below + 1, torch.zeros_like(self.below))
        new = self.live & ~(self.below >= self.patience)
        # keep at least one per layer that had one: its largest weight
        emptied = self.live.any(dim=1) & ~new.any(dim=1)
        best = w.masked_fill(~self.live, float("-inf")).argmax(dim=1, keepdim=True)
        new.scatter_(1, best, new.gather(1, best) | emptied.unsqueeze(1))
        changed = (new != self.live).any()
        self.live = new
        return changed

    def apply(self, layers: Sequence[nn.Module]) -> None:
        """Set each :class:`FastMixedLayer`'s active blocks from :attr:`live`."""
        apply_live(layers, self.live)

    def state_dict(self) -> dict[str, Any]:
        """Counters, mask and settings, for a checkpoint."""
        return {"live": self.live.cpu().clone(), "below": self.below.cpu().clone(),
                "threshold": self.threshold, "patience": self.patience}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        self.live = state["live"].clone().bool()
        self.below = state["below"].clone().long()
        self.threshold = float(state["threshold"])
        self.patience = int(state["patience"])
