"""Benchmark: the naive supernet step against the fast one, and the step after pruning.

Every figure comes from a fresh interpreter (``python -m archtools.bench.supernet --child``)
so that its peak memory is its own. A child builds the all-candidates network
(``Network(None, K)``, seeded: both implementations start from the same weights), draws the
same seeded images and target heatmaps, and times training steps: forward with polarized gate
weights of ``alpha`` (all 1, ``eps`` 0.1) and uniform fusion weights, MSE task loss, backward
to every weight and to ``alpha``. Memory: ``ru_maxrss`` at the end (gross) and minus the RSS
just after building model and data (net: activations, gradients, workspace); on CUDA
``torch.cuda.max_memory_allocated``. The first step's output and gradients of the naive and the
fast child are compared (``same_result``: every tensor within 1e-3 relative L2 error).

After pruning: the fast network with every layer pruned to the same 3 seeded survivors (by a
:class:`~archtools.search.prune.CandidatePruner`) against a network that holds only those
survivors (fast, and naive), same inputs.

Example:
    >>> s = survivors(3, seed=0)
    >>> len(s), all(len(x) == 3 for x in s)
    (16, True)
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

from archtools.io import atomic_write_text
from archtools.search.config import SearchConfig
from archtools.space.candidates import CANDIDATE_NAMES, get_candidate
from archtools.space.macro import NUM_LAYERS

KEYPOINTS = 9
EPS = 0.1
SAME_RTOL = 1e-2
KINDS = ("naive", "fast", "pruned", "survivors", "survivors-naive")
DEFAULT_STEPS = 4
"""Timed steps per implementation (their median is the step time)."""
DEFAULT_WARMUP = 2
"""Untimed steps per child first: the second step of a fresh process still runs up to 1.5x
slower than later ones."""
RETAIN_FREED_MEMORY: bool = SearchConfig.model_fields["keep_freed_memory"].default
"""Whether the bench children set glibc's allocator to keep freed memory
(:func:`archtools.nn.fused.ops.retain_freed_memory`): what ``archtools search`` does by default
(its config key ``keep_freed_memory``), so the figures are what a search gets
(``reports/bench-allocator.md`` measures the setting on its own)."""


def apply_process_settings(retain_memory: bool = RETAIN_FREED_MEMORY) -> dict[str, Any]:
    """The process settings of a bench child (those of ``archtools search``, by default).

    ``retain_memory`` True sets glibc's allocator to keep freed memory (a measurement of that
    setting alone); the default leaves the allocator as ``archtools search`` does.
    """
    done = False
    if retain_memory:
        from archtools.nn.fused.ops import retain_freed_memory

        done = retain_freed_memory()
    return {"retain_freed_memory": done}


def _read(path: Path) -> str:
    try:
        return path.read_text().strip()
    except OSError:
        return ""


def cpu_info() -> dict[str, Any]:
    """This machine's CPU: model, vector features and cache sizes (Linux ``/proc``, ``/sys``).

    Example:
        >>> info = cpu_info()
        >>> {"model", "avx512f", "avx2", "fma", "caches"} <= set(info)
        True
    """
    import platform

    model = platform.processor() or platform.machine()
    flags: set[str] = set()
    for line in _read(Path("/proc/cpuinfo")).splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and model in ("", platform.machine(), "x86_64"):
            model = value.strip()
        elif key.strip() == "flags" and not flags:
            flags = set(value.split())
    caches = {}
    for index in sorted(Path("/sys/devices/system/cpu/cpu0/cache").glob("index*")):
        level, kind = _read(index / "level"), _read(index / "type")
        name = f"L{level}" + {"Data": "d", "Instruction": "i"}.get(kind, "")
        shared = _read(index / "shared_cpu_list")
        caches[name] = f"{_read(index / 'size')} (cpu0; shared by cpus {shared})"
    return {
        "model": model, "cpus": os.cpu_count(), "avx512f": "avx512f" in flags,
        "avx512_features": sorted(f for f in flags if f.startswith("avx512")),
        "avx2": "avx2" in flags, "fma": "fma" in flags, "caches": caches,
    }  # fmt: skip


def cpu_line(info: dict[str, Any]) -> str:
    """One line for a report: model, AVX-512 / AVX2 / FMA, caches."""
    yes = {True: "yes", False: "no"}
    caches = ", ".join(f"{k} {v.split(' ')[0]}" for k, v in info["caches"].items())
    return (
        f"CPU {info['model']} ({info['cpus']} CPUs): AVX-512 {yes[info['avx512f']]}, AVX2 "
        f"{yes[info['avx2']]}, FMA {yes[info['fma']]}; caches of cpu0: {caches}"
    )


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def survivors(per_layer: int = 3, seed: int = 0) -> list[list[str]]:
    """``per_layer`` seeded candidate names for each of the 16 layers (canonical order)."""
    rng = random.Random(seed)
    return [
        sorted(rng.sample(CANDIDATE_NAMES, per_layer), key=lambda n: get_candidate(n).index)
        for _ in range(NUM_LAYERS)
    ]


def _build(kind: str, keep: list[list[str]], checkpoint: str, split_mb: Any = "default") -> Any:
    from archtools.nn.fused.layer import DEFAULT_SPLIT_MB, to_fast
    from archtools.nn.network import Network
    from archtools.search.prune import CandidatePruner

    names = keep if kind.startswith("survivors") else None
    net = Network(None, KEYPOINTS, names)
    if kind in ("naive", "survivors-naive"):
        return net
    split = DEFAULT_SPLIT_MB if split_mb == "default" else split_mb
    to_fast(net, checkpoint=checkpoint, split_mb=split)  # type: ignore[arg-type]
    if kind == "pruned":
        import torch

        held = torch.ones(NUM_LAYERS, len(CANDIDATE_NAMES), dtype=torch.bool)
        pruner = CandidatePruner(held, threshold=0.5, patience=1)
        w = torch.zeros(held.shape)
        for i, names_i in enumerate(keep):
            for n in names_i:
                w[i, get_candidate(n).index] = 1.0
        pruner.update(w)
        pruner.apply(list(net.layers))
    return net


def _child(args: dict[str, Any]) -> dict[str, Any]:
    import torch
    import torch.nn.functional as F

    from archtools.space.shapes import propagate

    kind, device = args["kind"], args["device"]
    apply_process_settings(args.get("retain_memory", RETAIN_FREED_MEMORY))
    torch.set_num_threads(args["threads"])
    torch.manual_seed(0)
    keep = survivors(3, 0)
    net = _build(kind, keep, args["checkpoint"], args.get("split_mb", "default"))
    net = net.to(device).train()
    gen = torch.Generator().manual_seed(1)
    n, h, w = args["batch"], args["height"], args["width"]
    x = torch.randn(n, 3, h, w, generator=gen).to(device)
    if args.get("channels_last"):  # the same naive algorithm, other float32 summation orders
        x = x.contiguous(memory_format=torch.channels_last)
    out_hw = propagate(h, w).head_hw
    target = torch.rand(n, KEYPOINTS, *out_hw, generator=gen).to(device)
    alpha = [torch.ones(len(layer.blocks), device=device, requires_grad=True)
             for layer in net.layers]  # fmt: skip
    nfus = len(net.fusion.options)
    fusion_w = torch.full((nfus,), 1.0 / nfus, device=device, requires_grad=True)
    cuda = device.startswith("cuda")
    scaler = torch.amp.GradScaler("cuda") if cuda else None
    params = [p for p in net.parameters()]

    def step() -> Any:
        for p in [*params, *alpha, fusion_w]:
            p.grad = None
        with torch.autocast("cuda", enabled=cuda):
            weights = [a * a / (a * a + EPS) for a in alpha]
            out = net(x, weights, fusion_w)
            loss = F.mse_loss(out.float(), target)
        (scaler.scale(loss) if scaler is not None else loss).backward()
        return out

    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    base = _rss_mib()
    walls: list[float] = []
    cpus: list[float] = []
    starts: list[float] = []

    def wait() -> None:  # paced: one step at a time, when the parent says so
        if args.get("paced"):
            print(json.dumps({"ready": len(walls)}), flush=True)
            if sys.stdin.readline().strip() != "go":
                raise SystemExit(1)

    for s in range(args["warmup"] + args["steps"]):
        wait()
        starts.append(time.time())
        t, c = time.perf_counter(), time.process_time()
        out = step()
        if cuda:
            torch.cuda.synchronize()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
        if s == 0 and args.get("dump"):
            grads = {k: p.grad.detach().float().cpu() for k, p in net.named_parameters()
                     if p.grad is not None}  # fmt: skip
            for i, a in enumerate(alpha):
                if a.grad is not None:
                    grads[f"alpha.{i}"] = a.grad.detach().float().cpu()
            torch.save({"out": out.detach().float().cpu(), "grads": grads}, args["dump"])
            del grads  # not held through the timed steps (it would count in their peak)
    wait()
    timed, timed_cpu = walls[args["warmup"] :], cpus[args["warmup"] :]
    peak = _rss_mib()  # before the untimed profile steps below
    extra: dict[str, Any] = {}
    if args.get("profile") and not cuda:  # untimed steps: live-tensor peak, op classes
        from archtools.bench.stepprofile import live_peak_bytes, op_breakdown
        from archtools.nn.fused.kernels import native_seconds

        extra["live_peak_mib"] = live_peak_bytes(step) / 2**20
        extra["breakdown"] = op_breakdown(step, native_seconds)
    res = {
        "kind": kind, "device": device, "step_s": statistics.median(timed),
        "step_cpu_s": statistics.median(timed_cpu), "steps_s": timed, "starts": starts,
        "base_mib": base, "peak_mib": peak, "peak_net_mib": peak - base,
        "params_m": sum(p.numel() for p in params) / 1e6, **extra,
    }  # fmt: skip
    if cuda:
        res["cuda_peak_mib"] = torch.cuda.max_memory_allocated() / 2**20
    return res


def _rel(a: list[Any], b: list[Any]) -> float:
    """Relative L2 error of the concatenation of ``b`` against that of ``a``."""
    num = sum(float((x.double() - y.double()).pow(2).sum()) for x, y in zip(a, b, strict=True))
    den = sum(float(x.double().pow(2).sum()) for x in a)
    return float((num / den) ** 0.5) if den > 0 else (0.0 if num == 0 else float("inf"))


def _machine(threads: int) -> dict[str, Any]:
    """Throughput of a plain large conv (GMAC/s) and of a large copy (GB/s) on this machine."""
    import torch
    import torch.nn.functional as F

    torch.set_num_threads(threads)
    x, w = torch.randn(8, 256, 32, 32), torch.randn(256, 256, 3, 3)
    macs = 8 * 256 * 256 * 9 * 32 * 32
    big = torch.randn(64 * 2**20 // 4)

    def best(f: Any) -> float:
        f()
        ts = []
        for _ in range(3):
            t = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t)
        return min(ts)

    conv_s = best(lambda: F.conv2d(x, w, padding=1))
    copy_s = best(lambda: big.clone())
    return {
        "conv_gmac_per_s": macs / conv_s / 1e9,
        "copy_gb_per_s": 2 * big.numel() * 4 / copy_s / 1e9,
    }


def _compare(a_path: str, b_path: str) -> dict[str, Any]:
    """Relative L2 errors of the output, the weight gradients and the alpha gradients."""
    import torch

    a = torch.load(a_path, weights_only=True)
    b = torch.load(b_path, weights_only=True)
    if set(a["grads"]) != set(b["grads"]):
        return {"same_result": False, "error": "different gradient sets"}
    keys = sorted(a["grads"])
    wk = [k for k in keys if not k.startswith("alpha.")]
    ak = [k for k in keys if k.startswith("alpha.")]
    errs = {
        "out_rel_error": _rel([a["out"]], [b["out"]]),
        "weight_grad_rel_error": _rel([a["grads"][k] for k in wk], [b["grads"][k] for k in wk]),
        "alpha_grad_rel_error": _rel([a["grads"][k] for k in ak], [b["grads"][k] for k in ak]),
    }
    return errs


def _supernet_gmac(height: int, width: int, batch: int) -> float:
    """Forward multiply-adds (G) of the all-candidates network on a batch (fvcore convention)."""
    from archtools.flops import space_costs

    return batch * space_costs(height, width, KEYPOINTS).supernet_flops / 1e9


def expanded_gb(height: int, width: int, batch: int) -> float:
    """GB (float32) of the raw conv outputs of the lean path per step: z1, c1, d_p, d_c
    (computed once, and again where a large layer keeps only its input).

    Per layer, the 18 inverted-bottleneck candidates' Ghost-primary widths sum to
    ``30 * cin`` channels; z1 and c1 are at the layer's input size, d_p and d_c at its output.

    Example:
        >>> round(expanded_gb(128, 128, 8), 2)
        0.99
    """
    from archtools.space.candidates import CANDIDATE_NAMES, get_candidate, ghost_primary
    from archtools.space.shapes import propagate

    total = 0
    for shape in propagate(height, width).layers:
        cin = shape.layer.cin
        half = sum(
            ghost_primary(cin * cast(int, get_candidate(n).expansion))
            for n in CANDIDATE_NAMES
            if not get_candidate(n).is_skip
        )
        (hi, wi), (ho, wo) = shape.in_hw, shape.out_hw
        total += batch * half * 2 * (hi * wi + ho * wo)
    return total * 4 / 1e9


def _reap(proc: subprocess.Popen[str]) -> None:
    """Kill a child still running (the parent failed or was interrupted)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def _child_cmd(args: dict[str, Any]) -> tuple[list[str], dict[str, str]]:
    """Command line and environment of a bench child (``args``: its JSON arguments)."""
    cmd = [sys.executable, "-m", "archtools.bench.supernet", "--child", json.dumps(args)]
    return cmd, {**os.environ, "OMP_NUM_THREADS": str(args["threads"])}


