"""Benchmark: a step of the naive supernet search against a step of a discrete network (CPU).

Each configuration runs in a fresh interpreter (``python -m archtools.bench.search --child``) so
that its peak memory is its own: the peak resident set size (``ru_maxrss``) minus the one just
after the imports, i.e. the model, the optimiser states, the data and the activations of the
steps. Timed are the trainers' own steps (:meth:`archtools.search.trainer.Search.train_step`:
a weights step and an architecture step, traces written; :meth:`archtools.search.train.Training.
train_step`: one step), after warm-up steps, on the synthetic data.

Configurations (batch 8, every candidate on every layer and all four fusions in the supernet):
the supernet at 64 x 64 and 128 x 128, and at each size two discrete networks drawn uniformly
(``archtools.budget.sampler``) among those whose FLOPs are within 1 % below the
supernet's *expected* FLOPs: at the start of a search (every gate g(1) = 0.909, the fusion
uniform) and at its end (the default budget, 40 % of the supernet).

The implementations (:func:`run_step_bench`): the whole search step of ``archtools search``
(weights step + architecture step, traces written), ``impl: naive`` against ``impl: fused``, in
float32 and under bf16 autocast (``amp: bf16``), at the input sizes asked (default 64 x 64 and
128 x 128), batch 8, as many runs as asked. The children of a size take their steps in turn
(one step each, then the next round: :func:`archtools.bench.supernet._run_paced`), so a drift
of the shared machine reaches all alike; each is a fresh interpreter with the process
settings of ``archtools search``. A child whose step fails (e.g. an implementation that
crashes under autocast) reports the error and takes no more steps. Figures go to the
Markdown report and beside it as JSON, and each size and autocast's timed steps to the cache
of verdicts that ``impl: auto`` reads (:func:`archtools.nn.backend.write_cached`, the machine
fingerprint and run shape the children report), so a search of that shape on this machine
takes the bench's verdict instead of timing both itself.

Example:
    >>> t = expected_targets(64)
    >>> 0.4 < t["discrete-budget"] / t["discrete-start"] < 0.5
    True
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from archtools.io import atomic_write_text

SIZES = (64, 128)
BATCH = 8
KINDS = ("supernet", "discrete-start", "discrete-budget")
STEP_VARIANTS = (("naive", "off"), ("fused", "off"), ("naive", "bf16"), ("fused", "bf16"))
"""(impl, amp) of the children of :func:`run_step_bench`."""


AMPS = ("off", "bf16")
"""Autocast modes ``--amp`` takes (fp16 autocast needs CUDA)."""


def parse_sizes(text: str) -> tuple[int, ...]:
    """``--sizes``: comma-separated input sides, each one a search config accepts.

    Example:
        >>> parse_sizes("64, 96,128")
        (64, 96, 128)

    Raises:
        ArchtoolsError: a side that is not an integer in the config's range, or none given.
    """
    from archtools.errors import ArchtoolsError
    from archtools.search.config import MAX_SIZE, MIN_SIZE

    out = []
    for part in (p.strip() for p in text.split(",")):
        if not part.isdigit() or not MIN_SIZE <= int(part) <= MAX_SIZE:
            raise ArchtoolsError(
                f"--sizes: {part!r} is not an input side in [{MIN_SIZE}, {MAX_SIZE}]"
            )
        out.append(int(part))
    return tuple(dict.fromkeys(out))


def parse_amps(text: str) -> tuple[str, ...]:
    """``--amp``: comma-separated autocast modes among :data:`AMPS`.

    Example:
        >>> parse_amps("off")
        ('off',)

    Raises:
        ArchtoolsError: an unknown mode.
    """
    from archtools.errors import ArchtoolsError

    out = tuple(dict.fromkeys(p.strip() for p in text.split(",")))
    bad = [a for a in out if a not in AMPS]
    if bad or not out:
        raise ArchtoolsError(f"--amp: {bad[0] if bad else text!r} is not one of {', '.join(AMPS)}")
    return out


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def expected_targets(size: int) -> dict[str, float]:
    """The supernet's expected FLOPs at the start of a default search and at its budget."""
    import numpy as np

    from archtools.flops import expected_flops, space_costs

    costs = space_costs(size, size, 9)
    g = 1.0 / (1.0 + 0.1)  # polarized g(alpha = 1) at eps = 0.1
    start = float(expected_flops(costs, np.full((16, 19), g), np.full(4, 0.25)))
    return {"discrete-start": start, "discrete-budget": 0.4 * costs.supernet_flops}


