"""``archtools bench latency``: a latency-budgeted search's fitted architecture, measured.

Issue 25's goal: *a latency-budgeted search's fitted architecture, measured, is within the
budget plus the table's measured error*. One run of :func:`run_latency_budget_bench`:

1. builds the ONNX Runtime latency table at the resolution (or reads ``--table``);
2. measures the table's error where the searches look: ``--n-error`` architectures drawn
   uniformly from the demo's restricted space (:data:`archtools.search.demo.DEMO_CANDIDATES`,
   all four fusions), each timed as a whole network and predicted by the table, error
   ``(measured - predicted) / predicted``;
3. for each budget (a fraction of the table's latency of that space's dearest architecture:
   every candidate kept, the dearest fusion) runs the demo's search with ``budget_ms`` and the
   table (the hinge on the expected latency, the fit against the table), and times the fitted
   ``final_spec.json``'s network;
4. says for each whether the measured latency is within ``budget * (1 + e95)``, ``e95`` the 95th
   percentile of the measured errors (the table's measured error on the side that overshoots).

Every network is timed as :mod:`archtools.deploy.compose` stitches it from the table's exported
parts (its output equals the PyTorch network's, tested), under
:data:`archtools.deploy.correlate.CORRELATE_PROTOCOL`. The report goes to
``reports/latency-budget.md`` (and ``.json``), naming the CPU and the load average.

Example:
    >>> budget_for(10.0, 0.4)
    4.0
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from archtools.errors import ArchtoolsError
from archtools.flops.machine import load_line
from archtools.flops.tables import DEFAULT_KEYPOINTS
from archtools.io import atomic_write_text

FRACTIONS = (0.3, 0.5)
"""Default budgets: these fractions of the restricted space's dearest latency."""


def budget_for(dearest_ms: float, fraction: float) -> float:
    """The budget in ms: ``fraction`` of the dearest architecture's table latency."""
    return round(dearest_ms * fraction, 4)


