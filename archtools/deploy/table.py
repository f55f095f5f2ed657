"""Build a latency table: every (layer, candidate), the adds, the stem, the 4 fusions, the head.

Each part of :func:`~archtools.deploy.parts.space_parts` (one per table key: layers of equal
shapes share entries) is timed alone on the backend under one protocol; one call's overhead,
measured on a trivial model, is taken off every part (its ``overhead`` entry is added back once
by a prediction). Whether candidates combine additively is checked on a few layers: a layer
holding several candidates is timed whole and compared with the table's sum (candidates plus
one add per extra candidate); the result goes into the table (``additivity``).

Example:
    >>> from archtools.deploy.latency import Protocol
    >>> t = build_table(32, 32, 9, "torch", protocol=Protocol(0, 1, 1, 0.01), additivity=0)
    >>> t.to_costs().candidate_flops.shape, t.machine["backend"]
    ((16, 19), 'torch')
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from dataclasses import replace
from datetime import datetime, timezone
from typing import Any

import torch

from archtools.deploy.compose import PartModels
from archtools.deploy.latency import Protocol
from archtools.deploy.parts import Part, space_parts
from archtools.deploy.runtime import (
    TIMING_EXPORTER,
    Timing,
    check_backend,
    make_runner,
    ort_session,
    torch_threads,
)
from archtools.errors import ArchtoolsError
from archtools.flops.latency_table import (
    OVERHEAD_KEY,
    Entry,
    LatencyTable,
    add_key,
    candidate_key,
)
from archtools.flops.machine import machine_info
from archtools.nn import MixedLayer
from archtools.space.candidates import CANDIDATE_NAMES
from archtools.space.macro import NUM_LAYERS
from archtools.space.shapes import propagate

TABLE_PROTOCOL = Protocol(warmup=2, min_runs=5, max_runs=100, max_seconds=0.25)
"""Per part: short, so a 256x256 table takes minutes on 2 cores; medians resist the load."""


def _net(e: Entry, off: float) -> Entry:
    """An entry with the call overhead taken off (never below 0)."""
    return Entry(e.count, max(0.0, e.mean_ms - off), e.std_ms, max(0.0, e.median_ms - off))


def _timer(
    backend: str, threads: int, protocol: Protocol, models: PartModels | None
) -> Callable[[Part], Timing]:
    def run(part: Part) -> Timing:
        if models is not None and part.key != OVERHEAD_KEY:
            sess = ort_session(models._model(part).SerializeToString(), threads)
            feed = {i.name: x.numpy() for i, x in zip(sess.get_inputs(), part.inputs, strict=True)}
            return protocol.time(lambda: sess.run(None, feed))
        return protocol.time(make_runner(part.module, part.inputs, backend, threads))

    return run


def additivity_check(
    table: LatencyTable,
    layers: list[int],
    per_layer: int,
    backend: str,
    threads: int,
    protocol: Protocol,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Time ``per_layer`` random candidates of each layer together, against the table's sum."""
    rng = random.Random(seed)
    s = propagate(table.height, table.width)
    out = []
    for i in layers:
        ls = s.layers[i]
        names = sorted(rng.sample(CANDIDATE_NAMES, per_layer), key=CANDIDATE_NAMES.index)
        x = torch.randn(1, ls.layer.cin, *ls.in_hw)
        with torch_threads(threads):
            mixed = MixedLayer(ls.layer, names).eval()
            t = protocol.time(make_runner(mixed, (x,), backend, threads))
        measured = max(0.0, t.median_ms - table.ms(OVERHEAD_KEY))
        parts = sum(table.ms(candidate_key(ls, n)) for n in names)
        pred = parts + (len(names) - 1) * table.ms(add_key(ls))
        out.append({
            "layer": i, "candidates": names, "measured_ms": round(measured, 4),
            "sum_of_candidates_ms": round(parts, 4), "predicted_ms": round(pred, 4),
            "error": round((pred - measured) / measured, 4) if measured > 0 else None,
        })  # fmt: skip
    return out


def build_table(
    height: int,
    width: int,
    keypoints: int,
    backend: str = "onnxruntime",
    threads: int = 1,
    protocol: Protocol = TABLE_PROTOCOL,
    additivity: int = 4,
    models: PartModels | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    seed: int = 0,
) -> LatencyTable:
    """Measure every part of the space at one resolution into a :class:`LatencyTable`.

    Args:
        height, width, keypoints: the network's input and heatmap count.
        backend, threads: where to time.
        protocol: the per-part timing protocol.
        additivity: how many layers (spread over the network) get the additivity check
            (3 random candidates each); 0 skips it.
        models: exported part models to reuse (ONNX Runtime; e.g. to compose networks later).
        progress: called ``(done, total, part name)`` after each part.
        seed: the parts' initialisation seed.
    """
    check_backend(backend)
    if threads < 1:
        raise ArchtoolsError(f"threads must be >= 1, got {threads}", where="--threads")
    t0 = time.perf_counter()
    if backend == "onnxruntime" and models is None:
        models = PartModels(height, width, keypoints, seed, TIMING_EXPORTER)
    parts = space_parts(height, width, keypoints, seed=seed)
    timer = _timer(backend, threads, protocol, models if backend == "onnxruntime" else None)
    raw: dict[str, Entry] = {}
    with torch_threads(threads):
        for n, part in enumerate(parts):
            raw[part.key] = timer(part).entry()
            if progress is not None:
                progress(n + 1, len(parts), part.name)
    off = raw[OVERHEAD_KEY].median_ms
    entries = {k: (e if k == OVERHEAD_KEY else _net(e, off)) for k, e in raw.items()}
    created = datetime.now(timezone.utc).isoformat(timespec="seconds")
    extra: dict[str, Any] = {
        "created": created,
        "protocol": {
            **protocol.as_dict(),
            "exporter": TIMING_EXPORTER,
            "overhead_subtracted": True,
            "statistic": "median",
        },
    }
    table = LatencyTable(height, width, keypoints, 1, backend, threads,
                         machine_info(backend, threads), entries, extra)  # fmt: skip
    if additivity > 0:
        step = max(1, NUM_LAYERS // additivity)
        layers = list(range(0, NUM_LAYERS, step))[:additivity]
        checks = additivity_check(table, layers, 3, backend, threads, protocol, seed)
        table = replace(table, extra={**table.extra, "additivity": checks})
    table.extra["seconds"] = round(time.perf_counter() - t0, 1)
    return table