def _run_paced(
    args: list[dict[str, Any]],
    child_cmd: Callable[[dict[str, Any]], tuple[list[str], dict[str, str]]] | None = None,
) -> list[dict[str, Any]]:
    """Children that take their steps in turn (one step of each, then the next, ...).

    Each child builds its model and data, then runs one step per ``go`` line the parent
    writes and reports ``ready`` after it; so the children's steps interleave in time and
    never overlap, and each keeps its own peak memory. Returns their results, in order.
    ``child_cmd`` builds a child's command line and environment (default: this module's
    children; :mod:`archtools.bench.search` passes its own).
    """
    with contextlib.ExitStack() as stack:
        errs = [stack.enter_context(tempfile.TemporaryFile("w+")) for _ in args]
        procs: list[subprocess.Popen[str]] = []
        for a, err in zip(args, errs, strict=True):
            cmd, env = (child_cmd or _child_cmd)({**a, "paced": True})
            proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    stderr=err, text=True, env=env)  # fmt: skip
            stack.callback(_reap, proc)
            procs.append(proc)

        def failed(i: int) -> RuntimeError:
            errs[i].seek(0)
            tail = " ".join(errs[i].read().strip().splitlines()[-3:])
            try:
                code = procs[i].wait(timeout=10)
            except subprocess.TimeoutExpired:
                code = 0
            if code < 0 and not tail:  # killed by a signal (a crash in native code)
                tail = f"killed by {signal.Signals(-code).name}"
            what = args[i].get("kind", args[i].get("impl", i))
            return RuntimeError(f"bench child {what} failed: {tail}")

        def ready(i: int) -> None:
            if '"ready"' not in cast(Any, procs[i].stdout).readline():
                raise failed(i)

        def go(i: int) -> None:
            stdin = cast(Any, procs[i].stdin)
            stdin.write("go\n")
            stdin.flush()

        for i in range(len(procs)):
            ready(i)  # built
        for _ in range(args[0]["warmup"] + args[0]["steps"]):
            for i in range(len(procs)):
                go(i)
                ready(i)  # its step is done
        results = []
        for i, proc in enumerate(procs):  # the untimed rest (dumps, profiles), one at a time
            go(i)
            out, _ = proc.communicate()
            if proc.returncode != 0:
                raise failed(i)
            results.append(json.loads(out.strip().splitlines()[-1]))
        return results