def run_latency_budget_bench(
    height: int = 64,
    width: int = 64,
    fractions: tuple[float, ...] = FRACTIONS,
    steps: int = 80,
    threads: int = 1,
    n_error: int = 20,
    table_path: str | None = None,
    runs: str = "runs/bench-latency",
    report: str | None = None,
    clock: str = "wall",
    seed: int = 0,
    progress: bool = True,
    table_protocol: Any = None,
    protocol: Any = None,
    search_overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Build or read a table, measure its error, search under latency budgets, time the results.

    Args:
        height, width: the search and timing resolution.
        fractions: the budgets, as fractions of the dearest restricted architecture's latency.
        steps: search steps per budget.
        threads: ONNX Runtime's intra-op threads (the table's).
        n_error: architectures timed for the table's error.
        table_path: an existing table at the resolution (else one is built into ``runs``).
        runs: directory of the table and the search runs.
        report: Markdown report path (``.json`` beside it); None writes none.
        clock: ``wall`` or ``cpu`` (:data:`archtools.deploy.latency.CLOCKS`).
        seed: seed of the sampled architectures and the searches.
        progress: progress bars.
        table_protocol, protocol: the timing protocols of the table's parts and of the whole
            networks (default: the table's and ``CORRELATE_PROTOCOL`` with ``clock``).
        search_overrides: search config keys over the demo's (e.g. a smaller data set).

    Returns:
        The report's data.
    """
    from tqdm import tqdm

    from archtools.deploy.compose import PartModels
    from archtools.deploy.correlate import CORRELATE_PROTOCOL
    from archtools.deploy.runtime import ort_session, torch_threads
    from archtools.deploy.table import TABLE_PROTOCOL, build_table
    from archtools.flops.latency_table import LatencyTable
    from archtools.flops.machine import machine_info, machine_line
    from archtools.search.config import build_search_config
    from archtools.search.demo import DEMO_CANDIDATES, DEMO_SETTINGS
    from archtools.search.trainer import run_search
    from archtools.space import Arch, SearchSpace
    from archtools.spec import load_spec

    if steps < 1 or n_error < 4 or not fractions or not all(0 < f <= 1 for f in fractions):
        raise ArchtoolsError("need steps >= 1, --n-error >= 4 and fractions in (0, 1]")
    keypoints = DEFAULT_KEYPOINTS
    out = Path(runs)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    load_start = load_line()
    pm = PartModels(height, width, keypoints, seed)
    if table_path is None:
        bar = tqdm(total=0, unit="part", disable=not progress, desc="latency table")

        def step(done: int, total: int, name: str) -> None:
            bar.total = total
            bar.update(done - bar.n)

        table = build_table(height, width, keypoints, "onnxruntime", threads,
                            table_protocol or replace(TABLE_PROTOCOL, clock=clock),
                            models=pm, progress=step)  # fmt: skip
        bar.close()
        table_path = str(out / "lut.json")
        table.save(table_path)
    else:
        table = LatencyTable.load(table_path)
    table.check_resolution(height, width, keypoints)
    table.check_machine(machine_info("onnxruntime", threads))
    protocol = protocol or replace(CORRELATE_PROTOCOL, clock=clock)
    x = np.random.default_rng(seed).standard_normal((1, 3, height, width)).astype(np.float32)

    def measure(a: Arch) -> float:
        with torch_threads(threads):
            sess = ort_session(pm.network(a).SerializeToString(), threads)
            return protocol.time(lambda: sess.run(None, {"image": x})).median_ms

    space = SearchSpace.restricted(DEMO_CANDIDATES)
    errors = []
    for a in tqdm(space.sample(n_error, rng=seed), desc="table error", disable=not progress):
        m, p = measure(a), table.predict_ms(a)
        errors.append({"compact_id": a.compact_id(), "measured_ms": round(m, 4),
                       "predicted_ms": round(p, 4), "error": round((m - p) / p, 4)})  # fmt: skip
    e = np.array([r["error"] for r in errors])
    e95 = float(np.quantile(e, 0.95))
    full = space.allowed
    dearest = max(table.predict_ms(Arch(full, f)) for f in space.fusions)
    results = []
    for frac in fractions:
        budget = budget_for(dearest, frac)
        run = out / f"search-{frac:g}"
        settings = {k: v for k, v in DEMO_SETTINGS.items() if k != "budget_fraction"}
        cfg = build_search_config({**settings, "height": height, "width": width,
                                   "steps": steps, "seed": seed, "budget_ms": budget,
                                   "latency_table": str(table_path),
                                   "progress": progress,
                                   **(search_overrides or {})})  # fmt: skip
        ts = time.perf_counter()
        run_search(cfg, run, restart=True)
        search_s = time.perf_counter() - ts
        spec = load_spec(run / "final_spec.json")
        arch = spec.to_arch()
        fit = spec.meta.get("fit", {})
        measured = measure(arch)
        bound = budget * (1 + max(0.0, e95))
        results.append({
            "fraction": frac, "budget_ms": budget, "run": str(run),
            "expected_ms": fit.get("expected_ms"), "thresholded_ms": fit.get("thresholded_ms"),
            "fitted_ms": fit.get("fitted_ms"), "predicted_ms": round(table.predict_ms(arch), 4),
            "measured_ms": round(measured, 4), "bound_ms": round(bound, 4),
            "within_bound": measured <= bound, "within_budget": measured <= budget,
            "candidates": sum(len(lay) for lay in spec.layers), "fusion": spec.fusion,
            "compact_id": spec.compact_id(), "search_s": round(search_s, 1),
        })  # fmt: skip
    data = {
        "input": {"height": height, "width": width}, "threads": threads, "clock": clock,
        "machine_line": machine_line(table.machine), "table": table_path,
        "table_seconds": table.extra.get("seconds"), "candidates": list(DEMO_CANDIDATES),
        "dearest_ms": round(dearest, 4), "n_error": n_error,
        "error_quantiles": {q: round(float(np.quantile(e, q / 100)), 4)
                            for q in (5, 25, 50, 75, 95)},
        "e95": round(e95, 4), "errors": errors, "results": results, "steps": steps,
        "load": f"{load_start} -> {load_line()}", "seconds": round(time.perf_counter() - t0, 1),
    }  # fmt: skip
    if report is not None:
        atomic_write_text(Path(report), markdown(data))
        atomic_write_text(Path(report).with_suffix(".json"), json.dumps(data, indent=1) + "\n")
    return data


def markdown(d: dict[str, Any]) -> str:
    """The report of :func:`run_latency_budget_bench`'s data."""
    q = d["error_quantiles"]
    h, w = d["input"]["height"], d["input"]["width"]
    lines = [
        "# A latency-budgeted search's fitted architecture, measured",
        "",
        "Generated by `archtools bench latency` (archtools.bench.latency).",
        "",
        f"- machine: {d['machine_line']}",
        f"- load average at the start -> the end: {d['load']}",
        f"- {h}x{w}, batch 1, ONNX Runtime, {d['threads']} intra-op thread(s), {d['clock']} "
        "clock; each network 2 warm-up runs then 5-30 runs within 1 s, median",
        f"- the demo's restricted space ({', '.join(d['candidates'])} on every layer, all four "
        f"fusions); its dearest architecture by the table: {d['dearest_ms']:.3f} ms",
        f"- latency table `{d['table']}` (built in {d['table_seconds']} s)",
        f"- whole run: {d['seconds']:.0f} s",
        "",
        "## The table's error in this space",
        "",
        f"{d['n_error']} architectures drawn uniformly from the restricted space, each timed "
        "whole: (measured - predicted) / predicted at the 5, 25, 50, 75, 95 % quantiles: "
        + ", ".join(f"{100 * q[k]:+.1f} %" for k in q)
        + f". The bound used below is budget x (1 + e95), e95 = {100 * d['e95']:+.1f} %.",
        "",
        "## The searches",
        "",
        f"The demo's search ({d['steps']} steps) with `budget_ms` and the table; the fitted "
        "architecture (`final_spec.json`) timed as a whole network.",
        "",
        "| budget ms | expected ms | thresholded ms | fitted ms (table) | measured ms | "
        "bound ms | within the bound | within the budget | candidates | search s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in d["results"]:
        lines.append(
            f"| {r['budget_ms']:.3f} | {r['expected_ms']} | {r['thresholded_ms']} | "
            f"{r['fitted_ms']} | {r['measured_ms']:.3f} | {r['bound_ms']:.3f} | "
            f"{'yes' if r['within_bound'] else '**no**'} | "
            f"{'yes' if r['within_budget'] else 'no'} | {r['candidates']} | {r['search_s']} |"
        )
    ok = all(r["within_bound"] for r in d["results"])
    lines += [
        "",
        "Verdict: " + ("every fitted architecture, measured, is within its budget plus the "
                       "table's measured error." if ok else "**at least one fitted architecture "
                       "is over its budget plus the table's measured error.**"),
        "",
    ]  # fmt: skip
    return "\n".join(lines)
