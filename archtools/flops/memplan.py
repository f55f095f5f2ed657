"""A memory plan for a training step: the cheapest recomputation that fits a device.

:func:`plan_memory` takes the analytic figures of :mod:`archtools.flops.memory` and a device's
memory and picks which layers to recompute (activation checkpointing of whole layers): none
where everything fits; otherwise the layers that save the most, largest first, until the
estimate fits. A recomputed layer keeps only its input between the passes; during the backward
pass it holds its saved tensors again, one recomputed layer at a time, so the estimate adds the
largest of those. :meth:`MemoryPlan.check_fits` refuses a batch that cannot fit even with every
layer recomputed, with the estimate in the message.

The estimate covers parameters, gradients, AdamW's state, buffers and saved activations (of
the naive implementation: the fused one's are counted, not modelled, by
:func:`archtools.search.memory.fused_memory`); the backward pass's transient
gradient buffers, library workspaces and the allocator's slack are not in it, so a plan fits
when the estimate is at most ``usable`` (default 0.9) of the device's memory.

Example:
    >>> p = plan_memory(512, 512, 16, device_bytes=80 * 10**9)
    >>> p.fits, p.recompute[:3], round(p.total_bytes / GIB, 1)
    (True, ('layer0', 'layer1', 'layer2'), 65.8)
    >>> plan_memory(512, 512, 16, device_bytes=80 * 10**9, amp="bf16").recompute
    ()
    >>> plan_memory(64, 64, 2, device_bytes=2**40).recompute
    ()
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from archtools.errors import ArchtoolsError
from archtools.flops.memory import (
    TrainingMemory,
    activation_bytes,
    memory_dict,
    training_memory,
)
from archtools.space.arch import Arch

USABLE = 0.9
"""Share of the device's memory a plan may fill (the rest: transient buffers, allocator)."""
GIB = 2**30


