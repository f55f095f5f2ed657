"""Measured latency of a spec's network on a backend, per part, against a latency table.

:func:`measure_spec` times the end-to-end network (batch 1, fixed threads, warm-up, repeats to a
count or time limit; see :func:`~archtools.deploy.runtime.time_runs`) on ``onnxruntime`` (the
exported model), ``torch`` (eager) or ``torch-compile``, optionally each part alone (stem, each
layer, fusion, head; for ONNX Runtime one call's overhead, measured on a trivial model, is taken
off each part and counted once) and, given a latency table, the table's prediction beside the
measurement. Everything carries the machine line.

``repeat`` measures the end-to-end network that many times back to back, each time under the
whole protocol: :func:`repeatability` then says how often one such measurement is within +-10 %
of the one just before, and of their median. The second share is the most any latency
predictor can be shown to reach against single measurements on this machine now (a machine
whose speed drifts from one second to the next caps it below the share a table's goal asks
for; README, "How far a machine lets a prediction be judged").

Example:
    >>> from archtools.space import Arch
    >>> from archtools.spec import ArchSpec
    >>> spec = ArchSpec.from_arch(Arch((1 << 18,) * 16, 0), height=32, width=32)
    >>> m = measure_spec(spec, "torch", max_runs=5, max_seconds=0.1)
    >>> m.timing.count, m.machine["backend"]
    (5, 'torch')
"""

from __future__ import annotations

import itertools
import os
import statistics
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from archtools.deploy.parts import network_parts, overhead_part
from archtools.deploy.runtime import (
    DEVICE_CLOCK,
    TIMING_CLOCKS,
    TIMING_EXPORTER,
    Timing,
    check_backend,
    check_device,
    cuda_event,
    make_runner,
    time_runs,
    torch_threads,
)
from archtools.errors import ArchtoolsError, unknown_name
from archtools.flops import arch_cost
from archtools.flops.latency_table import LatencyTable
from archtools.flops.machine import machine_info, machine_line
from archtools.pose.model import load_network
from archtools.spec import ArchSpec


