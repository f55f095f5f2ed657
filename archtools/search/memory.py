"""The run's memory plan: what a search step will hold on its device, decided before step 1.

The analytic model (:mod:`archtools.flops.memplan`) covers the naive supernet; the search asks
it for a plan when it knows the memory it may use: ``memory_limit_gb`` in the config, else the
CUDA device's total memory (on the CPU without the key no plan is made: the operating system's
memory is shared and swaps). The plan recomputes nothing where the step fits, only the layers
that save the most where it does not, and a batch that cannot fit even with every layer
recomputed is refused here, before the first step, with the estimate in the message. The fused
implementation's saved tensors are not modelled: its run records that instead of a guess.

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

from typing import Any

import torch

from archtools.flops.memplan import plan_memory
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
    if impl != "naive":
        return {"modelled": False, "device_bytes": limit,
                "why": "the memory model covers the naive implementation only"}  # fmt: skip
    space = cfg.space()
    plan = plan_memory(
        cfg.height, cfg.width, cfg.batch_size, device_bytes=limit, keypoints=cfg.keypoints,
        allowed=space.allowed, fusions=space.fusions, amp=amp,
    )  # fmt: skip
    plan.check_fits()
    return {"modelled": True, "fits": plan.fits, **plan.as_dict()}


def recompute_layers(plan: dict[str, Any] | None) -> set[int]:
    """The searchable layers a plan recomputes (its ``recompute`` names ``layerN``)."""
    if not plan or not plan.get("modelled"):
        return set()
    return {int(n.removeprefix("layer")) for n in plan["recompute"] if n.startswith("layer")}
