"""The GPU check: the paper's search size on one CUDA device, resume after a kill, DDP.

``archtools bench gpu`` (about 5-8 minutes on one H100 without part 4, which was added since
and has not run on a GPU: its 20 networks are built on the host, about a second each here):

1. **Steps**: the whole search step (:meth:`archtools.search.trainer.Search.train_step`,
   weights + architecture step) at 512 x 512, batch 8 and 16, under bf16 and fp16 autocast,
   with ``impl: naive`` and ``impl: fused`` (the default, ``auto``, resolves to one of the two:
   the report says which, :func:`archtools.nn.backend.choose_impl`), each configuration in a
   fresh interpreter alone on the device (:func:`archtools.bench.search._step_child`): median
   step time and ``torch.cuda.max_memory_allocated``, beside the ``archtools memory``
   estimate (:func:`archtools.flops.memplan.plan_memory` for naive,
   :func:`archtools.search.memory.fused_memory` for fused). A configuration that runs out
   of memory is reported as such.
2. **Kill and resume**: ``archtools search`` as a subprocess, a 40-step polarized search at
   512 x 512, sent SIGTERM once its trace holds step 20 (SIGKILL if it has not ended 120 s
   later), then ``archtools search --resume``; every step must appear exactly once in
   ``scalars.csv``.
3. **DDP**: with two GPUs or more, the same search for 10 steps under
   ``torchrun --nproc_per_node 2``.
4. **Latency on CUDA** (:func:`latency_rows`): 20 architectures at 512 x 512 drawn as
   ``archtools latency correlate`` draws them (half uniform, a quarter under each of the paper's
   two budgets, :func:`archtools.deploy.correlate.sample_archs`), each measured end to end at
   batch 1 by ``archtools latency measure --backend torch --device cuda`` (CUDA events,
   each run waited for), and the Spearman and Kendall correlation of every FLOPs dialect and
   of params with that latency. No latency table is built on the GPU (the tables time parts
   on ONNX Runtime's CPU build).

Without a CUDA device it does nothing (the CLI says so in one line and exits 0). The dry mode
(``dry_run=True``, on the CPU) runs every part at a tiny size: 32 x 32, batch 2, bf16 only
(fp16 needs CUDA), a space of two candidates per layer, 2 search steps killed at step 1; it is
what the tests run.

Example:
    >>> DRY.size, DRY.steps, DRY.kill_at, FULL.size
    (32, 2, 1, 512)
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from archtools.io import atomic_write_text


@dataclass(frozen=True)
class GpuBenchSize:
    """What the check runs: sizes, batches, AMP modes, search length, kill step; the latency
    part's architectures and timed runs each."""

    size: int
    batches: tuple[int, ...]
    amps: tuple[str, ...]
    steps: int
    kill_at: int
    timed_steps: int
    warmup: int
    search_batch: int
    ddp_steps: int
    extra: dict[str, Any] = field(default_factory=dict)
    latency_n: int = 20
    latency_runs: int = 30


FULL = GpuBenchSize(512, (8, 16), ("bf16", "fp16"), 40, 20, 3, 2, 8, 10)
DRY_CANDIDATES = ["k3_e1_g3", "skip"]
DRY = GpuBenchSize(32, (2,), ("bf16",), 2, 1, 1, 0, 2, 2, {"candidates": DRY_CANDIDATES},
                   latency_n=4, latency_runs=2)  # fmt: skip
KILL_GRACE_S = 120.0
DRY_NOTE = (
    "**Nothing in this report was measured on a GPU.** It is the CPU dry mode's output, "
    "`archtools bench gpu --dry-run`: every part at a tiny size (32x32, batch 2, bf16 autocast, "
    "a space of two candidates per layer, a 2-step search sent SIGTERM at step 1 and resumed, "
    "4 networks' latency on the wall clock). On a CUDA machine `archtools bench gpu` runs the "
    "full check (512x512, batch 8 and 16, bf16 and fp16, naive and fused; a 40-step search "
    "killed at step 20 and resumed; 2-process DDP with two GPUs; 20 networks' latency by CUDA "
    "events) and rewrites this file; without CUDA and without `--dry-run` it prints one line "
    "and exits 0."
)
"""What a dry run's report says first."""