@dataclass(frozen=True)
class Protocol:
    """The timing protocol: warm-up runs, then runs to ``max_runs`` or ``max_seconds``."""

    warmup: int = 3
    min_runs: int = 5
    max_runs: int = 200
    max_seconds: float = 2.0
    clock: str = "wall"

    def __post_init__(self) -> None:
        if self.min_runs < 1 or self.max_runs < self.min_runs or self.warmup < 0:
            raise ArchtoolsError(
                f"timing needs 1 <= min runs <= max runs and warm-up >= 0 (got min "
                f"{self.min_runs}, max {self.max_runs}, warm-up {self.warmup})"
            )
        if self.clock not in TIMING_CLOCKS:
            raise unknown_name("clock", self.clock, TIMING_CLOCKS, where="--clock")
        if not self.max_seconds > 0:
            raise ArchtoolsError(f"time limit must be positive, got {self.max_seconds} s")

    def time(self, fn: Any, event: Any = None) -> Timing:
        """Time ``fn`` under this protocol (``event``: the maker of the events that end each
        run on a GPU, :func:`~archtools.deploy.runtime.time_runs`)."""
        return time_runs(
            fn, self.warmup, self.min_runs, self.max_runs, self.max_seconds, self.clock, event
        )

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON."""
        return dict(self.__dict__)


@dataclass
class Measurement:
    """One spec measured on one backend.

    Attributes:
        spec_name, compact_id, height, width, batch, backend, threads: what was measured.
        gflops: its FLOPs (fvcore, GFLOPs) for reference.
        machine: the machine line's data.
        timing: the end-to-end timing.
        parts: part name -> timing of the part alone (overhead taken off), when asked for.
        overhead: one runtime call's timing (with ``parts``).
        predicted: part -> table-predicted ms (with a table), plus ``total``.
        table_machine_ok: whether the table was measured on this machine line.
        repeats: with ``repeat`` > 1, every back-to-back end-to-end timing (``timing`` is the
            first).
    """

    spec_name: str
    compact_id: str
    height: int
    width: int
    batch: int
    backend: str
    threads: int
    gflops: float
    machine: dict[str, Any]
    timing: Timing
    protocol: Protocol
    parts: dict[str, Timing] = field(default_factory=dict)
    overhead: Timing | None = None
    predicted: dict[str, float] = field(default_factory=dict)
    table_machine_ok: bool | None = None
    repeats: list[Timing] = field(default_factory=list)

    @property
    def machine_line(self) -> str:
        """The machine line as text."""
        return machine_line(self.machine)

    def part_ms(self, name: str) -> float:
        """A part's median with the call overhead taken off (>= 0)."""
        off = 0.0 if self.overhead is None else self.overhead.median_ms
        return max(0.0, self.parts[name].median_ms - off)

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON."""
        d: dict[str, Any] = {
            "spec": self.spec_name, "compact_id": self.compact_id,
            "input": {"height": self.height, "width": self.width}, "batch": self.batch,
            "backend": self.backend, "threads": self.threads, "gflops": self.gflops,
            "machine": self.machine, "machine_line": self.machine_line,
            "protocol": self.protocol.as_dict(), "latency": self.timing.as_dict(),
        }  # fmt: skip
        if self.parts:
            d["overhead_ms"] = None if self.overhead is None else self.overhead.median_ms
            d["parts"] = {
                n: {**t.as_dict(), "net_ms": round(self.part_ms(n), 4)}
                for n, t in self.parts.items()
            }
            d["parts_sum_ms"] = round(self.parts_sum_ms(), 4)
        if self.predicted:
            d["predicted_ms"] = self.predicted
            d["prediction_error"] = round(self.prediction_error(), 6)
            d["table_machine_matches"] = self.table_machine_ok
        if len(self.repeats) > 1:
            ms = [round(t.median_ms, 4) for t in self.repeats]  # as the timings' own JSON
            d["repeats_ms"] = ms
            d["repeatability"] = repeatability(ms)
        return d

    def parts_sum_ms(self) -> float:
        """The parts' net times plus one call overhead."""
        off = 0.0 if self.overhead is None else self.overhead.median_ms
        return off + sum(self.part_ms(n) for n in self.parts)

    def prediction_error(self) -> float:
        """(predicted - measured) / measured, medians."""
        return (self.predicted["total"] - self.timing.median_ms) / self.timing.median_ms

    def rows(self) -> list[list[Any]]:
        """One row per part (and the total): measured, and predicted where a table was given."""
        names = list(self.parts) or []
        rows = []
        for n in names:
            t = self.parts[n]
            row: list[Any] = [n, round(self.part_ms(n), 4), round(t.p90_ms, 4)]
            if self.predicted:
                row.append(round(self._predicted_part(n), 4))
            rows.append(row)
        total: list[Any] = ["total (end to end)", round(self.timing.median_ms, 4),
                            round(self.timing.p90_ms, 4)]  # fmt: skip
        if self.predicted:
            total.append(round(self.predicted["total"], 4))
        rows.append(total)
        return rows

    def _predicted_part(self, name: str) -> float:
        key = name.replace("layer ", "layer").replace("fusion ", "fusion.")
        return self.predicted.get(key, float("nan"))

    def columns(self) -> list[str]:
        """Column names of :meth:`rows`."""
        cols = ["part", "measured median ms", "p90 ms"]
        return [*cols, "predicted ms"] if self.predicted else cols


def repeatability(medians: list[float], tolerance: float = 0.10) -> dict[str, Any]:
    """How far each of several back-to-back measurements of one network is from the one before.

    Args:
        medians: the measurements' medians (ms), in the order they were taken (at least 2).
        tolerance: the relative band (0.10: +-10 %).

    Returns:
        ``consecutive``: pairs compared; ``within``: pairs whose later one is within
        ``tolerance`` of the earlier; ``share``: within / consecutive; ``spread``: max / min
        - 1; ``cv``: std / mean; ``median_ms``: the median of the medians; ``within_median``:
        measurements within ``tolerance`` of ``median_ms``, i.e. how many single measurements
        a predictor that knew the network's typical latency exactly would be judged right on.

    Example:
        >>> r = repeatability([10.0, 10.5, 12.0, 11.9])
        >>> r["within"], r["consecutive"], round(r["spread"], 2), r["within_median"]
        (2, 3, 0.2, 3)
    """
    if len(medians) < 2:
        raise ArchtoolsError(
            f"need at least 2 measurements, got {len(medians)}", where="--repeat"
        )
    m = [float(v) for v in medians]
    d = [b / a - 1 for a, b in itertools.pairwise(m)]
    within = sum(abs(v) <= tolerance + 1e-12 for v in d)
    mean, med = statistics.fmean(m), statistics.median(m)
    return {
        "consecutive": len(d), "within": within, "share": within / len(d),
        "tolerance": tolerance, "spread": max(m) / min(m) - 1,
        "cv": statistics.pstdev(m) / mean, "median_ms": med,
        "within_median": sum(abs(v / med - 1) <= tolerance + 1e-12 for v in m),
    }  # fmt: skip