def pick_arch(size: int, target: float, seed: int = 0) -> Any:
    """A discrete architecture drawn uniformly among those with FLOPs in [0.99, 1] x target."""
    from archtools.budget.sampler import sample_under_budget
    from archtools.space import Arch

    masks, fusions = sample_under_budget(
        None, target, 1, size, size, rng=seed, min_flops=0.99 * target
    )
    return Arch(tuple(int(m) for m in masks[0]), int(fusions[0]))


def _child(kind: str, size: int, steps: int, warmup: int, threads: int) -> dict[str, Any]:
    import torch

    from archtools.flops import arch_cost, space_costs
    from archtools.search.config import build_search_config, build_train_config
    from archtools.search.runtime import Runtime
    from archtools.search.train import Training
    from archtools.search.trainer import Search
    from archtools.spec import ArchSpec

    torch.set_num_threads(threads)
    base = _rss_mib()
    data = {"height": size, "width": size, "batch_size": BATCH, "train_size": 2 * BATCH,
            "val_size": BATCH, "steps": steps + warmup, "progress": False,
            "checkpoint_every": 10_000, "device": "cpu", "impl": "naive"}  # fmt: skip
    rt = Runtime.create("cpu", "off")
    with tempfile.TemporaryDirectory() as tmp:
        runner: Any
        if kind == "supernet":
            runner = Search(build_search_config(data), Path(tmp) / "run", runtime=rt)
            flops = space_costs(size, size, 9).supernet_flops
            expected = runner.final_flops() * 1e9
        else:
            arch = pick_arch(size, expected_targets(size)[kind])
            spec = ArchSpec.from_arch(arch, name=kind, height=size, width=size, keypoints=9)
            runner = Training(spec, build_train_config(data), Path(tmp) / "run", rt, False)
            flops = expected = arch_cost(arch, size, size, 9).total_flops
        setup = _rss_mib()
        times = []
        for s in range(1, steps + warmup + 1):
            t = time.perf_counter()
            runner.train_step(s)
            times.append(time.perf_counter() - t)
        timed = times[warmup:]
        return {
            "kind": kind, "size": size, "batch": BATCH, "threads": threads,
            "flops_g": flops / 1e9, "expected_g": expected / 1e9,
            "params_m": sum(p.numel() for p in runner.model.parameters()) / 1e6,
            "step_s": sum(timed) / len(timed), "steps_per_s": len(timed) / sum(timed),
            "setup_mib": setup - base, "peak_mib": _rss_mib() - base,
        }  # fmt: skip


def run_search_bench(
    sizes: tuple[int, ...] = SIZES, steps: int = 2, warmup: int = 1, threads: int = 1
) -> dict[str, Any]:
    """Run every configuration in its own interpreter; return the figures."""
    rows = []
    for size in sizes:
        for kind in KINDS:
            cmd = [sys.executable, "-m", "archtools.bench.search", "--child",
                   json.dumps([kind, size, steps, warmup, threads])]  # fmt: skip
            env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
            out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    for r in rows:
        sup = next(x for x in rows if x["size"] == r["size"] and x["kind"] == "supernet")
        r["time_vs_supernet"] = r["step_s"] / sup["step_s"]
    return {"rows": rows, "steps": steps, "warmup": warmup, "threads": threads}


