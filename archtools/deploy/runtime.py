"""Latency backends and the timing protocol (batch 1, fixed threads, warm-up, repeats).

A backend turns a module and its inputs into a zero-argument runner: ``onnxruntime`` (the
module exported to ONNX, run by an ``InferenceSession`` with ``intra_op_num_threads`` =
threads, graph optimisations on), ``torch`` (eager, ``inference_mode``) and ``torch-compile``
(``torch.compile``, inductor). :func:`time_runs` follows the field's protocol: warm-up runs, then
timed runs until a count or a time limit (whichever first, at least ``min_runs``), reported as
median / p90 / mean / std.

On a CUDA device (``device="cuda"``, the torch backends) every run is bracketed by two CUDA
events and waits for the second (batch-1 latency, not throughput: one run never overlaps the
next), and the ``cuda`` clock reports the events' elapsed time, the GPU's own account of the
run; ``wall`` is still the host's elapsed time of the same synchronised runs. The CPU has no
timing events (torch: "cpu backend doesn't support events"), so ``time_runs`` takes the event
maker as an argument (:func:`cuda_event`) and the tests drive the same loop with a CPU
stand-in.

Example:
    >>> t = time_runs(lambda: sum(range(100)), warmup=1, min_runs=5, max_runs=20, max_seconds=0.1)
    >>> 5 <= t.count <= 20 and t.median_ms >= 0
    True
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import logging
import re
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from archtools.errors import ArchtoolsError, unknown_name
from archtools.flops.latency_table import Entry

BACKENDS: tuple[str, ...] = ("onnxruntime", "torch", "torch-compile")
DEVICES: tuple[str, ...] = ("cpu", "cuda")
"""Where the torch backends run (``onnxruntime`` runs on the CPU: the registry's build has only
its ``CPUExecutionProvider``)."""
EXPORTERS: tuple[str, ...] = ("auto", "dynamo", "torchscript")
DEFAULT_OPSET = 18
TIMING_EXPORTER = "torchscript"
"""The exporter the latency commands use for the parts they time: the TorchScript-based one
exports a block in ~0.3 s where dynamo takes ~2 s (measured here); after ONNX Runtime's graph
optimisations both give the same kernels."""


def onnxruntime_installed() -> bool:
    """Whether onnxruntime (and onnx) can be imported."""
    return all(importlib.util.find_spec(m) is not None for m in ("onnx", "onnxruntime"))


def check_backend(name: str) -> str:
    """Validate a backend name and that what it needs is installed."""
    if name not in BACKENDS:
        raise unknown_name("backend", name, BACKENDS, where="--backend")
    if name == "onnxruntime" and not onnxruntime_installed():
        raise ArchtoolsError(
            "onnxruntime is not installed (pip install -e '.[deploy]'); or use --backend torch",
            where="--backend",
        )
    return name


def check_device(device: str, backend: str) -> str:
    """Validate a device (``cpu``, ``cuda`` or ``cuda:N``) for a backend.

    Raises:
        ArchtoolsError: an unknown device, CUDA where there is none, or ONNX Runtime on CUDA.
    """
    kind = device.split(":", 1)[0]
    if kind not in DEVICES or (kind == "cpu" and device != "cpu"):
        raise unknown_name("device", device, DEVICES, where="--device")
    if kind == "cuda":
        if backend == "onnxruntime":
            raise ArchtoolsError(
                "onnxruntime runs on the CPU here (its CPU build); time CUDA with --backend "
                "torch or torch-compile", where="--device",
            )  # fmt: skip
        if not torch.cuda.is_available():
            built = f"CUDA {torch.version.cuda}" if torch.version.cuda else "the CPU"
            raise ArchtoolsError(
                f"CUDA is not available (torch {torch.__version__}, built for {built}); use "
                "--device cpu", where="--device",
            )  # fmt: skip
    return device


def default_backend() -> str:
    """``onnxruntime`` where installed, else ``torch``."""
    return "onnxruntime" if onnxruntime_installed() else "torch"


@contextlib.contextmanager
def quiet_export() -> Iterator[None]:
    """Silence the exporters' warnings and log lines (torchvision ops missing, deprecations)."""
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        log.setLevel(level)


def _dynamic(names: list[str], batch_dim: bool) -> dict[str, dict[int, str]] | None:
    return {n: {0: "batch"} for n in names} if batch_dim else None