def _run_child(args: dict[str, Any]) -> dict[str, Any]:
    cmd, env = _child_cmd(args)
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    res: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return res


def run_supernet_bench(
    height: int = 128,
    width: int = 128,
    batch: int = 8,
    steps: int = DEFAULT_STEPS,
    warmup: int = DEFAULT_WARMUP,
    threads: int | None = None,
    device: str = "cpu",
    checkpoint: str = "lean",
    retain_memory: bool = RETAIN_FREED_MEMORY,
) -> dict[str, Any]:
    """Run naive, fast, pruned and survivors-only children; return the figures.

    The naive and the fast child take their steps in turn (:func:`_run_paced`): naive step,
    fast step, naive step, ..., ``warmup`` untimed ones each (:data:`DEFAULT_WARMUP`), then
    ``steps`` timed ones. So a drift of the shared machine reaches both alike;
    ``speedup_pairs`` is the median of the ratios of the steps taken one after the other.
    The pruned network and the two survivors-only ones take their steps in turn the same way.
    """
    threads = threads or (os.cpu_count() or 1)
    common = {
        "height": height,
        "width": width,
        "batch": batch,
        "steps": steps,
        "warmup": warmup,
        "threads": threads,
        "device": device,
        "checkpoint": checkpoint,
        "retain_memory": retain_memory,
    }
    rows: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        pair = [{**common, "kind": kind, "dump": str(Path(tmp) / f"{kind}.pt"), "profile": True}
                for kind in ("naive", "fast")]  # fmt: skip
        rows["naive"], rows["fast"] = _run_paced(pair)
        after = [{**common, "kind": kind, "dump": None, "profile": False} for kind in KINDS[2:]]
        rows.update(zip(KINDS[2:], _run_paced(after), strict=True))  # pruned vs survivors
        ref = str(Path(tmp) / "naive-cl.pt")
        _run_child({**common, "kind": "naive", "dump": ref, "channels_last": True,
                    "warmup": 0, "steps": 1})  # fmt: skip
        fast = _compare(str(Path(tmp) / "naive.pt"), str(Path(tmp) / "fast.pt"))
        floor = _compare(str(Path(tmp) / "naive.pt"), ref)
        machine = _run_child({**common, "kind": "machine"})
    # same_result: fast agrees with naive to within 1e-2, or to within 4x the disagreement
    # of the naive step with itself under other float32 summation orders (channels-last)
    same = all(fast[k] <= max(SAME_RTOL, 4 * floor[k]) for k in fast)
    mem_key = "cuda_peak_mib" if device.startswith("cuda") else "peak_net_mib"
    nv, fa = rows["naive"], rows["fast"]
    sv = min(rows["survivors"]["step_s"], rows["survivors-naive"]["step_s"])
    import torch

    return {
        **common, "torch": torch.__version__, "cpu_count": os.cpu_count(), "cpu": cpu_info(),
        "process_settings": {"retain_freed_memory": retain_memory, "same_as_search":
                             retain_memory == RETAIN_FREED_MEMORY},
        "rows": list(rows.values()),
        "naive_step_s": nv["step_s"], "fast_step_s": fa["step_s"],
        "speedup": nv["step_s"] / fa["step_s"],
        "speedup_pairs": statistics.median(
            a / b for a, b in zip(nv["steps_s"], fa["steps_s"], strict=True)
        ),
        "speedup_cpu": nv["step_cpu_s"] / fa["step_cpu_s"],
        "memory_ratio": fa[mem_key] / nv[mem_key],
        "memory_ratio_gross": fa["peak_mib"] / nv["peak_mib"],
        "same_result": same, **fast,
        "float32_floor": floor,
        **machine,
        "supernet_gmac_fwd": _supernet_gmac(height, width, batch),
        "expanded_gb": expanded_gb(height, width, batch),
        "pruned_step_s": rows["pruned"]["step_s"],
        "survivors_step_s": sv,
        "pruned_ratio": rows["pruned"]["step_s"] / sv,
    }  # fmt: skip