def _search_config(
    size: int,
    steps: int,
    impl: str,
    amp: str,
    threads: int,
    device: str = "cpu",
    batch: int = BATCH,
    extra: dict[str, Any] | None = None,
) -> Any:
    from archtools.search.config import build_search_config

    return build_search_config({
        "height": size, "width": size, "batch_size": batch, "train_size": 2 * batch,
        "val_size": batch, "steps": steps, "progress": False, "checkpoint_every": 10_000,
        "device": device, "impl": impl, "amp": amp, "num_threads": threads, **(extra or {}),
    })  # fmt: skip


def _step_child(args: dict[str, Any]) -> dict[str, Any]:
    """A paced child: one ``Search.train_step`` per ``go`` line, ``ready`` after each.

    ``args``: impl, amp, size, steps, warmup, threads; optional device (default cpu), batch
    and extra config keys. On CUDA the steps are synchronised and the peak of
    ``torch.cuda.max_memory_allocated`` is reported.
    """
    import torch

    from archtools.bench.supernet import RETAIN_FREED_MEMORY, apply_process_settings
    from archtools.search.trainer import Search

    keep = bool(args.get("retain_memory", RETAIN_FREED_MEMORY))
    settings = apply_process_settings(keep)
    torch.set_num_threads(args["threads"])
    device, batch = args.get("device", "cpu"), args.get("batch", BATCH)
    cuda = device.startswith("cuda")
    total = args["warmup"] + args["steps"]
    walls: list[float] = []
    starts: list[float] = []
    error = None
    base = _rss_mib()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = _search_config(args["size"], total, args["impl"], args["amp"], args["threads"],
                             device, batch,
                             {"keep_freed_memory": keep, **(args.get("extra") or {})})  # fmt: skip
        search: Any = None
        try:
            search = Search(cfg, Path(tmp) / "run")
        except Exception as exc:  # reported, not raised: the other children go on
            error = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
        for s in range(1, total + 2):
            print(json.dumps({"ready": len(walls)}), flush=True)
            if sys.stdin.readline().strip() != "go":
                raise SystemExit(1)
            if s > total:
                break
            if error is not None:
                continue
            starts.append(time.time())
            t = time.perf_counter()
            try:
                search.train_step(s)
                if cuda:
                    torch.cuda.synchronize()
            except Exception as exc:  # e.g. out of memory, or an implementation's crash
                error = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
                continue
            walls.append(time.perf_counter() - t)
        choice = None if search is None else search.impl.as_dict()
        machine = shape = None
        if search is not None:  # what a search of this shape looks the verdict up by
            from archtools.nn.backend import machine_fingerprint
            from archtools.search.implprobe import run_shape

            machine = machine_fingerprint()
            shape = run_shape(search.cfg, search.rt.amp, search.rt.world)
        if search is not None:
            search.lock.release()  # a run releases it at its end; here steps are taken by hand
    timed = walls[args["warmup"] :]
    res = {
        "impl": args["impl"], "amp": args["amp"], "size": args["size"], "batch": batch,
        "device": device, "kind": f"{args['impl']}-{args['amp']}", "threads": args["threads"],
        "step_s": statistics.median(timed) if timed else None, "steps_s": timed,
        "starts": starts, "error": error, "peak_mib": _rss_mib(), "base_mib": base,
        "process_settings": settings, "choice": choice, "machine": machine, "shape": shape,
    }  # fmt: skip
    if cuda:
        res["cuda_peak_bytes"] = torch.cuda.max_memory_allocated()
    return res


def _step_child_cmd(args: dict[str, Any]) -> tuple[list[str], dict[str, str]]:
    cmd = [sys.executable, "-m", "archtools.bench.search", "--step-child", json.dumps(args)]
    return cmd, {**os.environ, "OMP_NUM_THREADS": str(args["threads"])}