def onnx_bytes(
    module: nn.Module,
    inputs: tuple[Tensor, ...],
    *,
    exporter: str = "auto",
    opset: int = DEFAULT_OPSET,
    input_names: list[str] | None = None,
    output_names: list[str] | None = None,
    dynamic_batch: bool = False,
) -> tuple[bytes, str, str | None]:
    """Export ``module`` to a serialised ONNX model.

    ``auto`` tries ``torch.onnx.export(dynamo=True)`` and falls back to the TorchScript-based
    exporter when it fails.

    Returns:
        (model bytes, the exporter that produced them, why dynamo was left for ``auto``'s fallback
        or None).

    Raises:
        Exception: whatever the exporter raised (``auto``: the fallback's error).
    """
    if exporter not in EXPORTERS:
        raise unknown_name("exporter", exporter, EXPORTERS, where="--exporter")
    ins = input_names or [f"input{i}" for i in range(len(inputs))]
    outs = output_names or ["output"]
    module.eval()
    fallback: str | None = None
    if exporter in ("auto", "dynamo"):
        try:
            with quiet_export():
                shapes = None
                if dynamic_batch:
                    batch = torch.export.Dim("batch", min=1)
                    shapes = tuple({0: batch} for _ in inputs)
                prog = torch.onnx.export(
                    module, inputs, dynamo=True, opset_version=opset, verbose=False,
                    input_names=ins, output_names=outs, dynamic_shapes=shapes,
                )  # fmt: skip
            assert prog is not None
            return prog.model_proto.SerializeToString(), "dynamo", None
        except Exception as exc:
            if exporter == "dynamo":
                raise
            fallback = first_line(exc)
    buf = io.BytesIO()
    with quiet_export():
        torch.onnx.export(
            module, inputs, buf,  # type: ignore[arg-type]
            dynamo=False, opset_version=min(opset, 20), input_names=ins,
            output_names=outs, dynamic_axes=_dynamic(ins + outs, dynamic_batch),
        )  # fmt: skip
    return buf.getvalue(), "torchscript", fallback


def first_line(exc: BaseException) -> str:
    """An exception as one short line (its class where it has no message)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).strip()  # no terminal colours
    line = text.splitlines()[0] if text else type(exc).__name__
    return line if len(line) <= 300 else line[:297] + "..."


def ort_session(model: bytes, threads: int = 1, profile_prefix: str | None = None) -> Any:
    """An ONNX Runtime CPU session with ``threads`` intra-op threads, sequential, optimised.

    ``profile_prefix``: with it, ONNX Runtime's profiler is on and writes its JSON there
    (``session.end_profiling()`` returns the file).
    """
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    if profile_prefix is not None:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    return ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])


def ort_run(session: Any, inputs: tuple[Tensor, ...] | tuple[np.ndarray, ...]) -> list[Any]:
    """Run a session on inputs given in the order of its inputs."""
    feed = {
        i.name: (x.numpy() if isinstance(x, Tensor) else x)
        for i, x in zip(session.get_inputs(), inputs, strict=True)
    }
    return list(session.run(None, feed))


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with ``torch.set_num_threads(n)``, restored afterwards."""
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def make_runner(
    module: nn.Module,
    inputs: tuple[Tensor, ...],
    backend: str,
    threads: int = 1,
    exporter: str = TIMING_EXPORTER,
    device: str = "cpu",
) -> Callable[[], Any]:
    """A zero-argument callable that runs ``module`` on ``inputs`` once on ``backend``.

    The torch backends run under :func:`torch_threads` only while called; the caller sets the
    threads around the timing (see :func:`time_runs`' use in :mod:`archtools.deploy.latency`).
    ``device``: where the torch backends run (module and inputs are moved there).
    """
    check_backend(backend)
    check_device(device, backend)
    module.eval()
    if backend == "onnxruntime":
        model, _, _ = onnx_bytes(module, inputs, exporter=exporter)
        sess = ort_session(model, threads)
        feed = {i.name: x.numpy() for i, x in zip(sess.get_inputs(), inputs, strict=True)}
        return lambda: sess.run(None, feed)
    if device != "cpu":
        module = module.to(device)
        inputs = tuple(x.to(device) for x in inputs)
    fn: Callable[..., Any] = module
    if backend == "torch-compile":
        fn = torch.compile(module, dynamic=False)

    def run() -> Any:
        with torch.inference_mode():
            return fn(*inputs)

    return run


