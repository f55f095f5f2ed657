"""The pruner keeps its state on the device: no host copy inside a step.

On the meta device (no data, so any read to the host raises) :meth:`CandidatePruner.update`
runs through; on the CPU its answers equal a plain per-layer reading of the rule; and a
:class:`~torch.utils._python_dispatch.TorchDispatchMode` that records every device-to-host
read (``aten._local_scalar_dense``: ``.item()``, ``bool()``, ``int()``; copies to the CPU)
sees none in the trainer's pruning step.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from archtools.nn.fused.layer import FastMixedLayer
from archtools.search.config import build_search_config
from archtools.search.prune import CandidatePruner
from archtools.search.trainer import Search


def test_update_runs_on_the_meta_device() -> None:
    held = torch.ones(16, 19, dtype=torch.bool, device="meta")
    p = CandidatePruner(held, threshold=0.05, patience=2)
    w = torch.empty(16, 19, device="meta")
    changed = p.update(w)  # a host copy of a meta tensor raises
    assert changed.device.type == "meta" and changed.dtype == torch.bool and changed.dim() == 0
    assert p.live.device.type == "meta" and p.below.device.type == "meta"


def _reference(
    live: torch.Tensor, below: torch.Tensor, w: torch.Tensor, thr: float, pat: int
) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """The rule read layer by layer, on the host."""
    below = torch.where((w < thr) & live, below + 1, torch.zeros_like(below))
    new = live & ~(below >= pat)
    for i in range(16):
        if live[i].any() and not new[i].any():
            new[i, int(w[i].masked_fill(~live[i], float("-inf")).argmax())] = True
    return new, below, bool((new != live).any())


def test_update_follows_the_rule() -> None:
    gen = torch.Generator().manual_seed(3)
    held = torch.rand(16, 19, generator=gen) < 0.8
    held[:, 0] = True
    p = CandidatePruner(held, threshold=0.3, patience=2)
    live, below = held.clone(), torch.zeros(16, 19, dtype=torch.long)
    pruned_any = False
    for _ in range(8):
        w = torch.rand(16, 19, generator=gen) * 0.5
        live, below, changed = _reference(live, below, w, 0.3, 2)
        assert bool(p.update(w)) == changed
        assert torch.equal(p.live, live) and torch.equal(p.below, below)
        pruned_any |= changed
    assert pruned_any and bool(p.live.any(dim=1).all())


class _HostReads(TorchDispatchMode):
    """Records the ops that read a tensor's values to the host."""

    def __init__(self) -> None:
        super().__init__()
        self.reads: list[str] = []

    def __torch_dispatch__(
        self, func: Callable[..., Any], types: Any, args: Any = (), kwargs: Any = None
    ) -> Any:
        name = str(getattr(func, "overloadpacket", func).__name__)
        if name in ("_local_scalar_dense", "item", "tolist"):
            self.reads.append(name)
        out = func(*args, **(kwargs or {}))
        if name in ("_to_copy", "copy_") and isinstance(out, torch.Tensor):
            src = args[1] if name == "copy_" else args[0]
            if isinstance(src, torch.Tensor) and src.device != out.device:
                self.reads.append(f"{name} {src.device}->{out.device}")
        return out


def test_the_trainers_pruning_step_reads_nothing_to_the_host(tmp_path: Path) -> None:
    cfg = build_search_config({
        "height": 32, "width": 32, "batch_size": 2, "train_size": 4, "val_size": 2,
        "steps": 4, "progress": False, "candidates": ["k3_e1_g3", "skip"],
        "fusions": ["simple"], "impl": "fused", "prune_threshold": 0.99, "prune_patience": 1,
        "num_threads": 1,
    })  # fmt: skip
    search = Search(cfg, tmp_path / "run")
    try:
        assert search.pruner is not None
        seen = _HostReads()
        with seen:
            search._prune()  # every held candidate's weight is under 0.99: pruned now
        assert seen.reads == []
        assert not torch.equal(search.supernet.live, search.supernet.mask)  # and seen at once
        assert torch.equal(search.supernet.live, search.pruner.live)
        layer = search.supernet.net.layers[0]
        assert isinstance(layer, FastMixedLayer)
        assert all(layer.active)  # the fast layers learn it at the flush
        search.flush(0)
        assert [bool(a) for a in layer.active] != [True] * len(layer.active)
    finally:
        search.lock.release()