def run_allocator_bench(
    height: int = 128,
    width: int = 128,
    batch: int = 8,
    steps: int = 3,
    warmup: int = 1,
    threads: int | None = None,
) -> dict[str, Any]:
    """The allocator setting alone: each implementation with and without it, all in turn.

    Four children (naive and fast, each with glibc's allocator set to keep freed memory and
    without) take their steps in turn; ``ratio_<impl>`` is the median over the rounds of the
    step without the setting over the step with it (above 1: the setting helps).
    """
    threads = threads or (os.cpu_count() or 1)
    common = {"height": height, "width": width, "batch": batch, "steps": steps,
              "warmup": warmup, "threads": threads, "device": "cpu", "checkpoint": "lean",
              "dump": None, "profile": False}  # fmt: skip
    variants = [(k, r) for k in ("naive", "fast") for r in (True, False)]
    rows = _run_paced([{**common, "kind": k, "retain_memory": r} for k, r in variants])
    out: dict[str, Any] = {**common, "rows": []}
    for (kind, retain), row in zip(variants, rows, strict=True):
        out["rows"].append({"kind": kind, "retain_freed_memory": retain,
                            "step_s": row["step_s"], "steps_s": row["steps_s"],
                            "step_cpu_s": row["step_cpu_s"],
                            "peak_net_mib": row["peak_net_mib"]})  # fmt: skip
    for kind in ("naive", "fast"):
        on, off = (r for r in out["rows"] if r["kind"] == kind)
        pairs = zip(off["steps_s"], on["steps_s"], strict=True)
        out[f"ratio_{kind}"] = statistics.median(a / b for a, b in pairs)
    return out