def measure_module(
    net: nn.Module,
    x: Tensor,
    backend: str,
    threads: int = 1,
    protocol: Protocol | None = None,
    exporter: str = TIMING_EXPORTER,
) -> Timing:
    """Time one module on one input on a backend."""
    proto = protocol or Protocol()
    with torch_threads(threads):
        return proto.time(make_runner(net, (x,), backend, threads, exporter))


def measure_spec(
    spec: ArchSpec,
    backend: str = "onnxruntime",
    *,
    threads: int = 1,
    batch: int = 1,
    height: int | None = None,
    width: int | None = None,
    weights: str | os.PathLike[str] | None = None,
    warmup: int = 3,
    min_runs: int = 5,
    max_runs: int = 200,
    max_seconds: float = 2.0,
    breakdown: bool = False,
    table: LatencyTable | None = None,
    exporter: str = TIMING_EXPORTER,
    clock: str = "wall",
    seed: int = 0,
    repeat: int = 1,
    device: str = "cpu",
    event: Any = None,
) -> Measurement:
    """Measure a spec's network end to end (and per part, and against a table).

    ``repeat`` > 1 measures the end-to-end network that many times back to back, each under the
    whole protocol (:func:`repeatability` of ``Measurement.repeats``). ``device="cuda"`` runs
    the torch backends on the GPU; its clock is ``cuda`` (CUDA events, each run waited for) or
    ``wall``, never ``cpu``; ``event`` replaces the CUDA event maker (the tests' CPU
    stand-in). The machine line then names the GPU.

    Raises:
        ArchtoolsError: bad options, a missing backend, or a table of another resolution.
    """
    check_backend(backend)
    if threads < 1 or batch < 1:
        raise ArchtoolsError(f"threads and batch must be >= 1 (got {threads}, {batch})")
    if repeat < 1:
        raise ArchtoolsError(f"must be >= 1, got {repeat}", where="--repeat")
    h = spec.input.height if height is None else height
    w = spec.input.width if width is None else width
    if table is not None:
        table.check_resolution(h, w, spec.keypoints)
    proto = Protocol(warmup, min_runs, max_runs, max_seconds, clock)
    on_gpu = device != "cpu"
    if clock == "cpu" and on_gpu:
        raise ArchtoolsError(
            "the cpu clock times the calling thread, not the GPU: use --clock cuda or wall",
            where="--clock",
        )
    if clock == DEVICE_CLOCK and not on_gpu and event is None:
        raise ArchtoolsError("the cuda clock needs --device cuda", where="--clock")
    check_device(device, backend)
    if on_gpu and event is None:
        event = cuda_event  # every run waited for, on either clock
    if table is not None and table.clock != clock:
        raise ArchtoolsError(
            f"latency table was timed with the {table.clock} clock, not {clock} (--clock)",
            table.source,
        )
    here = machine_info(backend, threads)
    if on_gpu:
        here = {**here, "device": device, "gpu": torch.cuda.get_device_name(device)}
    net, _ = load_network(spec, weights, seed=seed)
    x = torch.randn(batch, 3, h, w, generator=torch.Generator().manual_seed(seed))
    if on_gpu:
        net, x = net.to(device), x.to(device)
    cost = arch_cost(spec.to_arch(), h, w, spec.keypoints)
    with torch_threads(threads):
        run_net = make_runner(net, (x,), backend, threads, exporter, device)
        repeats = [proto.time(run_net, event) for _ in range(repeat)]
        timing = repeats[0]
        parts: dict[str, Timing] = {}
        overhead = None
        if breakdown:
            ov = overhead_part()
            ov_run = make_runner(ov.module, ov.inputs, backend, threads, exporter, device)
            overhead = proto.time(ov_run, event)
            for p in network_parts(net, x):
                run = make_runner(p.module, p.inputs, backend, threads, exporter, device)
                parts[p.name] = proto.time(run, event)
    m = Measurement(
        spec.name, spec.compact_id(), h, w, batch, backend, threads,
        cost.total_flops / 1e9, here, timing, proto, parts, overhead,
        repeats=repeats if repeat > 1 else [],
    )  # fmt: skip
    if table is not None:
        m.table_machine_ok = table.check_machine(here)
        if table.batch != batch:
            raise ArchtoolsError(f"latency table is for batch {table.batch}, not {batch}")
        pred = table.part_ms(spec.to_arch())
        m.predicted = {k: round(v, 4) for k, v in pred.items()}
        m.predicted["total"] = round(table.predict_ms(spec.to_arch()), 4)
    return m