@dataclass(frozen=True)
class Timing:
    """Timed runs of one thing (milliseconds).

    Attributes:
        count: timed runs (warm-up not counted).
        median_ms, p90_ms, mean_ms, std_ms, min_ms: their statistics, on ``clock``.
        seconds: wall time of the timed runs.
        clock: ``wall``, ``cpu`` (:data:`CLOCKS`) or ``cuda`` (CUDA events, :func:`time_runs`).
        wall_median_ms, cpu_median_ms: the median on both clocks (each run is timed on both).
    """

    count: int
    median_ms: float
    p90_ms: float
    mean_ms: float
    std_ms: float
    min_ms: float
    seconds: float
    clock: str = "wall"
    wall_median_ms: float = float("nan")
    cpu_median_ms: float = float("nan")

    def entry(self) -> Entry:
        """As a latency-table entry."""
        return Entry(self.count, self.mean_ms, self.std_ms, self.median_ms)

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON (rounded to 0.1 us)."""
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


CLOCKS: dict[str, Callable[[], int]] = {"wall": time.perf_counter_ns, "cpu": time.thread_time_ns}
"""``wall``: elapsed time (what a user waits); ``cpu``: the calling thread's CPU time, which
leaves out the time the thread was preempted (on a loaded machine). With one intra-op thread
both backends compute on the calling thread, so ``cpu`` is their compute time."""


DEVICE_CLOCK = "cuda"
"""The clock of CUDA events: each run's GPU time between an event recorded before it and one
after, waited for."""
TIMING_CLOCKS: tuple[str, ...] = (*CLOCKS, DEVICE_CLOCK)


def cuda_event() -> Any:
    """A timing CUDA event (``torch.cuda.Event(enable_timing=True)``): the event maker of the
    ``cuda`` clock."""
    return torch.cuda.Event(enable_timing=True)


def time_runs(
    fn: Callable[[], Any],
    warmup: int = 3,
    min_runs: int = 5,
    max_runs: int = 200,
    max_seconds: float = 2.0,
    clock: str = "wall",
    event: Callable[[], Any] | None = None,
) -> Timing:
    """Time ``fn``: ``warmup`` runs, then until ``max_runs`` or ``max_seconds`` (>= min_runs).

    The limit is on elapsed time whatever ``clock`` each run is timed with. With the ``cuda``
    clock, or whenever ``event`` is given, ``event()`` makes the events (default
    :func:`cuda_event`; anything with ``record()``, ``synchronize()`` and
    ``elapsed_time(end)`` in ms): each warm-up and timed run ends by waiting for an event
    recorded after it (so ``wall`` on a GPU is the host's time of finished runs, not of their
    launch), and on the ``cuda`` clock a timed run's figure is ``start.elapsed_time(end)``.
    """
    if clock not in TIMING_CLOCKS:
        raise unknown_name("clock", clock, TIMING_CLOCKS, where="--clock")
    if min_runs < 1 or max_runs < min_runs or warmup < 0 or max_seconds <= 0:
        raise ArchtoolsError(
            f"timing needs 1 <= min_runs <= max_runs, warmup >= 0, a positive time limit "
            f"(got min {min_runs}, max {max_runs}, warmup {warmup}, {max_seconds} s)"
        )
    on_device = clock == DEVICE_CLOCK
    make = (event or cuda_event) if on_device or event is not None else None
    for _ in range(warmup):
        fn()
        if make is not None:
            done = make()
            done.record()
            done.synchronize()
    walls: list[int] = []
    cpus: list[int] = []
    devs: list[float] = []
    wall, cpu = CLOCKS["wall"], CLOCKS["cpu"]
    start = time.perf_counter_ns()
    limit = start + int(max_seconds * 1e9)
    while len(walls) < max_runs and (len(walls) < min_runs or time.perf_counter_ns() < limit):
        if make is None:
            w0, c0 = wall(), cpu()
            fn()
            c1, w1 = cpu(), wall()
        else:
            e0, e1 = make(), make()
            w0, c0 = wall(), cpu()
            e0.record()
            fn()
            e1.record()
            e1.synchronize()
            c1, w1 = cpu(), wall()
            devs.append(float(e0.elapsed_time(e1)))
        walls.append(w1 - w0)
        cpus.append(c1 - c0)
    both = {k: np.asarray(v, dtype=np.float64) / 1e6 for k, v in (("wall", walls), ("cpu", cpus))}
    a = np.asarray(devs, dtype=np.float64) if on_device else both[clock]
    return Timing(
        len(a), float(np.median(a)), float(np.percentile(a, 90)), float(a.mean()),
        float(a.std(ddof=1)) if len(a) > 1 else 0.0, float(a.min()),
        (time.perf_counter_ns() - start) / 1e9, clock, float(np.median(both["wall"])),
        float(np.median(both["cpu"])),
    )  # fmt: skip


def onnx_heatmap_fn(
    net: nn.Module, height: int, width: int, threads: int = 1
) -> Callable[[np.ndarray], np.ndarray]:
    """``net`` exported to ONNX (dynamic batch) and run by ONNX Runtime, as a heatmap function.

    ``images (N, 3, H, W) float32 numpy -> heatmaps (N, K, h, w) numpy``, the signature of
    :func:`archtools.pose.model.heatmap_fn`, so evaluation runs on the deployed runtime.

    Example:
        >>> from archtools.nn import build_network
        >>> from archtools.space import Arch
        >>> net = build_network(Arch((1 << 18,) * 16, 0), keypoints=9).eval()
        >>> fn = onnx_heatmap_fn(net, 32, 32)
        >>> fn(np.zeros((3, 3, 32, 32), np.float32)).shape
        (3, 9, 8, 8)
    """
    check_backend("onnxruntime")
    x = torch.zeros(1, 3, height, width)
    model, _, _ = onnx_bytes(net.cpu().eval(), (x,), exporter=TIMING_EXPORTER,
                             input_names=["image"], output_names=["heatmaps"],
                             dynamic_batch=True)  # fmt: skip
    sess = ort_session(model, threads)

    def fn(images: np.ndarray) -> np.ndarray:
        out = sess.run(None, {"image": np.ascontiguousarray(images, dtype=np.float32)})
        return np.asarray(out[0])

    return fn