def run_step_bench(
    sizes: tuple[int, ...] = SIZES,
    steps: int = 2,
    warmup: int = 1,
    threads: int | None = None,
    variants: tuple[tuple[str, str], ...] = STEP_VARIANTS,
    batch: int = BATCH,
    extra: dict[str, Any] | None = None,
    repeat: int = 1,
) -> dict[str, Any]:
    """The whole search step, naive against fused, float32 and bf16, children in turn.

    ``repeat`` runs the whole set that many times (every size once, then again), each time
    in fresh children. Per size and autocast the result holds each run's ratio of the
    median step times (``speedup``) and the median of the ratios of the steps taken one after
    the other (``speedup_pairs``), and ``lowest``: the lowest of all of them; ``cached``
    lists the verdict files written (:func:`cache_verdicts`). ``batch`` and ``extra`` (more
    config keys, e.g. a restricted ``candidates`` list) are for quick runs; the report's
    figures use the defaults.
    """
    from archtools.bench.supernet import _run_paced, cpu_info

    threads = threads or (os.cpu_count() or 1)
    rows: list[dict[str, Any]] = []
    for run in range(1, repeat + 1):
        for size in sizes:
            group = [{"impl": impl, "amp": amp, "size": size, "steps": steps, "warmup": warmup,
                      "threads": threads, "batch": batch, "extra": extra or {}}
                     for impl, amp in variants]  # fmt: skip
            rows += [{**r, "run": run} for r in _run_paced(group, _step_child_cmd)]
    ratios: dict[str, dict[str, Any]] = {}
    for size in sizes:
        for amp in dict.fromkeys(a for _, a in variants):
            runs = []
            for run in range(1, repeat + 1):
                by = {r["impl"]: r for r in rows
                      if (r["size"], r["amp"], r["run"]) == (size, amp, run)}  # fmt: skip
                timed = {"naive", "fused"} <= set(by)
                if timed and by["naive"]["step_s"] and by["fused"]["step_s"]:
                    pairs = zip(by["naive"]["steps_s"], by["fused"]["steps_s"], strict=False)
                    runs.append({
                        "speedup": by["naive"]["step_s"] / by["fused"]["step_s"],
                        "speedup_pairs": statistics.median(a / b for a, b in pairs),
                    })  # fmt: skip
            if runs:
                low = min(min(r["speedup"], r["speedup_pairs"]) for r in runs)
                ratios[f"{size}-{amp}"] = {**runs[0], "runs": runs, "lowest": low}
    return {"rows": rows, "speedups": ratios, "steps": steps, "warmup": warmup, "batch": batch,
            "threads": threads, "cpu": cpu_info(), "repeat": repeat,
            "cached": cache_verdicts(rows, warmup)}  # fmt: skip


def cache_verdicts(rows: list[dict[str, Any]], warmup: int) -> list[str]:
    """Write each size and autocast's timed steps (every run's) as the cached verdict.

    Only where the naive and fused children report the same machine fingerprint and run
    shape; a child that failed counts as an implementation without steps.

    Returns:
        The files written.
    """
    from archtools.nn.backend import Probe, write_cached

    written = []
    for key in dict.fromkeys((r["size"], r["amp"]) for r in rows):
        by: dict[str, list[dict[str, Any]]] = {"naive": [], "fused": []}
        for r in rows:
            if (r["size"], r["amp"]) == key and r["impl"] in by:
                by[r["impl"]].append(r)
        group = by["naive"] + by["fused"]
        if not by["naive"] or not by["fused"] or any(r.get("shape") is None for r in group):
            continue
        machine, shape = group[0]["machine"], group[0]["shape"]
        if any((r["machine"], r["shape"]) != (machine, shape) for r in group):
            continue
        steps = {impl: tuple(t for r in rs for t in r["steps_s"]) for impl, rs in by.items()}
        errors = {r["impl"]: str(r["error"]) for r in group if r["error"]}
        probe = Probe(steps["naive"], steps["fused"], "bench", warmup=warmup, errors=errors)
        if probe.naive_s or probe.fused_s:
            path = write_cached(machine, shape, probe)
            if path is not None:
                written.append(str(path))
    return written


