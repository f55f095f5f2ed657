"""The memory of the fused supernet: its kept tensors counted, the run's plan, the CLI.

Ground truth, independent of the pack hook :func:`archtools.search.memory.fused_saved_bytes`
counts with: the autograd graph itself, walked from the loss: every node's saved tensors
(``saved_tensors`` of the fused path's custom functions, the ``_saved_*`` fields of aten's
nodes), unique storages, parameters and buffers left out.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from archtools.cli.main import main
from archtools.errors import ArchtoolsError
from archtools.nn.backend import choose_impl
from archtools.nn.supernet import Supernet
from archtools.search.config import build_search_config
from archtools.search.memory import fused_memory, fused_saved_bytes, plan_for_run
from archtools.search.objective import heatmap_loss
from archtools.space import SearchSpace

TOL = 0.10
NAMES = ["k3_e1_g3", "k5_e3_g5", "k7_e6_g5", "skip"]


def _graph_saved(loss: torch.Tensor, own: set[int]) -> int:
    """Bytes of the unique storages the autograd graph of ``loss`` holds for its backward."""
    storages: dict[int, int] = {}

    def see(v: Any) -> None:
        if isinstance(v, torch.Tensor):
            st = v.untyped_storage()
            if st.data_ptr() not in own:
                storages[st.data_ptr()] = st.nbytes()
        elif isinstance(v, list | tuple):
            for x in v:
                see(x)

    stack, done = [loss.grad_fn], set()
    while stack:
        node = stack.pop()
        if node is None or id(node) in done:
            continue
        done.add(id(node))
        if hasattr(node, "saved_tensors"):  # a custom autograd function's ctx
            see(node.saved_tensors)
        for name in dir(node):
            if name.startswith("_saved_"):
                see(getattr(node, name))
        stack.extend(fn for fn, _ in node.next_functions)
    return sum(storages.values())


def _counted_by_graph(size: int, batch: int, activations: str) -> int:
    space = SearchSpace.restricted(NAMES, None)
    sn = Supernet(9, space, impl=choose_impl("cpu", requested="fused", activations=activations),
                  activations=activations).train()  # fmt: skip
    own = {t.untyped_storage().data_ptr() for t in (*sn.parameters(), *sn.buffers())}
    out = sn(torch.randn(batch, 3, size, size))
    loss = heatmap_loss(out, torch.rand(out.shape), torch.ones(out.shape[:2]))
    return _graph_saved(loss, own)


@pytest.mark.parametrize(("size", "activations"), [(32, "lean"), (64, "lean")])
def test_fused_estimate_within_10_percent_of_the_graphs_count(size: int, activations: str) -> None:
    space = SearchSpace.restricted(NAMES, None)
    batch = 6
    est = fused_memory(size, size, batch, allowed=space.allowed, fusions=space.fusions,
                       activations=activations)  # fmt: skip
    truth = _counted_by_graph(size, batch, activations)
    assert abs(est["saved_activation_bytes"] - truth) <= TOL * truth, (est, truth)
    # the pack hook and the graph agree at the batches counted, too
    hooked = fused_saved_bytes(size, size, (2,), allowed=space.allowed, fusions=space.fusions,
                               activations=activations)[2]  # fmt: skip
    assert abs(hooked - _counted_by_graph(size, 2, activations)) <= TOL * hooked
    assert est["state_bytes"] > 0 and est["total_bytes"] == est["state_bytes"] + est[
        "saved_activation_bytes"]  # fmt: skip


def test_candidates_alone_restrict_the_counted_space() -> None:
    """``allowed`` without ``fusions`` (as ``bench gpu`` passes it) counts that space, not the
    whole one: equal to the same candidates with all four fusions named."""
    space = SearchSpace.restricted(["k3_e1_g3", "skip"], None)
    alone = fused_saved_bytes(32, 32, (2,), allowed=space.allowed)[2]
    named = fused_saved_bytes(32, 32, (2,), allowed=space.allowed, fusions=(0, 1, 2, 3))[2]
    assert alone == named


def test_checkpointed_modes_are_stated_not_counted() -> None:
    est = fused_memory(32, 32, 2, activations="all")
    assert est["modelled"] is False and "torch.utils.checkpoint" in est["why"]


def test_a_fused_runs_plan_is_counted_and_refuses_what_cannot_fit() -> None:
    base = {"height": 32, "width": 32, "batch_size": 4, "candidates": NAMES, "impl": "fused"}
    cfg = build_search_config({**base, "memory_limit_gb": 8.0}).resolved()
    plan = plan_for_run(cfg, torch.device("cpu"), "off", "fused")
    assert plan is not None and plan["modelled"] and plan["fits"] and plan["impl"] == "fused"
    tight = build_search_config({**base, "memory_limit_gb": 0.05}).resolved()
    with pytest.raises(ArchtoolsError, match="does not fit: the fused step needs"):
        plan_for_run(tight, torch.device("cpu"), "off", "fused")


def test_cli_memory_fused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    main_args = ["memory", "--supernet", "--impl", "fused", "--resolution", "32x32", "-b", "2"]
    try:
        main(main_args)
    except SystemExit as exc:
        assert not exc.code, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "kept for the backward pass (counted)" in out and "batch 2:" in out
