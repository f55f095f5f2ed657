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
  :mod:`archtools.nn.fused.kernels`, timed separately by kind as ``native_<kind>``). The self
  times come from the profiler's raw events (:func:`self_times`), the numbers
  ``key_averages()`` gives, without building its Python event objects: for a naive supernet
  step (130,000 events) 0.6 s instead of about 9 s (AVX-512 EPYC, this round).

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


def self_times(prof: Any) -> dict[str, float]:
    """Self CPU time (microseconds) per op name of a finished ``torch.profiler.profile``.

    What ``{e.key: e.self_cpu_time_total for e in prof.key_averages()}`` gives (a test checks
    it), computed from the raw events: per thread, the synchronous CPU events sorted by start
    (longer first), each one's children are the events nested in it, and its self time is its
    duration less its children's, as ``torch.autograd.profiler_util.EventList`` nests them.
    """
    from torch.autograd import DeviceType
    from torch.autograd.profiler_util import _filter_name  # the names its event list leaves out

    per_thread: dict[int, list[tuple[int, int, str]]] = {}
    for e in prof.profiler.kineto_results.events():
        name = e.name()
        if (_filter_name(name) or e.is_async() or e.device_type() != DeviceType.CPU
                or e.start_thread_id() != e.end_thread_id() or e.is_hidden_event()):  # fmt: skip
            continue
        per_thread.setdefault(e.start_thread_id(), []).append((e.start_ns(), e.end_ns(), name))
    out: dict[str, float] = {}
    for events in per_thread.values():
        events.sort(key=lambda t: (t[0], -t[1]))
        stack: list[list[Any]] = []  # [end, name, self ns]

        def close(item: list[Any]) -> None:
            out[item[1]] = out.get(item[1], 0.0) + item[2] / 1000.0

        for start, end, name in events:
            while stack and (start >= stack[-1][0] or end > stack[-1][0]):
                close(stack.pop())
            if stack:
                stack[-1][2] -= end - start
            stack.append([end, name, end - start])
        while stack:
            close(stack.pop())
    return out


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
    for name, us in self_times(prof).items():
        if name.startswith("aten::"):
            out[lookup.get(name, "other_ops")] += us / 1e6
    for kind, seconds in after.items():
        out[f"native_{kind}"] = seconds - before.get(kind, 0.0)
    out["other"] = max(0.0, wall - sum(out.values()))
    out["wall"] = wall
    return out