ALLOCATOR_BATCH = 4
"""The batch of :func:`run_allocator_bench`: ``archtools search``'s default."""
NO_WORSE_MEMORY = 1.02
"""Peak memory with the allocator setting "no worse" than without: at most 2% more."""


def run_allocator_bench(
    sizes: tuple[int, ...] = SIZES,
    steps: int = 2,
    warmup: int = 1,
    threads: int | None = None,
    batch: int = ALLOCATOR_BATCH,
    extra: dict[str, Any] | None = None,
    report: str | Path | None = None,
) -> dict[str, Any]:
    """``archtools search``'s step with and without glibc's allocator kept from unmapping.

    Per size, four children (naive and fused, each with
    :func:`archtools.nn.fused.ops.retain_freed_memory` and without) take their search steps
    in turn, so the machine's drift reaches all four alike; per implementation the figure is
    the median ratio of the paired steps (without over with: above 1, the setting is faster)
    and the peak RSS (``ru_maxrss`` after the steps, less the one after the imports) of each.
    ``adopt`` holds where the setting was faster and its peak at most :data:`NO_WORSE_MEMORY`
    times the one without. With ``report``, :func:`write_allocator_report` writes the sizes
    done after each (a long run cut short keeps what it measured).
    """
    from archtools.bench.supernet import _run_paced, cpu_info

    threads = threads or (os.cpu_count() or 1)
    load = [os.getloadavg()]
    variants = [(impl, keep) for impl in ("naive", "fused") for keep in (False, True)]
    rows: list[dict[str, Any]] = []
    for size in sizes:
        group = [{"impl": impl, "amp": "off", "size": size, "steps": steps, "warmup": warmup,
                  "threads": threads, "batch": batch, "extra": extra or {},
                  "retain_memory": keep} for impl, keep in variants]  # fmt: skip
        got = _run_paced(group, _step_child_cmd)
        rows += [{**r, "retain_memory": keep} for r, (_, keep) in zip(got, variants, strict=True)]
        load.append(os.getloadavg())
        res = _allocator_figures(rows, load, steps, warmup, batch, threads, cpu_info())
        if report is not None:
            write_allocator_report(res, report)
    return res


def _allocator_figures(
    rows: list[dict[str, Any]], load: list[Any], steps: int, warmup: int, batch: int,
    threads: int, cpu: dict[str, Any],
) -> dict[str, Any]:  # fmt: skip
    verdicts = []
    for size in dict.fromkeys(r["size"] for r in rows):
        for impl in ("naive", "fused"):
            by = {r["retain_memory"]: r for r in rows if (r["size"], r["impl"]) == (size, impl)}
            off, on = by[False], by[True]
            if not (off["steps_s"] and on["steps_s"]):
                continue
            pairs = zip(off["steps_s"], on["steps_s"], strict=False)
            ratio = statistics.median(a / b for a, b in pairs)
            peak_off = off["peak_mib"] - off["base_mib"]
            peak_on = on["peak_mib"] - on["base_mib"]
            verdicts.append({
                "size": size, "impl": impl, "ratio": ratio, "peak_off_mib": peak_off,
                "peak_on_mib": peak_on, "settings_on": on["process_settings"],
                "adopt": ratio > 1.0 and peak_on <= NO_WORSE_MEMORY * peak_off,
            })  # fmt: skip
    return {"rows": rows, "verdicts": verdicts, "steps": steps, "warmup": warmup,
            "batch": batch, "threads": threads, "cpu": cpu, "load": load}  # fmt: skip