def default_impl() -> str:
    """The ``impl`` setting a search uses when its config does not say (the config's default)."""
    from archtools.search.config import SearchConfig

    return str(SearchConfig.model_fields["impl"].default)


def default_choice(device: str) -> dict[str, Any]:
    """What the default setting resolves to on ``device`` (float32 parameters)."""
    from archtools.nn.backend import choose_impl

    return choose_impl(device, requested=default_impl()).as_dict()


def _estimate(size: int, batch: int, amp: str, impl: str, extra: dict[str, Any],
              device: str = "cpu") -> int | None:  # fmt: skip
    """The estimate (bytes) of the step's memory, as ``archtools memory`` gives it: the naive
    implementation's analytic plan; the fused one's state plus its kept tensors counted on
    ``device`` at two small batches (:func:`archtools.search.memory.fused_memory`, the
    default ``activations: lean``)."""
    from archtools.flops.memplan import plan_memory
    from archtools.search.memory import fused_memory
    from archtools.space.arch import mask_from_names
    from archtools.space.macro import NUM_LAYERS

    allowed = None
    if "candidates" in extra:
        allowed = [mask_from_names(list(extra["candidates"]))] * NUM_LAYERS
    if impl == "fused":
        return int(fused_memory(size, size, batch, allowed=allowed, amp=amp,
                                device=device)["total_bytes"])  # fmt: skip
    return plan_memory(size, size, batch, amp=amp, allowed=allowed).total_bytes


def step_rows(sz: GpuBenchSize, device: str) -> list[dict[str, Any]]:
    """Part 1: each (impl, batch, amp) alone in a fresh child."""
    from archtools.bench.search import _step_child_cmd
    from archtools.bench.supernet import _run_paced

    rows = []
    impls = ["naive", "fused"]  # the default resolves to one of them (default_choice)
    for batch in sz.batches:
        for amp in sz.amps:
            for impl in impls:
                args = {"impl": impl, "amp": amp, "size": sz.size, "steps": sz.timed_steps,
                        "warmup": sz.warmup, "threads": os.cpu_count() or 1, "device": device,
                        "batch": batch, "extra": sz.extra}  # fmt: skip
                (row,) = _run_paced([args], _step_child_cmd)
                row["estimate_bytes"] = _estimate(sz.size, batch, amp, impl, sz.extra, device)
                rows.append(row)
    return rows


def latency_rows(sz: GpuBenchSize, device: str) -> dict[str, Any]:
    """Part 4: sampled architectures measured end to end on ``device``, and how each FLOPs
    dialect and params rank them (:func:`archtools.deploy.correlate.rank_stats`).

    On CUDA each run is timed by CUDA events (the ``cuda`` clock); on the CPU (the dry run) by
    the wall clock.
    """
    from archtools.deploy.correlate import (
        COST_PREDICTORS,
        cost_columns,
        rank_stats,
        sample_archs,
    )
    from archtools.deploy.latency import measure_spec
    from archtools.flops.tables import DEFAULT_KEYPOINTS
    from archtools.spec import ArchSpec

    runs, k = sz.latency_runs, DEFAULT_KEYPOINTS
    clock = "wall" if device == "cpu" else "cuda"
    rows, line = [], ""
    for kind, a in sample_archs(sz.latency_n, sz.size, sz.size, k, seed=0):
        spec = ArchSpec.from_arch(a, height=sz.size, width=sz.size, keypoints=k)
        m = measure_spec(spec, "torch", device=device, clock=clock, warmup=min(3, runs),
                         min_runs=runs, max_runs=runs, max_seconds=10.0)  # fmt: skip
        rows.append({"kind": kind, "compact_id": a.compact_id(),
                     "measured_ms": m.timing.median_ms, "p90_ms": m.timing.p90_ms,
                     "wall_ms": m.timing.wall_median_ms,
                     **cost_columns(a, sz.size, sz.size, k)})  # fmt: skip
        line = m.machine_line
    return {"n": len(rows), "clock": clock, "runs": runs, "size": sz.size, "rows": rows,
            "stats": rank_stats(rows, COST_PREDICTORS), "machine_line": line}  # fmt: skip


