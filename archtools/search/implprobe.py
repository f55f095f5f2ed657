"""``impl: auto`` by measurement: time both supernet implementations at the run's own shape.

Before its first step a search with ``impl: auto`` on the CPU (rank 0 under DDP) builds the
supernet twice, fused and then naive, and takes :data:`~archtools.nn.backend.PROBE_WARMUP`
untimed weights step and then up to :data:`~archtools.nn.backend.PROBE_STEPS` timed search
steps of each (a weights step, AdamW on the weights, and an architecture step, the alphas'
gradients of the task loss plus the FLOPs hinge, AdamW on the alphas; the second gets one
timed step only when that one took over :data:`CLEARLY_SLOWER` times the first's median) on
the run's first train and validation batches: the run's input size, per-process batch,
candidates and fusions, gate, ``activations``, autocast, torch threads and native build. The
faster median step decides (:func:`~archtools.nn.backend.choose_impl`), and the figures are
kept in the cache (:func:`~archtools.nn.backend.write_cached`), so a later run of the same
shape on the same machine reads them instead (``run.json``'s ``impl.probe`` says which:
``cached``). Every other rank takes rank 0's verdict (one ``all_gather_object``). The
probe's random draws (initial weights, the Gumbel samples) are taken from a forked
generator, so a run is the same from its seed whether the verdict was timed or read. A
resumed run keeps the choice its ``run.json`` recorded; a run of fewer than
:data:`PROBE_MIN_STEPS` steps times nothing (a cached verdict, else naive).

The cost, once per machine and shape (default config, batch 4, every candidate, 2 threads,
a 2-core AVX2 EPYC shared with other jobs, load average ~10): 160 s at 64x64, 4.8% of the
200-step run it chose fused for; 591 s at 128x128, 3.5%.

Example:
    >>> from archtools.search.config import build_search_config
    >>> shape = run_shape(build_search_config({"height": 64, "width": 64}).resolved(), "off", 1)
    >>> shape["height"], shape["batch_size"], shape["amp"], len(shape["allowed"])
    (64, 4, 'off', 16)
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from archtools.errors import ArchtoolsError
from archtools.flops import space_costs
from archtools.io import loads_json, read_text_file
from archtools.nn.backend import (
    PROBE_STEPS,
    PROBE_WARMUP,
    ImplChoice,
    Probe,
    choose_impl,
    machine_fingerprint,
    normalize_impl,
    read_cached,
    write_cached,
)
from archtools.nn.supernet import Supernet
from archtools.search.config import SearchConfig
from archtools.search.objective import FlopsTerm, flops_penalty, heatmap_loss
from archtools.search.runtime import Runtime

Batch = tuple[Tensor, Tensor, Tensor]
"""Images, target heatmaps, keypoint weights (what ``split.batch`` returns)."""
Clock = Callable[[], float]
CLEARLY_SLOWER = 1.5
"""An implementation whose first timed step takes over this times the other's median gets
no second one."""
PROBE_MIN_STEPS = 100
"""A run of fewer steps does not time both (the probe's six steps would cost it more than
5%): it takes a cached verdict where there is one, else naive."""


def run_shape(cfg: SearchConfig, amp: str, world: int) -> dict[str, Any]:
    """What of a run the speed of a step depends on (the cache key's run part)."""
    space = cfg.space()
    return {
        "height": cfg.height, "width": cfg.width, "batch_size": cfg.batch_size,
        "keypoints": cfg.keypoints, "allowed": list(space.allowed),
        "fusions": list(space.fusions), "gate": cfg.gate, "activations": cfg.activations,
        "amp": amp, "compile": cfg.compile, "task_loss": cfg.task_loss, "world": world,
    }  # fmt: skip


def _steps(
    cfg: SearchConfig,
    rt: Runtime,
    impl: str,
    batches: tuple[Batch, Batch],
    warmup: int,
    steps: int,
    clock: Clock,
    beat: float | None = None,
) -> tuple[list[float], list[float]]:
    """``warmup`` weights steps, then up to ``steps`` search steps of one implementation.

    The timed steps stop after the first where it takes over :data:`CLEARLY_SLOWER` times
    ``beat`` (the other implementation's median step). Returns the warm-up and the timed
    steps' durations (by ``clock``).
    """
    choice = choose_impl(rt.device, torch.float32, impl, cfg.activations)
    sn = Supernet(cfg.keypoints, cfg.space(), gate=cfg.gate, alpha_init=cfg.alpha_init,
                  impl=choice, activations=cfg.activations).to(rt.device)  # fmt: skip
    assert cfg.eps_start is not None and cfg.budget_gflops is not None
    sn.eps, sn.tau = cfg.eps_start, cfg.tau_start
    budget = float(cfg.budget_gflops)
    flops = FlopsTerm(space_costs(cfg.height, cfg.width, cfg.keypoints, cfg.convention))
    weights = list(sn.weight_parameters())
    opt_w = torch.optim.AdamW(weights, lr=cfg.lr_weights, weight_decay=cfg.weight_decay)
    opt_a = torch.optim.AdamW(sn.arch_parameters(), lr=cfg.lr_arch_start)
    (x, y, vis), (xv, yv, visv) = batches
    sn.train()

    def weights_step() -> None:
        opt_w.zero_grad(set_to_none=True)
        with rt.autocast():
            out = sn(x)
        heatmap_loss(out, y, vis, cfg.task_loss).backward()
        nn.utils.clip_grad_norm_(weights, cfg.grad_clip)
        opt_w.step()

    def search_step() -> None:
        weights_step()
        p = sn.fusion_weights(sample=True)
        with rt.autocast():
            out = sn(xv, fusion_weights=p)
        hinge = flops_penalty(flops(sn.candidate_weights(), p), budget,
                              cfg.lambda_start, cfg.flops_unit)  # fmt: skip
        params = sn.arch_parameters()
        grads = torch.autograd.grad(heatmap_loss(out, yv, visv, cfg.task_loss) + hinge, params)
        for prm, g in zip(params, grads, strict=True):
            prm.grad = g
        nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt_a.step()

    def timed(step: Callable[[], None]) -> float:
        t0 = clock()
        step()
        if rt.device.type == "cuda":
            torch.cuda.synchronize(rt.device)
        return clock() - t0

    warm = [timed(weights_step) for _ in range(warmup)]  # first calls: allocation, primitives
    times: list[float] = []
    for _ in range(steps):
        times.append(timed(search_step))
        if beat is not None and times[0] > CLEARLY_SLOWER * beat:
            break
    return warm, times


def probe(
    cfg: SearchConfig,
    rt: Runtime,
    batches: Callable[[], tuple[Batch, Batch]],
    *,
    clock: Clock = time.perf_counter,
    warmup: int = PROBE_WARMUP,
    steps: int = PROBE_STEPS,
) -> Probe:
    """Time the search steps of each implementation, fused first, then naive.

    Each gets ``warmup`` untimed weights steps (its first calls: allocation, oneDNN's
    primitives), then ``steps`` timed weight + architecture steps; the second stops after
    its first timed step when that is over :data:`CLEARLY_SLOWER` times the first's median
    (a second step could not turn the verdict).

    Args:
        cfg: the resolved search config.
        rt: the run's device and AMP.
        batches: returns the (train, validation) batches the steps run on.
        clock: the timer (seconds; a test passes its own).
        warmup: warm-up weights steps of each.
        steps: timed search steps of each (at most).

    Returns:
        The :class:`~archtools.nn.backend.Probe` (not cached: :func:`decide_impl` caches).
    """
    wall = time.perf_counter()
    timed: dict[str, tuple[float, ...]] = {}
    warm: dict[str, tuple[float, ...]] = {}
    errors: dict[str, str] = {}
    devices = [rt.device] if rt.device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):  # the run's random draws are not touched
        data = batches()
        beat = None
        for impl in ("fused", "naive"):
            try:
                w, got = _steps(cfg, rt, impl, data, warmup, steps, clock, beat)
                warm[impl], timed[impl] = tuple(w), tuple(got)
                beat = statistics.median(got)
            except (RuntimeError, ArchtoolsError) as exc:  # e.g. out of memory
                errors[impl] = f"{type(exc).__name__}: {exc}".splitlines()[0][:200]
                warm[impl] = timed[impl] = ()
    return Probe(timed["naive"], timed["fused"], "probe", False, None,
                 round(time.perf_counter() - wall, 3), warmup, errors,
                 warm["naive"], warm["fused"])  # fmt: skip


