"""Latency-table entries measured in context: parts timed inside whole networks.

:func:`~archtools.deploy.table.build_table` times each part alone, over and over, so its weights
and activations stay in the caches; inside a whole network they do not, and the table's sum
came out 41 % under the measured latency (median over 100 architectures, AVX2 EPYC,
``reports/latency-cpu.md``). :func:`refine_in_context` measures the parts where they run:

1. ``n`` architectures are drawn uniformly from the full space (seeded) and stitched from the
   table's exported parts (:class:`~archtools.deploy.compose.PartModels`), whose node names
   carry their part (``stem/``, ``l<i>/<candidate>/``, ``l<i>/sum<j>`` for the adds,
   ``fusion/``, ``head/``).
2. Each network runs under ONNX Runtime's profiler; every kernel's time is given to its part
   (:func:`node_part`); the nodes ONNX Runtime inserts itself (layout reorders) go to the part
   of the node run just before them (:func:`parse_profile`). Per part the median over the
   profiled runs is kept.
3. The same network is timed end to end without the profiler. The kernel times leave out the
   executor's own work between kernels (and the profiler adds some), so one factor ``scale``,
   the median over the ``n`` networks of (measured - overhead entry) / (sum of its parts'
   kernel times), converts kernel time to latency.
4. Each table key seen in context gets the mean, std and median of its in-context samples
   times ``scale`` (layers of equal shapes share keys and pool their samples; a layer's adds
   are one part of the profile, and its sample is their time over their number, since the
   table's ``add`` entry is one add and a prediction counts one per extra candidate); a key
   never seen gets its alone entry times the median in-context / alone ratio of the seen keys,
   times ``scale``. The call overhead entry is kept.

The refined table records how (``extra["in_context"]``): the networks, their measured and
kernel-time sums, ``scale``, the keys seen and the factor for the others. Its accuracy is for
``archtools latency correlate`` to say, on architectures it draws itself (other seeds).

Example:
    >>> node_part("l3/k5_e3_g3//ghost1/primary/Conv_output_0_nchwc")
    ('candidate', 3, 'k5_e3_g3')
    >>> node_part("l3/sum0"), node_part("fusion//proj.0/Conv"), node_part("Reorder_token_7")
    (('add', 3, None), ('fusion', None, None), None)
"""

from __future__ import annotations

import json
import re
import statistics
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any, cast

import numpy as np

from archtools.deploy.compose import FIXED_PARTS, PartModels
from archtools.deploy.latency import Protocol
from archtools.errors import ArchtoolsError
from archtools.flops.latency_table import (
    OVERHEAD_KEY,
    Entry,
    LatencyTable,
    add_key,
    candidate_key,
    fusion_key,
    head_key,
    stem_key,
)
from archtools.space.arch import Arch
from archtools.space.candidates import CANDIDATE_NAMES
from archtools.space.searchspace import SearchSpace

Part = tuple[str, int | None, str | None]
"""(kind, layer, candidate): kind ``stem``, ``candidate``, ``add``, ``fusion`` or ``head``."""

IN_CONTEXT_PROTOCOL = Protocol(warmup=3, min_runs=10, max_runs=50, max_seconds=1.0)
"""The end-to-end timing of each profiled network."""

_LAYER = re.compile(r"^l(\d+)/(?:(sum)\d+$|([a-z0-9_]+)/)")
"""Parses :func:`~archtools.deploy.compose.candidate_prefix` and :func:`~archtools.deploy.
compose.add_name` (a test round-trips them)."""
_KERNEL = "_kernel_time"


def node_part(name: str) -> Part | None:
    """The part a node of a stitched network belongs to, from its name (None: not ours)."""
    for kind in FIXED_PARTS:
        if name.startswith(kind + "/"):
            return (kind, None, None)
    m = _LAYER.match(name)
    if m is None:
        return None
    layer = int(m.group(1))
    if m.group(2):
        return ("add", layer, None)
    cand = m.group(3)
    return ("candidate", layer, cand) if cand in CANDIDATE_NAMES else None


def parse_profile(events: Iterable[dict[str, Any]]) -> list[dict[Part, float]]:
    """Per run of an ONNX Runtime profile: milliseconds of kernel time per part.

    Kernel events (``cat`` ``Node``, name ending ``_kernel_time``) are assigned to the
    ``model_run`` whose span holds them; a node that :func:`node_part` does not know (one
    ONNX Runtime inserted) is given to the part of the node run just before it.

    Example:
        >>> ev = [{"cat": "Session", "name": "model_run", "ts": 0, "dur": 100},
        ...       {"cat": "Node", "name": "stem//Conv_kernel_time", "ts": 1, "dur": 30},
        ...       {"cat": "Node", "name": "Reorder_token_1_kernel_time", "ts": 40, "dur": 5},
        ...       {"cat": "Node", "name": "head//Conv_kernel_time", "ts": 50, "dur": 20}]
        >>> [{p[0]: round(ms, 6) for p, ms in run.items()} for run in parse_profile(ev)]
        [{'stem': 0.035, 'head': 0.02}]
    """
    evs = list(events)
    runs = sorted((e for e in evs if e.get("name") == "model_run"), key=lambda e: e["ts"])
    nodes = sorted(
        (e for e in evs if e.get("cat") == "Node" and str(e.get("name", "")).endswith(_KERNEL)),
        key=lambda e: e["ts"],
    )
    out: list[dict[Part, float]] = []
    k = 0
    for run in runs:
        start, end = run["ts"], run["ts"] + run["dur"]
        parts: dict[Part, float] = {}
        last: Part | None = None
        while k < len(nodes) and nodes[k]["ts"] < start:
            k += 1
        while k < len(nodes) and nodes[k]["ts"] <= end:
            e = nodes[k]
            k += 1
            part = node_part(str(e["name"])[: -len(_KERNEL)]) or last
            if part is None:
                continue
            last = part
            parts[part] = parts.get(part, 0.0) + float(e["dur"]) / 1000.0
        out.append(parts)
    return out