def _search_cmd(out: Path, sz: GpuBenchSize, device: str, amp: str) -> list[str]:
    sets = [f"device={device}", f"amp={amp}", "checkpoint_every=5", "log_every=1",
            "gate=polarized"]  # fmt: skip
    if "candidates" in sz.extra:
        sets.append("candidates=[" + ", ".join(sz.extra["candidates"]) + "]")
    cmd = [sys.executable, "-m", "archtools", "search", "--out", str(out), "--resolution",
           f"{sz.size}x{sz.size}", "--steps", str(sz.steps), "--batch-size",
           str(sz.search_batch), "--no-progress", "--format", "json"]  # fmt: skip
    for s in sets:
        cmd += ["--set", s]
    return cmd


def logged_steps(run_dir: Path) -> list[int]:
    """The ``step`` column of a run's ``scalars.csv`` (empty while it does not exist)."""
    path = run_dir / "scalars.csv"
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return [int(r["step"]) for r in csv.DictReader(f) if r.get("step")]


def kill_and_resume(sz: GpuBenchSize, device: str, amp: str) -> dict[str, Any]:
    """Part 2: SIGTERM at step ``kill_at``, ``--resume``, every step logged exactly once."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = _search_cmd(out, sz, device, amp)
        t0 = time.perf_counter()
        with tempfile.TemporaryFile("w+") as err:
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, text=True)
            try:
                while proc.poll() is None and max(logged_steps(out), default=0) < sz.kill_at:
                    time.sleep(0.2)
                seen_at_kill = max(logged_steps(out), default=0)
                signal_name = "SIGTERM"
                proc.send_signal(signal.SIGTERM)
                try:
                    first_rc = proc.wait(timeout=KILL_GRACE_S)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    signal_name, first_rc = "SIGKILL", proc.wait()
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            err.seek(0)
            first_err = err.read().strip().splitlines()[-1:]
        first_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        resumed = subprocess.run([*cmd, "--resume"], capture_output=True, text=True)
        steps = logged_steps(out)
        want = list(range(1, sz.steps + 1))
        return {
            "steps": sz.steps, "kill_at": sz.kill_at, "signal": signal_name,
            "logged_at_kill": seen_at_kill, "first_rc": first_rc,
            "first_stderr": first_err[0] if first_err else "", "first_s": first_s,
            "resume_rc": resumed.returncode, "resume_s": time.perf_counter() - t1,
            "resume_stderr": (resumed.stderr.strip().splitlines() or [""])[-1],
            "logged_steps": steps, "every_step_once": sorted(steps) == want,
        }  # fmt: skip


def ddp_run(sz: GpuBenchSize, amp: str) -> dict[str, Any]:
    """Part 3: a 2-process search under torchrun (only with two GPUs or more)."""
    import torch

    n = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if n < 2:
        return {"skipped": f"{n} GPU(s): DDP needs 2"}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        short = GpuBenchSize(**{**sz.__dict__, "steps": sz.ddp_steps})
        cmd = _search_cmd(out, short, "cuda", amp)
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               "--nproc_per_node", "2", "-m", *cmd[2:]]  # fmt: skip
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        return {
            "world": 2, "steps": sz.ddp_steps, "rc": proc.returncode,
            "wall_s": time.perf_counter() - t, "logged_steps": logged_steps(out),
            "stderr": (proc.stderr.strip().splitlines() or [""])[-1],
        }  # fmt: skip


def run_gpu_bench(dry_run: bool = False) -> dict[str, Any]:
    """Run the check; ``{"skipped": ...}`` without CUDA (unless ``dry_run``: then on the CPU)."""
    import torch

    from archtools.bench.supernet import cpu_info

    cuda = torch.cuda.is_available()
    if not cuda and not dry_run:
        return {"skipped": "no CUDA device: archtools bench gpu did nothing"}
    sz = DRY if dry_run else FULL
    device = "cuda" if cuda and not dry_run else "cpu"
    name = torch.cuda.get_device_name(0) if device == "cuda" else "CPU (dry run)"
    total = torch.cuda.get_device_properties(0).total_memory if device == "cuda" else None
    t = time.perf_counter()
    res: dict[str, Any] = {
        "dry_run": dry_run, "device": device, "device_name": name, "device_bytes": total,
        "torch": torch.__version__, "cpu": cpu_info(), "default_impl": default_impl(),
        "default_choice": default_choice(device),
        "size": sz.size,
    }  # fmt: skip
    res["steps"] = step_rows(sz, device)
    res["resume"] = kill_and_resume(sz, device, sz.amps[0])
    res["ddp"] = ddp_run(sz, sz.amps[0]) if device == "cuda" else {"skipped": "CPU dry run"}
    res["latency"] = latency_rows(sz, device)
    res["wall_s"] = time.perf_counter() - t
    return res


def _gib(b: float | None) -> str:
    return "-" if b is None else f"{b / 2**30:.2f}"


def write_gpu_report(res: dict[str, Any], path: str | Path, notes: str = "") -> None:
    """Write ``reports/bench-gpu.md`` (atomically)."""
    from archtools.bench.supernet import cpu_line

    title = "dry run on the CPU (no GPU)" if res["dry_run"] else res["device_name"]
    lines = [
        f"# GPU check: {title}",
        "",
        f"Generated by `archtools bench gpu{' --dry-run' if res['dry_run'] else ''}`: device "
        f"{res['device_name']} ({_gib(res['device_bytes'])} GiB); torch {res['torch']}; "
        f"{cpu_line(res['cpu'])}; default implementation `{res['default_impl']}`, here "
        f"`{res['default_choice']['impl']}` ({res['default_choice']['reason']}); "
        f"{res['wall_s']:.0f} s in all.",
        "",
    ]
    if res["dry_run"]:
        lines += [DRY_NOTE, ""]
    if notes:
        lines += [notes, ""]
    lines += [
        f"## Search steps at {res['size']}x{res['size']}",
        "",
        "| impl | batch | amp | s / step | max_memory_allocated (GiB) | estimate (GiB) | "
        "measured / estimate | error |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in res["steps"]:
        peak, est = r.get("cuda_peak_bytes"), r.get("estimate_bytes")
        ratio = f"{peak / est:.2f}" if peak and est else "-"
        t = "-" if r["step_s"] is None else f"{r['step_s']:.3f}"
        lines.append(f"| {r['impl']} | {r['batch']} | {r['amp']} | {t} | {_gib(peak)} | "
                     f"{_gib(est)} | {ratio} | {r['error'] or ''} |")  # fmt: skip
    rr = res["resume"]
    lines += [
        "",
        "Estimates: `archtools memory` (parameters, gradients, AdamW; the naive "
        "implementation's saved activations modelled, no recomputation; the fused one's kept "
        "tensors counted on the device at two small batches and extended linearly).",
        "",
        "## Kill and resume",
        "",
        f"`archtools search`, {rr['steps']} steps, sent {rr['signal']} once its trace held step "
        f"{rr['kill_at']} (it held {rr['logged_at_kill']}; exit {rr['first_rc']}, "
        f"{rr['first_s']:.1f} s), then `--resume` (exit {rr['resume_rc']}, "
        f"{rr['resume_s']:.1f} s): every step logged exactly once: **{rr['every_step_once']}** "
        f"(steps in `scalars.csv`: {rr['logged_steps']}).",
        "",
        "## DDP",
        "",
    ]
    d = res["ddp"]
    if "skipped" in d:
        lines.append(f"Not run: {d['skipped']}.")
    else:
        lines.append(f"2 processes, {d['steps']} steps: exit {d['rc']}, {d['wall_s']:.1f} s, "
                     f"steps logged {d['logged_steps']}.")  # fmt: skip
    lat = res.get("latency")
    if lat is not None:
        ms = sorted(r["measured_ms"] for r in lat["rows"])
        lines += [
            "",
            "## Latency: FLOPs and params against measured milliseconds",
            "",
            f"{lat['n']} architectures at {lat['size']}x{lat['size']} (half uniform, a quarter "
            f"under each of the paper's budgets), torch eager, batch 1, {lat['runs']} runs each "
            f"on the {lat['clock']} clock (median); {lat['machine_line']}; measured "
            f"{ms[0]:.3f}-{ms[-1]:.3f} ms.",
            "",
            "| predictor | Spearman | Kendall |",
            "|---|---|---|",
        ]
        lines += [f"| {r['predictor']} | {r['spearman']:.3f} | {r['kendall']:.3f} |"
                  for r in lat["stats"]]  # fmt: skip
    lines.append("")
    atomic_write_text(path, "\n".join(lines))
