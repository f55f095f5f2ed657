"""The run's memory plan: what a search step will hold on its device, decided before step 1.

The analytic model (:mod:`archtools.flops.memplan`) covers the naive supernet; the search asks
it for a plan when it knows the memory it may use: ``memory_limit_gb`` in the config, else the
CUDA device's total memory (on the CPU without the key no plan is made: the operating system's
memory is shared and swaps). The plan recomputes nothing where the step fits, only the layers
that save the most where it does not, and a batch that cannot fit even with every layer
recomputed is refused here, before the first step, with the estimate in the message. For the
fused implementation the saved tensors are counted instead (:func:`fused_saved_bytes`: a
training forward pass at two small batches, extended linearly to the run's) and added to the
model's state; a batch that cannot fit is refused the same way (the fused layers recompute by
their ``activations`` mode, not by the plan).

Example:
    >>> import torch
    >>> from archtools.search.config import build_search_config
    >>> cfg = build_search_config({"memory_limit_gb": 4.0, "batch_size": 2}).resolved()
    >>> plan = plan_for_run(cfg, torch.device("cpu"), "off", "naive")
    >>> plan is not None and plan["fits"], recompute_layers(plan)
    (True, set())
    >>> tight = build_search_config({"memory_limit_gb": 1.0, "batch_size": 2}).resolved()
    >>> sorted(recompute_layers(plan_for_run(tight, torch.device("cpu"), "off", "naive")))[:3]
    [0, 1, 2]
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from archtools.errors import ArchtoolsError
from archtools.flops.memplan import USABLE, plan_memory
from archtools.search.config import SearchConfig


def device_memory_bytes(cfg: SearchConfig, device: torch.device) -> int | None:
    """The memory a plan may use: ``memory_limit_gb``, else a CUDA device's, else None."""
    if cfg.memory_limit_gb is not None:
        return int(cfg.memory_limit_gb * 2**30)
    if device.type == "cuda":
        return int(torch.cuda.get_device_properties(device).total_memory)
    return None


def plan_for_run(
    cfg: SearchConfig, device: torch.device, amp: str, impl: str
) -> dict[str, Any] | None:
    """``run.json``'s ``memory_plan`` of a search; raises when the batch cannot fit.

    Args:
        cfg: the resolved search config.
        device: the run's device.
        amp: the resolved AMP mode (``off``, ``bf16``, ``fp16``).
        impl: the implementation :func:`archtools.nn.backend.choose_impl` chose.

    Returns:
        None without a memory to plan for; the plan's dict (``recompute`` lists the layers to
        recompute) for the naive implementation; a note for the fused one.

    Raises:
        ArchtoolsError: the batch does not fit even with every layer recomputed.
    """
    limit = device_memory_bytes(cfg, device)
    if limit is None:
        return None
    space = cfg.space()
    if impl != "naive":
        fused = fused_memory(cfg.height, cfg.width, cfg.batch_size, keypoints=cfg.keypoints,
                             allowed=space.allowed, fusions=space.fusions, amp=amp,
                             activations=cfg.activations, device_bytes=limit,
                             device=device)  # fmt: skip
        if fused["modelled"] and not fused["fits"]:
            raise ArchtoolsError(
                f"batch {cfg.batch_size} does not fit: the fused step needs about "
                f"{fused['total_bytes'] / 2**30:.2f} GiB, more than {fused['usable']:.0%} of "
                f"{limit / 2**30:.2f} GiB (measured at batches {fused['measured_batches']}; "
                "lower batch_size, or activations: all keeps only each layer's input)",
                where="batch_size",
            )
        return fused
    plan = plan_memory(
        cfg.height, cfg.width, cfg.batch_size, device_bytes=limit, keypoints=cfg.keypoints,
        allowed=space.allowed, fusions=space.fusions, amp=amp,
    )  # fmt: skip
    plan.check_fits()
    return {"modelled": True, "fits": plan.fits, **plan.as_dict()}


FUSED_PROBE_BATCHES = (2, 3)
"""The batches :func:`fused_saved_bytes` measures at (a batch of one leaves the deepest
layers' batch norm one value per channel at small inputs)."""