def write_allocator_report(res: dict[str, Any], path: str | Path) -> None:
    """The Markdown report of :func:`run_allocator_bench` (figures beside it as JSON)."""
    from archtools.bench.flops import machine_line
    from archtools.bench.supernet import cpu_line

    loads = ", ".join(f"{x[0]:.1f}" for x in res["load"])
    lines = [
        "# Benchmark: glibc's allocator setting in `archtools search` (CPU)",
        "",
        f"Generated by `archtools bench search --part allocator` on {machine_line()}.",
        "",
        f"{cpu_line(res['cpu'])}; {res['threads']} torch threads; batch {res['batch']}; "
        f"{res['steps']} timed search steps (`Search.train_step`: weights + architecture step) "
        f"after {res['warmup']} warm-up per child; per size four children (naive, fused; with "
        "and without the setting: `M_MMAP_MAX = 0`, a 1 GiB `M_TRIM_THRESHOLD`) taking their "
        "steps in turn. One-minute load average at the start and after each size: "
        f"{loads} (the machine was shared: the paired ratios are the figure to read).",
        "",
        "| input | impl | keeps freed memory | s / step (median) | steps (s) | peak RSS net "
        "(MiB) | error |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        t = "-" if r["step_s"] is None else f"{r['step_s']:.3f}"
        each = ", ".join(f"{x:.2f}" for x in r["steps_s"])
        net = r["peak_mib"] - r["base_mib"]
        lines.append(f"| {r['size']}x{r['size']} | {r['impl']} | {r['retain_memory']} | {t} "
                     f"| {each} | {net:.0f} | {r['error'] or ''} |")  # fmt: skip
    lines += [
        "",
        "Without / with the setting (median ratio of the paired steps; above 1: faster with "
        f"it) and peak memory; **adopt** where faster and at most {NO_WORSE_MEMORY:.2f}x "
        "the peak:",
        "",
        "| input | impl | ratio | peak without (MiB) | peak with (MiB) | adopt |",
        "|---|---|---|---|---|---|",
    ]
    for v in res["verdicts"]:
        lines.append(f"| {v['size']}x{v['size']} | {v['impl']} | {v['ratio']:.3f} "
                     f"| {v['peak_off_mib']:.0f} | {v['peak_on_mib']:.0f} "
                     f"| {'yes' if v['adopt'] else 'no'} |")  # fmt: skip
    from archtools.bench.supernet import RETAIN_FREED_MEMORY

    lines += ["", f"`archtools search` sets it: {RETAIN_FREED_MEMORY} (its config key "
              "`keep_freed_memory`, default true; `run.json` records it under `allocator`).",
              ""]  # fmt: skip
    atomic_write_text(Path(path).with_suffix(".json"), json.dumps(res, indent=1) + "\n")
    atomic_write_text(path, "\n".join(lines))


def step_report_lines(res: dict[str, Any]) -> list[str]:
    """The Markdown section of :func:`run_step_bench`'s figures."""
    from archtools.bench.supernet import cpu_line

    lines = [
        "## The whole search step: fused against naive, float32 and bf16",
        "",
        f"`archtools bench search --part impl`: {cpu_line(res['cpu'])}; {res['threads']} torch "
        f"threads; batch {res.get('batch', BATCH)}; {res.get('repeat', 1)} run(s), each the "
        f"median of {res['steps']} timed steps after {res['warmup']} "
        "warm-up per child; a step is `Search.train_step` (weights step + architecture step, "
        "traces written), the children of a size taking their steps in turn, with the process "
        "settings of `archtools search`.",
        "",
        "| run | input | impl | native kernels | amp | s / step (median) | steps (s) "
        "| peak RSS (MiB) | error |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        t = "-" if r["step_s"] is None else f"{r['step_s']:.3f}"
        each = ", ".join(f"{x:.2f}" for x in r.get("steps_s", []))
        native = (r.get("choice") or {}).get("native")
        on = "-" if native is None else ("yes" if native else "no")
        err = r["error"] or ""
        lines.append(f"| {r.get('run', 1)} | {r['size']}x{r['size']} | {r['impl']} | {on} "
                     f"| {r['amp']} | {t} | {each} | {r['peak_mib']:.0f} | {err} |")  # fmt: skip
    lines.append("")
    lines += [
        "Naive / fused per input and autocast: each run's ratio of the median step times, "
        "then (in brackets) the median ratio of the steps taken one after the other; "
        "**lowest** is the lowest of them all: fused is faster where it is above 1 (each "
        "size's steps are also this machine's cached verdict for `impl: auto`).",
        "",
        "| input | amp | runs: ratio (paired) | lowest | faster |",
        "|---|---|---|---|---|",
    ]
    for key, v in res["speedups"].items():
        size, amp = key.split("-")
        runs = v.get("runs", [v])
        each = "; ".join(f"{r['speedup']:.2f} ({r['speedup_pairs']:.2f})" for r in runs)
        low = v.get("lowest", min(v["speedup"], v["speedup_pairs"]))
        faster = "fused" if low > 1 else "naive"
        lines.append(f"| {size}x{size} | {amp} | {each} | **{low:.2f}** | {faster} |")
    lines.append("")
    return lines


def write_search_report(
    res: dict[str, Any] | None, path: str | Path, step: dict[str, Any] | None = None
) -> None:
    """Write the Markdown report: the discrete comparison (``res``), the implementations
    (``step``: :func:`run_step_bench`), or both; the figures beside it as JSON (the same
    name, ``.json``)."""
    from archtools.bench.flops import machine_line

    lines = [
        "# Benchmark: the supernet search step (CPU)",
        "",
        "Generated by `archtools bench search` on " + machine_line() + ".",
        "",
    ]
    if step is not None:
        lines += step_report_lines(step)
    if res is not None:
        lines += _discrete_lines(res)
    figures = {"impl": step, "discrete": res}
    atomic_write_text(Path(path).with_suffix(".json"), json.dumps(figures, indent=1) + "\n")
    atomic_write_text(path, "\n".join(lines))


def _discrete_lines(res: dict[str, Any]) -> list[str]:
    lines = [
        "## The naive supernet search step against discrete networks",
        "",
        f"torch threads: {res['threads']}; batch {BATCH}; {res['steps']} timed steps after "
        f"{res['warmup']} warm-up per configuration, each in a fresh interpreter. Peak memory: "
        "`ru_maxrss` at the end minus just after the imports (model, optimiser state, data, "
        "activations).",
        "",
        "A supernet step is the trainer's whole search step with `impl: naive` (weights step on "
        "a train batch + architecture step on a validation batch: two forward/backward passes "
        "through all 304 candidate blocks and all four fusions); a discrete step is one "
        "training step. The discrete networks are drawn uniformly among those within 1 % below "
        "the supernet's expected FLOPs at the start of a search (`discrete-start`, every gate "
        "g(1) = 0.909) and at its default budget (`discrete-budget`, 40 % of the supernet).",
        "",
        "| input | network | GFLOPs (fwd) | params (M) | s / step | steps / s | x supernet "
        "time | setup (MiB) | peak (MiB) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        lines.append(
            f"| {r['size']}x{r['size']} | {r['kind']} | {r['flops_g']:.4f} | {r['params_m']:.2f} "
            f"| {r['step_s']:.3f} | {r['steps_per_s']:.3f} | {r['time_vs_supernet']:.3f} "
            f"| {r['setup_mib']:.0f} | {r['peak_mib']:.0f} |"
        )
    lines += [
        "",
        "GFLOPs of the supernet: every candidate and fusion (what a naive step computes); its "
        "expected FLOPs at the start of a search are those of `discrete-start`. The machine is "
        "shared with other jobs, so times are indicative; the ratios within a size are the "
        "figure to read.",
        "",
    ]
    return lines


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--step-child":
        print(json.dumps(_step_child(json.loads(sys.argv[2]))))
    elif len(sys.argv) == 3 and sys.argv[1] == "--child":
        kind, size, steps, warmup, threads = json.loads(sys.argv[2])
        print(json.dumps(_child(kind, int(size), int(steps), int(warmup), int(threads))))
    else:
        sys.stderr.write("usage: archtools bench search (this module runs its children)\n")
        raise SystemExit(2)