def _allocator_lines(a: dict[str, Any]) -> list[str]:
    lines = [
        "## The allocator setting alone",
        "",
        f"`archtools bench supernet --allocator-check`: {a['height']}x{a['width']}, batch "
        f"{a['batch']}, four children taking their steps in turn (median of {a['steps']} "
        f"after {a['warmup']} warm-up):",
        "",
        "| implementation | keeps freed memory | s / step | CPU s / step | net MiB |",
        "|---|---|---|---|---|",
    ]
    for r in a["rows"]:
        lines.append(f"| {r['kind']} | {r['retain_freed_memory']} | {r['step_s']:.3f} | "
                     f"{r['step_cpu_s']:.3f} | {r['peak_net_mib']:.0f} |")  # fmt: skip
    lines += [
        "",
        f"- step without / with the setting (median ratio of the rounds): naive "
        f"**{a['ratio_naive']:.3f}**, fast **{a['ratio_fast']:.3f}**",
        "",
    ]
    return lines


_CLASS_LABELS = {
    "conv_gemm": "convolutions + matrix products (aten)",
    "native_dw": "native depthwise weight gradient",
    "native_bn": "native batch norm + SiLU",
    "native_conv": "native depthwise convs of BN + SiLU (dw_act)",
    "elementwise": "batch norm, SiLU, other elementwise + reductions",
    "copies": "copies (cat, copy_, fill, index)",
    "other_ops": "other aten ops",
    "other": "outside aten ops (Python, autograd, threads)",
}