def fused_saved_bytes(
    height: int,
    width: int,
    batches: Sequence[int] = FUSED_PROBE_BATCHES,
    *,
    keypoints: int = 9,
    allowed: Sequence[int] | None = None,
    fusions: Sequence[int] | None = None,
    amp: str = "off",
    activations: str = "lean",
    device: torch.device | str = "cpu",
) -> dict[int, int]:
    """What the fused supernet keeps for its backward pass, counted: bytes per batch.

    A real training forward pass (and the task loss) of the fused supernet at each batch,
    on ``device``, under a ``saved_tensors_hooks`` pack hook: the unique storages handed to
    it, parameters and buffers left out. The hook sees what the fused path's custom autograd
    functions keep (``ctx.save_for_backward``: the lean path's raw convolution outputs,
    batch statistics, pooled vectors, a recomputed chunk's input) as well as the autograd
    ops around them. It cannot see tensors a function keeps as ``ctx`` attributes: the lean
    path keeps only its chunks' Squeeze-Excite index tensors that way (a few hundred
    integers per chunk, cached and shared across steps, not growing with the batch).
    The random draws are taken from a forked generator.
    """
    from archtools.nn.backend import choose_impl
    from archtools.nn.supernet import Supernet
    from archtools.search.objective import heatmap_loss
    from archtools.space import SearchSpace

    dev = torch.device(device)
    given = {k: tuple(v) for k, v in (("allowed", allowed), ("fusions", fusions)) if v}
    space = SearchSpace(**given) if given else None  # what is not given: the whole space's
    choice = choose_impl(dev, torch.float32, "fused", activations)
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(amp)
    out_bytes: dict[int, int] = {}
    with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []):
        sn = Supernet(keypoints, space, impl=choice, activations=activations).to(dev).train()
        own = {t.untyped_storage().data_ptr() for t in (*sn.parameters(), *sn.buffers())}
        seen: dict[int, int] = {}

        def pack(t: torch.Tensor) -> torch.Tensor:
            st = t.untyped_storage()
            if st.data_ptr() not in own:
                seen[st.data_ptr()] = st.nbytes()
            return t

        cast = dtype or torch.bfloat16
        for b in batches:
            seen.clear()
            x = torch.randn(b, 3, height, width, device=dev)
            with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
                with torch.autocast(dev.type, dtype=cast, enabled=dtype is not None):
                    out = sn(x)
                target = torch.rand(out.shape, device=dev)
                loss = heatmap_loss(out, target, torch.ones(out.shape[:2], device=dev))
            out_bytes[b] = sum(seen.values())
            del out, loss, target, x
    return out_bytes


COUNTED_MODES = ("lean", "none")
"""The fused ``activations`` modes whose kept tensors :func:`fused_memory` counts."""


def fused_memory(
    height: int,
    width: int,
    batch: int,
    *,
    keypoints: int = 9,
    allowed: Sequence[int] | None = None,
    fusions: Sequence[int] | None = None,
    amp: str = "off",
    activations: str = "lean",
    device_bytes: int | None = None,
    usable: float = USABLE,
    device: torch.device | str = "cpu",
) -> dict[str, Any]:
    """The fused supernet's step memory at ``batch``: the state of the analytic model (the
    same parameters as the naive one) plus its kept tensors, counted at two small batches
    (:func:`fused_saved_bytes`, on ``device``: the fused path keeps other tensors on a GPU
    than the CPU's lean path) and extended linearly (what a step keeps grows with the batch;
    the rest is fixed).
    """
    from archtools.flops.memory import memory_dict, training_memory

    if activations not in COUNTED_MODES:
        return {"modelled": False, "impl": "fused", "activations": activations,
                "device_bytes": device_bytes, "fits": True, "recompute": [],
                "why": f"activations {activations} runs layers under torch.utils.checkpoint, "
                       "whose own saved-tensor hooks hold what they keep: not counted "
                       f"(counted: {', '.join(COUNTED_MODES)})"}  # fmt: skip
    counted = fused_saved_bytes(height, width, keypoints=keypoints, allowed=allowed,
                                fusions=fusions, amp=amp, activations=activations,
                                device=device)  # fmt: skip
    (b1, s1), (b2, s2) = sorted(counted.items())[:2]
    per_sample = (s2 - s1) / (b2 - b1)
    saved = round(s1 + per_sample * (batch - b1))
    naive = memory_dict(training_memory(height, width, batch, keypoints=keypoints,
                                        allowed=allowed, fusions=fusions, amp=amp))  # fmt: skip
    state = naive["total_bytes"] - naive["saved_activation_bytes"]
    total = state + saved
    return {
        "modelled": True, "impl": "fused", "method": "counted", "activations": activations,
        "measured_batches": list(counted), "measured_saved_bytes": list(counted.values()),
        "per_sample_bytes": int(per_sample), "saved_activation_bytes": saved,
        "state_bytes": state, "total_bytes": total, "device_bytes": device_bytes,
        "usable": usable, "recompute": [],
        "fits": device_bytes is None or total <= usable * device_bytes,
    }  # fmt: skip


def recompute_layers(plan: dict[str, Any] | None) -> set[int]:
    """The searchable layers a plan recomputes (its ``recompute`` names ``layerN``)."""
    if not plan or not plan.get("modelled"):
        return set()
    return {int(n.removeprefix("layer")) for n in plan["recompute"] if n.startswith("layer")}