@dataclass(frozen=True)
class MemoryPlan:
    """What a training step will hold, and which layers it recomputes.

    Attributes:
        memory: the analytic figures without recomputation.
        device_bytes: the device's memory (None: no device given, nothing recomputed).
        usable: the share of it a plan may fill.
        recompute: names of the recomputed layers, largest first.
        saved_bytes: saved activations held between the passes under the plan.
        recompute_peak_bytes: the largest recomputed layer's saved tensors (held again in the
            backward pass).
    """

    memory: TrainingMemory
    device_bytes: int | None
    usable: float
    recompute: tuple[str, ...]
    saved_bytes: int
    recompute_peak_bytes: int

    @property
    def total_bytes(self) -> int:
        """Estimated peak: state + saved activations + one recomputed layer."""
        return self.memory.state_bytes + self.saved_bytes + self.recompute_peak_bytes

    @property
    def fits(self) -> bool:
        """True when the estimate is within the usable memory (or no device was given)."""
        return self.device_bytes is None or self.total_bytes <= self.usable * self.device_bytes

    def check_fits(self) -> None:
        """Refuse a step that cannot fit.

        Raises:
            ArchtoolsError: with the estimate, the device's memory and the largest batch that
                fits (if any).
        """
        if self.fits:
            return
        assert self.device_bytes is not None
        m = self.memory
        best = largest_batch(m, self.device_bytes, self.usable)
        hint = f"batch {best} fits" if best else "no batch fits"
        raise ArchtoolsError(
            f"batch {m.batch} at {m.height}x{m.width} (amp {m.amp}) needs about "
            f"{self.total_bytes / GIB:.1f} GiB even recomputing every layer (state "
            f"{m.state_bytes / GIB:.1f} GiB, saved activations {self.saved_bytes / GIB:.1f} GiB, "
            f"recomputation {self.recompute_peak_bytes / GIB:.1f} GiB); the device has "
            f"{self.device_bytes / GIB:.1f} GiB ({self.usable:.0%} usable): {hint}",
            where="--batch-size",
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: the analytic figures, the plan and its estimate (bytes)."""
        return {
            **memory_dict(self.memory),
            "device_bytes": self.device_bytes,
            "usable": self.usable,
            "recompute": list(self.recompute),
            "planned_saved_bytes": self.saved_bytes,
            "recompute_peak_bytes": self.recompute_peak_bytes,
            "planned_total_bytes": self.total_bytes,
            "fits": self.fits,
        }


def _plan(m: TrainingMemory, recompute: Sequence[str]) -> tuple[int, int]:
    """(saved bytes held, recomputation peak) with ``recompute``'s layers recomputed."""
    held, peak = 0, 0
    b = activation_bytes(m.amp)
    for part in m.parts:
        saved = part.saved_bytes(m.batch, m.amp)
        if part.name in recompute:
            kept = m.batch * part.input_elems * b
            held += kept
            peak = max(peak, saved - kept)
        else:
            held += saved
    return held, peak


def choose_recompute(
    m: TrainingMemory, device_bytes: int | None, usable: float = USABLE
) -> tuple[str, ...]:
    """The fewest largest layers to recompute for the estimate to fit (all 16 if none does)."""
    if device_bytes is None:
        return ()
    limit = usable * device_bytes
    sizes = m.part_bytes()
    order = sorted((p.name for p in m.parts if p.name.startswith("layer")), key=lambda n: -sizes[n])
    chosen: list[str] = []
    for name in [None, *order]:
        if name is not None:
            chosen.append(name)
        held, peak = _plan(m, chosen)
        if m.state_bytes + held + peak <= limit:
            break
    return tuple(chosen)


def largest_batch(m: TrainingMemory, device_bytes: int, usable: float = USABLE) -> int:
    """The largest batch (0 if none) that fits with every layer recomputed."""
    everything = tuple(p.name for p in m.parts if p.name.startswith("layer"))

    def fits(batch: int) -> bool:
        mb = _with_batch(m, batch)
        held, peak = _plan(mb, everything)
        return mb.state_bytes + held + peak <= usable * device_bytes

    if not fits(1):
        return 0
    lo, hi = 1, 2
    while fits(hi):
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return lo


def _with_batch(m: TrainingMemory, batch: int) -> TrainingMemory:
    from dataclasses import replace

    return replace(m, batch=batch)


def plan_memory(
    height: int,
    width: int,
    batch: int,
    *,
    device_bytes: int | None = None,
    keypoints: int = 9,
    arch: Arch | None = None,
    allowed: Sequence[int] | None = None,
    fusions: Sequence[int] | None = None,
    amp: str = "off",
    impl: str = "naive",
    usable: float = USABLE,
) -> MemoryPlan:
    """The memory plan of a training step (see the module docstring).

    Args:
        height: input height.
        width: input width.
        batch: images per step (per process).
        device_bytes: the device's memory; None plans no recomputation.
        keypoints: heatmaps K.
        arch: a discrete network; None for the supernet.
        allowed: the supernet's candidate masks (default all).
        fusions: the supernet's fusion indices (default all).
        amp: ``off``, ``bf16`` or ``fp16``.
        impl: ``naive`` (modelled); ``fused`` is refused (not modelled).
        usable: share of ``device_bytes`` the plan may fill.

    Raises:
        ArchtoolsError: for ``impl`` other than naive, or bad arguments.
    """
    if impl != "naive":
        raise ArchtoolsError(
            f"the memory model covers the naive implementation only, got impl {impl!r} (the "
            "fused supernet's kept tensors are counted instead: "
            "archtools.search.memory.fused_memory, archtools memory --supernet --impl fused)",
            where="--impl",
        )
    if not 0 < usable <= 1:
        raise ArchtoolsError(f"usable must be in (0, 1], got {usable}")
    m = training_memory(
        height, width, batch, keypoints=keypoints, arch=arch, allowed=allowed,
        fusions=fusions, amp=amp,
    )  # fmt: skip
    chosen = choose_recompute(m, device_bytes, usable)
    held, peak = _plan(m, chosen)
    return MemoryPlan(m, device_bytes, usable, chosen, held, peak)