def _resumed_choice(run_dir: Path) -> dict[str, Any] | None:
    """The ``impl`` a resumed run's ``run.json`` recorded (None where there is none)."""
    path = run_dir / "run.json"
    if not path.is_file():
        return None
    try:
        got = loads_json(read_text_file(path, "run summary"), str(path)).get("impl")
    except (ArchtoolsError, AttributeError):
        return None
    if isinstance(got, dict) and got.get("impl") in ("naive", "fused"):
        return got
    return None


def decide_impl(
    cfg: SearchConfig,
    rt: Runtime,
    batches: Callable[[], tuple[Batch, Batch]],
    *,
    total: int = PROBE_MIN_STEPS,
    resumed: Path | None = None,
    clock: Clock = time.perf_counter,
) -> ImplChoice:
    """The run's :class:`~archtools.nn.backend.ImplChoice`: requested, cached or timed now.

    ``naive`` and ``fused`` are taken as asked and nothing is timed; so on a GPU. For
    ``auto`` on the CPU: a resumed run (``resumed``: its run directory) keeps its recorded
    choice; otherwise rank 0 reads the cached verdict for this machine and shape, or, for a
    run of at least :data:`PROBE_MIN_STEPS` steps, times both (:func:`probe`) and caches the
    figures (a shorter run without a verdict is naive); every rank takes rank 0's.

    Args:
        cfg: the resolved search config.
        rt: the run's runtime (device, AMP, rank, world).
        batches: the (train, validation) batches to time on (called only when timing).
        total: the run's steps.
        resumed: the run directory of a resumed run.
        clock: the timer (:func:`probe`).
    """
    req = normalize_impl(cfg.impl)
    if req != "auto" or rt.device.type != "cpu":
        return choose_impl(rt.device, torch.float32, req, cfg.activations)
    if resumed is not None and (before := _resumed_choice(resumed)) is not None:
        kept = choose_impl(rt.device, torch.float32, before["impl"], cfg.activations)
        why = f"auto: kept from the run resumed ({before.get('reason', '')})"
        return dataclasses.replace(kept, reason=why, requested="auto", probe=before.get("probe"))
    measured: Probe | None = None
    if rt.is_main:
        machine, shape = machine_fingerprint(), run_shape(cfg, rt.amp, rt.world)
        measured = read_cached(machine, shape)
        if measured is None and total >= PROBE_MIN_STEPS:
            measured = probe(cfg, rt, batches, clock=clock)
            where = write_cached(machine, shape, measured)
            cached_at = None if where is None else str(where)
            measured = dataclasses.replace(measured, cache_file=cached_at)
    if rt.world > 1:
        got = rt.gather_objects(measured)[0]  # rank 0's verdict (or none), on every rank
        measured = got if isinstance(got, Probe) else None
    if measured is None:
        why = (f"auto: nothing measured for this shape, and a run of {total} steps is too "
               f"short to time both (from {PROBE_MIN_STEPS} steps): naive")  # fmt: skip
        naive = choose_impl(rt.device, torch.float32, "naive", cfg.activations)
        return dataclasses.replace(naive, reason=why, requested="auto")
    return choose_impl(rt.device, torch.float32, "auto", cfg.activations, probe=measured)
