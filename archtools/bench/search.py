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
uniform) and at its end (the default budget, 40 % of the supernet). Figures go to
``reports/bench-search.md``.

Example:
    >>> t = expected_targets(64)
    >>> 0.4 < t["discrete-budget"] / t["discrete-start"] < 0.5
    True
"""

from __future__ import annotations

import json
import os
import resource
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
    from archtools.space import Arch
    from archtools.budget.sampler import sample_under_budget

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
            "checkpoint_every": 10_000, "device": "cpu"}  # fmt: skip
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


def write_search_report(res: dict[str, Any], path: str | Path) -> None:
    """Write the Markdown report."""
    from archtools.bench.flops import machine_line

    lines = [
        "# Benchmark: naive supernet search step vs discrete networks (CPU)",
        "",
        "Generated by `archtools bench search` on " + machine_line() + f"; torch threads: "
        f"{res['threads']}; batch {BATCH}; {res['steps']} timed steps after {res['warmup']} "
        "warm-up per configuration, each in a fresh interpreter. Peak memory: `ru_maxrss` at "
        "the end minus just after the imports (model, optimiser state, data, activations).",
        "",
        "A supernet step is the trainer's whole search step (weights step on a train batch + "
        "architecture step on a validation batch: two forward/backward passes through all 304 "
        "candidate blocks and all four fusions); a discrete step is one training step. The "
        "discrete networks are drawn uniformly among those within 1 % below the supernet's "
        "expected FLOPs at the start of a search (`discrete-start`, every gate g(1) = 0.909) "
        "and at its default budget (`discrete-budget`, 40 % of the supernet).",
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
        "figure to read. Making the supernet step fast is a separate issue.",
        "",
    ]
    atomic_write_text(path, "\n".join(lines))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--child":
        kind, size, steps, warmup, threads = json.loads(sys.argv[2])
        print(json.dumps(_child(kind, int(size), int(steps), int(warmup), int(threads))))
    else:
        sys.stderr.write("usage: archtools bench search (this module runs its children)\n")
        raise SystemExit(2)