def _breakdown_lines(res: dict[str, Any]) -> list[str]:
    """The profiled step of naive and fast by op class, and the live-tensor peaks."""
    rows = {r["kind"]: r for r in res["rows"] if "breakdown" in r}
    if not {"naive", "fast"} <= set(rows):
        return []
    nb, fb = rows["naive"]["breakdown"], rows["fast"]["breakdown"]
    out = [
        "One more, untimed step of each under `torch.profiler` (self time per op class; the "
        "profiler slows the step) and under a tensor tracker (peak of bytes held in tensors "
        "made during the step, without malloc's retained and fragmented memory):",
        "",
        "| op class | naive s | fast s |",
        "|---|---|---|",
    ]
    for k, label in _CLASS_LABELS.items():
        out.append(f"| {label} | {nb.get(k, 0.0):.3f} | {fb.get(k, 0.0):.3f} |")
    out.append(f"| **profiled step (wall)** | {nb['wall']:.3f} | {fb['wall']:.3f} |")
    nl, fl = rows["naive"].get("live_peak_mib"), rows["fast"].get("live_peak_mib")
    kernels = fb["conv_gemm"] + fb.get("native_dw", 0.0) + fb.get("native_conv", 0.0)
    out += [
        "",
        f"- live-tensor peak: naive {nl:.0f} MiB, fast {fl:.0f} MiB: ratio **{fl / nl:.3f}**",
        f"- the fast step's convolution and matrix-product kernels alone take {kernels:.2f} s "
        f"(profiled), {kernels / res['naive_step_s'] * 100:.0f}% of the naive step; "
        f"3x the naive step leaves {res['naive_step_s'] / 3:.2f} s for everything",
        f"- the raw conv outputs of the lean path (z1, c1, d_p, d_c; the large layers keep "
        f"only their input and recompute them) hold "
        f"{res.get('expanded_gb', 0.0):.2f} GB per step; one pass over them at the copy "
        f"bandwidth above takes {res.get('expanded_gb', 0.0) / res['copy_gb_per_s']:.2f} s",
        "",
    ]
    return out


