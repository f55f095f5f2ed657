"""Pruning in a real search: closed candidates leave the computation, the FLOPs term, the trace.

A tiny search (32 x 32, three candidates, a low budget, a strong hinge, a short patience) prunes
candidates within a few steps. The fast layer does not call its blocks as modules (it reads
their parameters into fused ops), so a forward hook on a block only fires for the skip block;
what a step reads is counted with a real :class:`~torch.overrides.TorchFunctionMode` that records
every block parameter handed to a torch function, and with gradient-accumulation hooks on the
parameters.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
import torch
from torch import Tensor
from torch.overrides import TorchFunctionMode

from archtools.errors import ArchtoolsFailure
from archtools.search.config import build_search_config
from archtools.search.loop import Hooks
from archtools.search.objective import heatmap_loss
from archtools.search.trainer import Search, run_search
from archtools.space.candidates import get_candidate

PRUNE: dict[str, Any] = {
    "height": 32, "width": 32, "batch_size": 2, "train_size": 8, "val_size": 4,
    "num_threads": 1, "progress": False, "candidates": ["k3_e1_g3", "k5_e3_g5", "skip"],
    "fusions": ["simple"], "steps": 10, "checkpoint_every": 3, "flops_unit": "budget",
    "lambda_start": 50.0, "lambda_end": 50.0, "lr_arch_start": 0.4, "lr_arch_end": 0.4,
    "budget_fraction": 0.1, "prune_threshold": 0.3, "prune_patience": 1, "impl": "fused",
}  # fmt: skip
"""At 32 x 32 and batch 2 the deep layers normalise two values per channel, so float32
rounding moves this search's gates by up to ~20% (float32 against float64 gradients: 0.20 for
the plain autograd layer, 0.13 for the lean one), and at an architecture learning rate of 0.4
the gates oscillate: a gate under the threshold at one step can be back above it at the next,
depending on the summation order. A budget of 10% and a patience of one step make the pruning
decisive whatever that order: with every `activations` mode and with the naive layers, 10-22
candidates are pruned at step 4 (before the step-6 checkpoint) and they stay pruned."""


@pytest.fixture(scope="module")
def pruned(tmp_path_factory: pytest.TempPathFactory) -> Search:
    search = Search(build_search_config(PRUNE), tmp_path_factory.mktemp("prune") / "run")
    search.run()
    return search


def _pruned_pairs(search: Search) -> list[tuple[int, str]]:
    sn = search.supernet
    gone = (sn.mask & ~sn.live).nonzero().tolist()
    return [(i, name) for i, j in gone for name in sn.net.layers[i].names
            if get_candidate(name).index == j]  # fmt: skip


def test_candidates_get_pruned_and_log_weight_zero(pruned: Search) -> None:
    assert pruned.pruner is not None
    assert torch.equal(pruned.pruner.live, pruned.supernet.live)
    pairs = _pruned_pairs(pruned)
    assert pairs, "nothing was pruned"
    gates = pd.read_csv(pruned.run_dir / "gates.csv")
    last = gates[gates.step == PRUNE["steps"]].set_index(["layer", "candidate"])
    zero = {(int(i), str(n)) for (i, n), w in last["weight"].items() if w == 0.0}
    assert zero == set(pairs)  # weight 0 (what the layer multiplies by) exactly where pruned
    assert all(last.loc[p, "alpha"] != 0 for p in pairs)  # the alphas are still logged
    for i in range(16):  # every layer keeps a live candidate
        assert bool(pruned.supernet.live[i].any())


def test_pruned_candidates_leave_the_expected_flops(pruned: Search) -> None:
    sn = pruned.supernet
    with torch.no_grad():
        live_w = sn.candidate_weights()
        all_w = sn.gate(sn.alpha, sn.mask, sn.eps)  # the gates as if nothing were pruned
        p = sn.fusion_probs()
        live, full = float(pruned.flops(live_w, p)), float(pruned.flops(all_w, p))
    costs = pruned.flops.costs.candidate_flops
    gone = sum(
        float(all_w[i, get_candidate(n).index]) * float(costs[i, get_candidate(n).index])
        for i, n in _pruned_pairs(pruned)
    )
    assert gone > 0 and live < full
    assert full - live == pytest.approx(gone / 1e9, rel=1e-9)
    scalars = pd.read_csv(pruned.run_dir / "scalars.csv")
    assert scalars["flops_mean"].iloc[-1] == pytest.approx(pruned.final_flops(), rel=0.2)


class _Reads(TorchFunctionMode):
    """Counts, per block, the torch calls that are handed one of the block's parameters."""

    def __init__(self, owner: dict[int, tuple[int, str]]) -> None:
        super().__init__()
        self.owner = owner
        self.count: Counter[tuple[int, str]] = Counter()

    def _see(self, a: Any) -> None:
        if isinstance(a, Tensor) and id(a) in self.owner:
            self.count[self.owner[id(a)]] += 1
        elif isinstance(a, list | tuple):
            for b in a:
                self._see(b)

    def __torch_function__(
        self, func: Callable[..., Any], types: Any, args: Any = (), kwargs: Any = None
    ) -> Any:
        self._see(args)
        self._see(list((kwargs or {}).values()))
        return func(*args, **(kwargs or {}))


def test_pruned_blocks_are_not_executed(pruned: Search) -> None:
    sn = pruned.supernet
    owner: dict[int, tuple[int, str]] = {}
    grads: Counter[tuple[int, str]] = Counter()
    calls: Counter[tuple[int, str]] = Counter()
    handles = []
    for i, layer in enumerate(sn.net.layers):
        for name, blk in layer.blocks.items():
            key = (i, name)
            handles.append(blk.register_forward_hook(lambda *_, k=key: calls.update([k])))
            for prm in blk.parameters():
                owner[id(prm)] = key
                handles.append(prm.register_post_accumulate_grad_hook(
                    lambda _p, k=key: grads.update([k])
                ))  # fmt: skip
    x, y, vis = pruned.train.batch(pruned.train_order.indices(1), pruned.rt.device)
    sn.train()
    reads = _Reads(owner)
    try:
        with reads:
            out = sn(x)
        heatmap_loss(out, y, vis).backward()
    finally:
        for h in handles:
            h.remove()
    gone = set(_pruned_pairs(pruned))
    for i, layer in enumerate(sn.net.layers):
        for name in layer.names:
            key = (i, name)
            if key in gone:
                assert reads.count[key] == 0 and grads[key] == 0 and calls[key] == 0, key
            elif name == "skip":  # the only block the fast layer calls as a module
                assert calls[key] == 1, key
            else:
                assert reads.count[key] > 0 and grads[key] > 0, key


def _nan_at(step: int) -> Callable[[int, str, Tensor], Tensor]:
    """A test hook: the weights step ``step`` sees a NaN batch."""
    return lambda s, phase, x: x * float("nan") if (s, phase) == (step, "weights") else x


def test_resume_restores_the_pruner_bit_exactly(pruned: Search, tmp_path: Path) -> None:
    run = tmp_path / "faulted"
    # a NaN at step 8 stops the run; the last good checkpoint (step 6) already holds pruned
    # candidates (pruned at step 4)
    with pytest.raises(ArchtoolsFailure):
        run_search(build_search_config(PRUNE), run, hooks=Hooks(on_batch=_nan_at(8)))
    ck = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert ck["step"] == 6 and int((~ck["pruner"]["live"] & pruned.supernet.mask).sum()) > 0
    run_search(build_search_config(PRUNE), run, resume=True)
    for name in ("gates.csv", "scalars.csv"):
        assert (run / name).read_bytes() == (pruned.run_dir / name).read_bytes(), name
