"""Where a training step's time and memory go: op classes and the peak of live tensors.

Used by ``archtools bench supernet`` (one extra, untimed step per implementation, after the
timed ones):

- :func:`live_peak_bytes` runs a step under a ``TorchDispatchMode`` that adds up the bytes of
  every tensor storage created by an op and subtracts them when the last tensor holding that
  storage dies: the peak of memory held in tensors, without the allocator's slack (RSS also
  counts freed memory that malloc keeps, fragmentation and library workspaces);
- :func:`op_breakdown` runs a step under ``torch.profiler`` and sums the self time of each op
  into classes (:data:`OP_CLASSES`): convolutions and matrix products (the arithmetic),
  batch-norm / SiLU / elementwise passes, copies, and the rest of the step's wall time
  (Python, autograd bookkeeping, and native kernels called outside aten, such as
  :mod:`archtools.nn.fused.kernels`, timed separately by kind as ``native_<kind>``).

Example:
    >>> import torch
    >>> lin = torch.nn.Linear(8, 8)
    >>> x = torch.randn(4, 8)
    >>> live_peak_bytes(lambda: lin(x).sum().backward()) >= 4 * 8 * 4
    True
    >>> parts = op_breakdown(lambda: lin(x).sum().backward())
    >>> parts["conv_gemm"] > 0 and parts["wall"] >= parts["conv_gemm"]
    True
"""

from __future__ import annotations

import time
import weakref
from collections.abc import Callable
from typing import Any

OP_CLASSES: dict[str, tuple[str, ...]] = {
    "conv_gemm": (
        "aten::mm", "aten::addmm", "aten::addmm_", "aten::bmm", "aten::baddbmm",
        "aten::mkldnn_convolution", "aten::convolution_backward", "aten::_convolution",
        "aten::convolution_backward_overrideable",
    ),
    "elementwise": (
        "aten::native_batch_norm", "aten::native_batch_norm_backward", "aten::silu",
        "aten::silu_", "aten::silu_backward", "aten::addcmul", "aten::mul", "aten::mul_",
        "aten::add", "aten::add_", "aten::sum", "aten::mean", "aten::sigmoid",
        "aten::sigmoid_backward", "aten::div", "aten::sub", "aten::neg", "aten::rsqrt",
        "aten::var_mean", "aten::mse_loss", "aten::mse_loss_backward", "aten::pow",
        "aten::upsample_bilinear2d", "aten::upsample_bilinear2d_backward",
        "aten::threshold_backward",
        "aten::_adaptive_avg_pool2d", "aten::_adaptive_avg_pool2d_backward", "aten::softmax",
        "aten::_softmax", "aten::_softmax_backward_data", "aten::relu", "aten::addcdiv",
    ),
    "copies": (
        "aten::cat", "aten::copy_", "aten::clone", "aten::fill_", "aten::zero_",
        "aten::index_select", "aten::index_add_", "aten::constant_pad_nd", "aten::_to_copy",
    ),
}  # fmt: skip
"""Self-time classes of aten ops; anything else counts as ``other_ops``."""


def live_peak_bytes(step: Callable[[], Any]) -> int:
    """Peak bytes held in tensors created during ``step()`` (CPU tensors only)."""
    import torch
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils._pytree import tree_flatten

    sizes: dict[int, int] = {}
    holders: dict[int, int] = {}
    state = {"cur": 0, "peak": 0}

    def release(ptr: int) -> None:
        holders[ptr] -= 1
        if holders[ptr] == 0:
            state["cur"] -= sizes.pop(ptr)
            del holders[ptr]

    class Tracker(TorchDispatchMode):
        def __torch_dispatch__(
            self, func: Any, types: Any, args: Any = (), kwargs: Any = None
        ) -> Any:
            out = func(*args, **(kwargs or {}))
            for t in tree_flatten(out)[0]:
                if not isinstance(t, torch.Tensor) or t.device.type != "cpu":
                    continue
                storage = t.untyped_storage()
                ptr = storage.data_ptr()
                if ptr == 0:
                    continue
                if ptr not in sizes:
                    sizes[ptr], holders[ptr] = storage.nbytes(), 0
                    state["cur"] += sizes[ptr]
                    state["peak"] = max(state["peak"], state["cur"])
                holders[ptr] += 1
                weakref.finalize(t, release, ptr)
            return out

    with Tracker():
        step()
    return state["peak"]


def op_breakdown(
    step: Callable[[], Any], native: Callable[[], dict[str, float]] | None = None
) -> dict[str, float]:
    """Seconds of one ``step()`` by op class (profiler self times) and the rest of its wall time.

    Args:
        step: the training step.
        native: returns the seconds spent so far in native (non-aten) kernels, by kind; their
            increase over the step is reported as ``native_<kind>`` and taken out of ``other``.

    Returns:
        ``conv_gemm``, ``elementwise``, ``copies``, ``other_ops``, ``native_<kind>``, ``other``
        (wall time not inside any aten op: Python, autograd, thread hand-offs) and ``wall``.
    """
    from torch.profiler import ProfilerActivity, profile

    before = native() if native is not None else {}
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        step()
    wall = time.perf_counter() - t0
    after = native() if native is not None else {}
    out = {k: 0.0 for k in (*OP_CLASSES, "other_ops")}
    lookup = {name: cls for cls, names in OP_CLASSES.items() for name in names}
    for ev in prof.key_averages():
        if not ev.key.startswith("aten::"):
            continue
        out[lookup.get(ev.key, "other_ops")] += ev.self_cpu_time_total / 1e6
    for kind, seconds in after.items():
        out[f"native_{kind}"] = seconds - before.get(kind, 0.0)
    out["other"] = max(0.0, wall - sum(out.values()))
    out["wall"] = wall
    return out