def write_supernet_report(res: dict[str, Any], path: str | Path, notes: str = "") -> None:
    """Write the Markdown report (atomically)."""
    from archtools.bench.flops import machine_line

    lines = [
        "# Benchmark: naive vs fast supernet step",
        "",
        f"Generated by `archtools bench supernet` on {machine_line()}; torch {res['torch']}, "
        f"{res['threads']} torch threads, device {res['device']}; input {res['height']}x"
        f"{res['width']}, batch {res['batch']}; median of {res['steps']} timed steps after "
        f"{res['warmup']} warm-up, each implementation in a fresh interpreter (naive and fast "
        f"taking their steps in turn); checkpointing `{res['checkpoint']}`.",
        "",
        f"- {cpu_line(res['cpu'])}" if "cpu" in res else "- CPU: not recorded",
        f"- process settings: glibc allocator set to keep freed memory: "
        f"{res.get('process_settings', {}).get('retain_freed_memory', True)} (`archtools "
        f"search` sets it: {RETAIN_FREED_MEMORY})",
        "",
        "| implementation | s / step (wall) | CPU s / step | peak RSS (MiB) | net of model (MiB) |",
        "|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        lines.append(
            f"| {r['kind']} | {r['step_s']:.3f} | {r['step_cpu_s']:.3f} | {r['peak_mib']:.0f} "
            f"| {r['peak_net_mib']:.0f} |"
        )
    lines += [
        "",
        f"- speedup (naive / fast, wall): **{res['speedup']:.2f}** (CPU time: "
        f"{res['speedup_cpu']:.2f}; median ratio of the steps taken one after the other: "
        f"{res.get('speedup_pairs', res['speedup']):.2f})",
        f"- memory_ratio (fast / naive, net of model): **{res['memory_ratio']:.3f}** (gross "
        f"RSS: {res['memory_ratio_gross']:.3f})",
        f"- same_result: **{res['same_result']}** (relative L2 errors, fast against naive, "
        f"first step: output {res['out_rel_error']:.1e}, weight gradients "
        f"{res['weight_grad_rel_error']:.1e}, alpha gradients {res['alpha_grad_rel_error']:.1e};"
        f" tolerance {SAME_RTOL:g} or 4x the naive step against itself with channels-last "
        f"inputs: {res['float32_floor']['out_rel_error']:.1e}, "
        f"{res['float32_floor']['weight_grad_rel_error']:.1e}, "
        f"{res['float32_floor']['alpha_grad_rel_error']:.1e})",
        f"- after pruning to 3 candidates per layer: {res['pruned_step_s']:.3f} s vs "
        f"{res['survivors_step_s']:.3f} s for the survivors-only network: pruned_ratio "
        f"**{res['pruned_ratio']:.2f}**",
        "",
    ]
    gmacs = res.get("supernet_gmac_fwd", 0.0)
    if gmacs:
        floor_s = 3 * gmacs / res["conv_gmac_per_s"]
        lines += [
            f"- floor: the step computes ~3 x {gmacs:.1f} GMAC (forward, all candidates); at the "
            f"{res['conv_gmac_per_s']:.1f} GMAC/s of a plain 3x3 conv here that is "
            f"{floor_s:.2f} s, i.e. at most {res['naive_step_s'] / floor_s:.1f}x the naive "
            f"step; copy bandwidth {res['copy_gb_per_s']:.1f} GB/s",
            "",
        ]
    lines += _breakdown_lines(res)
    if "allocator" in res:
        lines += _allocator_lines(res["allocator"])
    if notes:
        lines += [notes, ""]
    atomic_write_text(path, "\n".join(lines))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--child":
        child_args = json.loads(sys.argv[2])
        if child_args["kind"] == "machine":
            print(json.dumps(_machine(child_args["threads"])))
        else:
            print(json.dumps(_child(child_args)))
    else:
        sys.stderr.write("usage: archtools bench supernet (this module runs its children)\n")
        raise SystemExit(2)