def _profiled_runs(model: bytes, feed: dict[str, Any], threads: int, runs: int,
                   warmup: int) -> list[dict[Part, float]]:  # fmt: skip
    from archtools.deploy.runtime import ort_session

    with tempfile.TemporaryDirectory() as tmp:
        sess = ort_session(model, threads, profile_prefix=str(Path(tmp) / "ort"))
        for _ in range(warmup + runs):
            sess.run(None, feed)
        events = json.loads(Path(sess.end_profiling()).read_text())
    return parse_profile(events)[warmup:]


def _key(table: LatencyTable, part: Part, arch: Arch) -> str:
    s = table.shapes
    kind, layer, cand = part
    if kind == "stem":
        return stem_key(s)
    if kind == "fusion":
        return fusion_key(arch.fusion, s)
    if kind == "head":
        return head_key(s, table.keypoints)
    assert layer is not None
    ls = s.layers[layer]
    return add_key(ls) if kind == "add" else candidate_key(ls, str(cand))


def refine_in_context(
    table: LatencyTable,
    models: PartModels,
    n: int = 16,
    runs: int = 10,
    seed: int = 1,
    protocol: Protocol = IN_CONTEXT_PROTOCOL,
    progress: Callable[[int, int, str], None] | None = None,
    space: SearchSpace | None = None,
) -> LatencyTable:
    """The table with its entries measured inside ``n`` whole networks (module docstring).

    Args:
        table: a table built on ONNX Runtime (:func:`~archtools.deploy.table.build_table`).
        models: the exported parts the table was timed with (same resolution and keypoints).
        n: networks to profile (drawn uniformly from the full space with ``seed``).
        runs: profiled runs per network (after two warm-up runs); per part the median.
        seed: the draw's seed.
        protocol: the end-to-end timing of each network, without the profiler.
        progress: called ``(done, n, compact id)`` after each network.
        space: where the networks are drawn from (default: the full space).

    Raises:
        ArchtoolsError: a table of another backend, or ``n`` or ``runs`` below 1.
    """
    if table.backend != "onnxruntime":
        raise ArchtoolsError(
            f"in-context entries need the onnxruntime backend (the table's is {table.backend})",
            where="--in-context",
        )
    if n < 1 or runs < 1:
        raise ArchtoolsError(f"in-context needs n >= 1 and runs >= 1 (got {n}, {runs})",
                             where="--in-context")  # fmt: skip
    from archtools.deploy.runtime import ort_session, torch_threads

    t0 = time.perf_counter()
    archs = (space or SearchSpace.full()).sample(n, rng=seed)
    h, w = table.height, table.width
    feed = {"image": np.random.default_rng(seed).random((1, 3, h, w), dtype=np.float32)}
    samples: dict[str, list[float]] = {}
    nets: list[dict[str, Any]] = []
    overhead = table.ms(OVERHEAD_KEY)
    with torch_threads(table.threads):
        for done, arch in enumerate(archs, 1):
            model = models.network(arch).SerializeToString()
            sess = ort_session(model, table.threads)
            measured = protocol.time(partial(sess.run, None, feed)).median_ms
            per_run = _profiled_runs(model, feed, table.threads, runs, warmup=2)
            parts = {p for r in per_run for p in r}
            med = {p: statistics.median(r.get(p, 0.0) for r in per_run) for p in parts}
            for p, ms in med.items():
                if p[0] == "add":  # the layer's adds are one part: the table's entry is one add
                    ms /= len(arch.layer_names(cast(int, p[1]))) - 1
                samples.setdefault(_key(table, p, arch), []).append(ms)
            kernel = sum(med.values())
            nets.append({"compact_id": arch.compact_id(), "measured_ms": round(measured, 4),
                         "kernel_ms": round(kernel, 4), "parts": len(med)})  # fmt: skip
            if progress is not None:
                progress(done, n, arch.compact_id())
    scale = statistics.median((r["measured_ms"] - overhead) / r["kernel_ms"] for r in nets)
    ratios = [statistics.median(v) / table.ms(k) for k, v in samples.items() if table.ms(k) > 0]
    unseen = statistics.median(ratios) if ratios else 1.0
    entries: dict[str, Entry] = {}
    for k, e in table.entries.items():
        if k == OVERHEAD_KEY:
            entries[k] = e
        elif k in samples:
            v = [x * scale for x in samples[k]]
            sd = statistics.stdev(v) if len(v) > 1 else 0.0
            entries[k] = Entry(len(v), statistics.fmean(v), sd, statistics.median(v))
        else:
            f = unseen * scale
            entries[k] = Entry(e.count, e.mean_ms * f, e.std_ms * f, e.median_ms * f)
    info = {
        "method": "ONNX Runtime profiler, parts inside whole networks (archtools.deploy."
        "incontext)",
        "networks": n, "runs": runs, "seed": seed, "protocol": protocol.as_dict(),
        "scale": round(scale, 4), "unseen_factor": round(unseen, 4),
        "keys_seen": sum(1 for k in table.entries if k in samples),
        "keys": len(table.entries) - 1, "per_network": nets,
        "seconds": round(time.perf_counter() - t0, 1),
    }  # fmt: skip
    return replace(table, entries=entries, extra={**table.extra, "in_context": info})
