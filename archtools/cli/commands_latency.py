"""``archtools export`` and the ``latency`` group (``measure``, ``table``, ``correlate``).

Thin: parse and check the flags, call one function of :mod:`archtools.deploy`, print. torch,
onnx and onnxruntime are imported inside the commands.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from archtools.cli.common import (
    ARCH_STEP_OPTION,
    FORMAT_OPTION,
    PRESET_HELP,
    RESOLUTION_HELP,
    architecture,
)
from archtools.cli.output import Format, Output, Table, emit, say
from archtools.errors import ArchtoolsError

app = typer.Typer()
"""The commands of this module (``export``, the ``latency`` group), added to the main app."""

latency_app = typer.Typer(
    help="Measured latency: of a spec (measure), per part of the space (table), and how "
    "FLOPs, params and a table predict it (correlate).",
    no_args_is_help=True,
)
app.add_typer(latency_app, name="latency")

BACKEND_HELP = "onnxruntime (default where installed), torch (eager) or torch-compile."
THREADS_OPTION = typer.Option(1, "--threads", help="Intra-op threads (default 1).")
WARMUP_OPTION = typer.Option(3, "--warmup", help="Untimed warm-up runs.")
RUNS_OPTION = typer.Option(200, "--runs", help="At most this many timed runs.")
MIN_RUNS_OPTION = typer.Option(5, "--min-runs", help="At least this many timed runs.")
CLOCK_OPTION = typer.Option(
    "wall", "--clock", help="wall (elapsed) or cpu (the calling thread's CPU time: leaves out "
    "preemption on a loaded machine; the computation itself with --threads 1).",
)  # fmt: skip
SPEC_HELP = (
    "Spec JSON or a search's run directory (its final_spec.json; --step: a trace step, unfitted)."
)
SECONDS_OPTION = typer.Option(
    2.0, "--max-seconds", help="Stop timing after this many seconds (once --min-runs ran)."
)


def _resolution(resolution: str | None) -> tuple[int, int] | tuple[None, None]:
    from archtools.space.macro import parse_resolution

    return parse_resolution(resolution) if resolution else (None, None)


def _backend(backend: str | None, device: str = "cpu") -> str:
    from archtools.deploy.runtime import check_backend, default_backend

    return check_backend(backend or (default_backend() if device == "cpu" else "torch"))


@app.command("export")
def export(
    spec: Path = typer.Argument(..., help=SPEC_HELP, show_default=False),
    out: Path = typer.Option(..., "--out", "-o", help="File to write (e.g. net.onnx)."),
    to: str | None = typer.Option(
        None, "--to", help="onnx or torchscript (default: from the file's suffix: .pt, .ts or "
        ".torchscript give TorchScript, anything else ONNX).",
    ),
    weights: Path | None = typer.Option(
        None, "--weights", help="Checkpoint ({'state_dict': ...}); default: seeded init."
    ),
    resolution: str | None = typer.Option(
        None, "--resolution", "-r", help=RESOLUTION_HELP + " Default: the spec's input."
    ),
    batch_size: int = typer.Option(1, "--batch-size", help="Batch of the example input."),
    dynamic_batch: bool = typer.Option(False, "--dynamic-batch", help="Dynamic batch axis."),
    check: bool | None = typer.Option(
        None, "--check/--no-check",
        help="Compare ONNX Runtime's output with PyTorch's (default: on where installed).",
    ),
    exporter: str = typer.Option(
        "auto", "--exporter", help="auto (dynamo, falling back to TorchScript-based), dynamo, "
        "torchscript.",
    ),
    opset: int = typer.Option(18, "--opset", help="ONNX opset (>= 17)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the init and of the check input."),
    step: int | None = ARCH_STEP_OPTION,
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Export a spec's network to ONNX (or TorchScript), checked against PyTorch."""
    from archtools.deploy.export import export_spec

    sp = architecture(spec, step)
    h, w = _resolution(resolution)
    fmt_ = to or ("torchscript" if out.suffix in (".pt", ".ts", ".torchscript") else "onnx")
    if check and fmt_ == "onnx":
        from archtools.deploy.runtime import onnxruntime_installed

        if not onnxruntime_installed():
            raise ArchtoolsError("--check needs onnxruntime (pip install -e '.[deploy]')")
    r = export_spec(
        sp, out, fmt=fmt_, weights=weights, height=h, width=w, batch=batch_size,
        dynamic_batch=dynamic_batch, check=check, exporter=exporter, opset=opset, seed=seed,
    )  # fmt: skip
    summary = [
        ("wrote", f"{r.path} ({r.size_bytes / 1e6:.1f} MB, {r.format}, {r.exporter}"
                  f"{'' if r.opset is None else f', opset {r.opset}'}, {r.seconds:.1f} s)"),
        ("network", f"{r.metadata['archtools.compact_id']} at {r.metadata['archtools.input']}, "
                    f"{r.metadata['archtools.gflops']} GFLOPs (fvcore)"),
    ]  # fmt: skip
    if r.fallback:
        summary.append(("dynamo failed", f"{r.fallback} (used the TorchScript-based exporter)"))
    if r.check is not None:
        c = r.check
        summary.append(("check", f"{c.runtime} vs PyTorch: max |err| {c.max_abs_err:.3g} "
                                 f"(output scale {c.output_scale:.3g}, tolerance "
                                 f"{c.tolerance:.3g}): ok"))  # fmt: skip
    else:
        summary.append(("check", "skipped"))
    emit(Output(data=r.as_dict(), summary=summary), fmt)


def _progress(enabled: bool) -> tuple[object, object]:
    from tqdm import tqdm

    bar = tqdm(total=0, unit="part", file=sys.stderr, disable=not enabled)

    def step(done: int, total: int, name: str) -> None:
        bar.total = total
        bar.set_postfix_str(name, refresh=False)
        bar.update(done - bar.n)

    return bar, step


@latency_app.command("measure")
def measure(
    spec: Path = typer.Argument(..., help=SPEC_HELP, show_default=False),
    backend: str | None = typer.Option(
        None, "--backend", "-b", help=BACKEND_HELP + " With --device cuda: torch."
    ),
    threads: int = THREADS_OPTION,
    batch_size: int = typer.Option(1, "--batch-size", help="Batch (default 1)."),
    resolution: str | None = typer.Option(
        None, "--resolution", "-r", help=RESOLUTION_HELP + " Default: the spec's input."
    ),
    weights: Path | None = typer.Option(None, "--weights", help="Checkpoint to load."),
    warmup: int = WARMUP_OPTION,
    runs: int = RUNS_OPTION,
    min_runs: int = MIN_RUNS_OPTION,
    max_seconds: float = SECONDS_OPTION,
    parts: bool = typer.Option(False, "--parts", help="Also time each part alone."),
    table: Path | None = typer.Option(
        None, "--table", help="Latency table (lut.json): print its prediction beside."
    ),
    clock: str | None = typer.Option(
        None, "--clock", help="wall (elapsed), cpu (the calling thread's CPU time: leaves out "
        "preemption on a loaded machine; the computation itself with --threads 1) or cuda (CUDA "
        "events around each run, waited for). Default: wall on the CPU, cuda on a GPU.",
    ),
    device: str = typer.Option(
        "cpu", "--device", help="cpu, or cuda (cuda:N) for the torch backends: each run timed "
        "by CUDA events and waited for (batch latency, runs never overlap).",
    ),
    repeat: int = typer.Option(
        1, "--repeat", help="Measure the network this many times back to back (each under the "
        "whole protocol) and say how often one measurement is within +-10 % of the one before: "
        "how far this machine lets any prediction be judged.",
    ),
    step: int | None = ARCH_STEP_OPTION,
    fmt: Format = FORMAT_OPTION,
) -> None:
    """End-to-end latency of a spec's network (median / p90 / std, machine line)."""
    from archtools.deploy.latency import measure_spec
    from archtools.flops.latency_table import LatencyTable

    sp = architecture(spec, step)
    h, w = _resolution(resolution)
    lut = None if table is None else LatencyTable.load(str(table))
    m = measure_spec(
        sp, _backend(backend, device), threads=threads, batch=batch_size, height=h, width=w,
        weights=weights, warmup=warmup, min_runs=min_runs, max_runs=runs,
        max_seconds=max_seconds, breakdown=parts, table=lut, repeat=repeat, device=device,
        clock=clock or ("wall" if device == "cpu" else "cuda"),
    )  # fmt: skip
    t = m.timing
    summary = [
        ("network", f"{m.spec_name} {m.compact_id} at {m.batch}x3x{m.height}x{m.width}, "
                    f"{m.gflops:.4f} GFLOPs (fvcore)"),
        ("machine", m.machine_line),
        ("latency", f"{m.protocol.clock} clock: median {t.median_ms:.3f} ms, p90 "
                    f"{t.p90_ms:.3f}, mean {t.mean_ms:.3f}, std {t.std_ms:.3f} "
                    f"({t.count} runs, {t.seconds:.1f} s)"),
    ]  # fmt: skip
    data = m.as_dict()
    if m.repeats:
        r = data["repeatability"]
        summary.append(("repeated", f"{len(m.repeats)} times back to back: medians "
                        f"{', '.join(f'{x.median_ms:.3f}' for x in m.repeats)} ms"))
        summary.append(("repeatability", f"{r['within']} of {r['consecutive']} within +-10 % of "
                        f"the one before ({100 * r['share']:.0f} %), {r['within_median']} of "
                        f"{len(m.repeats)} within +-10 % of their median; max / min "
                        f"{1 + r['spread']:.3f}, cv {100 * r['cv']:.1f} %"))  # fmt: skip
    if m.parts:
        summary.append(("parts sum", f"{m.parts_sum_ms():.3f} ms (each part alone, call "
                                     "overhead counted once)"))  # fmt: skip
    if m.predicted:
        summary.append(("table predicts", f"{m.predicted['total']:.3f} ms "
                                          f"({100 * m.prediction_error():+.1f}%)"))  # fmt: skip
    tables = [Table(m.columns(), m.rows())] if (m.parts or m.predicted) else []
    emit(Output(data=data, tables=tables, summary=summary), fmt)


@latency_app.command("table")
def table(
    out: Path = typer.Option(..., "--out", "-o", help="Table to write (e.g. lut.json)."),
    resolution: str | None = typer.Option(None, "--resolution", "-r", help=RESOLUTION_HELP),
    preset: str = typer.Option("linemod", "--preset", help=PRESET_HELP),
    keypoints: int | None = typer.Option(None, "--keypoints", help="K (default: the preset's)."),
    backend: str | None = typer.Option(None, "--backend", "-b", help=BACKEND_HELP),
    threads: int = THREADS_OPTION,
    warmup: int = typer.Option(2, "--warmup", help="Untimed warm-up runs per part."),
    runs: int = typer.Option(100, "--runs", help="At most this many timed runs per part."),
    min_runs: int = MIN_RUNS_OPTION,
    max_seconds: float = typer.Option(0.25, "--max-seconds", help="Time limit per part."),
    additivity: int = typer.Option(
        4, "--additivity", help="Layers on which combining candidates is checked (0: none)."
    ),
    in_context: int = typer.Option(
        0, "--in-context", help="Then time the parts inside N whole networks drawn from the "
        "space (ONNX Runtime's profiler) and keep those entries (archtools.deploy.incontext; "
        "0: the parts alone).",
    ),
    progress: bool | None = typer.Option(None, "--progress/--no-progress", help="Progress bar."),
    clock: str = CLOCK_OPTION,
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Measure every (layer, candidate), the adds, stem, fusions and head into a latency table."""
    from archtools.cli.common import resolve_resolution
    from archtools.deploy.compose import PartModels
    from archtools.deploy.latency import Protocol
    from archtools.deploy.runtime import TIMING_EXPORTER
    from archtools.deploy.table import build_table
    from archtools.flops.machine import machine_line

    h, w, k = resolve_resolution(resolution, preset)
    k = k if keypoints is None else keypoints
    if k < 1:
        raise ArchtoolsError(f"must be >= 1, got {k}", where="--keypoints")
    if in_context < 0:
        raise ArchtoolsError(f"must be >= 0, got {in_context}", where="--in-context")
    proto = Protocol(warmup, min_runs, runs, max_seconds, clock)
    name = _backend(backend)
    if in_context and name != "onnxruntime":
        raise ArchtoolsError(f"needs the onnxruntime backend, not {name}", where="--in-context")
    models = PartModels(h, w, k, 0, TIMING_EXPORTER) if name == "onnxruntime" else None
    show = sys.stderr.isatty() if progress is None else progress
    bar, step = _progress(show)
    try:
        t = build_table(h, w, k, name, threads, proto, additivity, models=models,
                        progress=step)  # type: ignore[arg-type]  # fmt: skip
    finally:
        bar.close()  # type: ignore[attr-defined]
    if in_context:
        from archtools.deploy.incontext import refine_in_context

        bar, step = _progress(show)
        try:
            assert models is not None
            t = refine_in_context(t, models, in_context, progress=step)  # type: ignore[arg-type]
        finally:
            bar.close()  # type: ignore[attr-defined]
    t.save(str(out))
    summary = [
        ("wrote", f"{out} ({len(t.entries)} entries, {h}x{w}, K = {k}, "
                  f"{t.extra['seconds']:.0f} s)"),
        ("machine", machine_line(t.machine)),
    ]  # fmt: skip
    ctx = t.extra.get("in_context")
    if ctx is not None:
        summary.append(("in context", f"{ctx['networks']} networks, {ctx['keys_seen']} of "
                        f"{ctx['keys']} keys seen, kernel-to-latency scale {ctx['scale']}, "
                        f"others x {ctx['unseen_factor']}"))  # fmt: skip
    rows = [
        [a["layer"], "+".join(a["candidates"]), a["measured_ms"], a["predicted_ms"],
         a["error"]] for a in t.extra.get("additivity", [])
    ]  # fmt: skip
    cols = ["layer", "candidates together", "measured ms", "table sum ms", "error"]
    tables = [Table(cols, rows, title="additivity")] if rows else []
    data = {"written": str(out), "entries": len(t.entries), "seconds": t.extra["seconds"],
            "machine": t.machine, "additivity": t.extra.get("additivity", []),
            "in_context": ctx}  # fmt: skip
    emit(Output(data=data, tables=tables, summary=summary), fmt)
    say(f"wrote {out}")


@latency_app.command("correlate")
def correlate(
    n: int = typer.Option(100, "--n", help="Architectures to sample and measure."),
    resolution: str = typer.Option("64x64", "--resolution", "-r", help=RESOLUTION_HELP),
    keypoints: int = typer.Option(9, "--keypoints", help="K."),
    table: Path | None = typer.Option(
        None, "--table", help="Latency table to test (default: build one first, same machine)."
    ),
    report: Path = typer.Option(
        Path("reports/latency-cpu.md"), "--report", help="Markdown report to write (a PNG "
        "and a JSON of the rows beside it).",
    ),
    clock: str = CLOCK_OPTION,
    runs: int = typer.Option(30, "--runs", help="At most this many timed runs per network."),
    max_seconds: float = typer.Option(1.0, "--max-seconds", help="Time limit per network."),
    seed: int = typer.Option(0, "--seed", help="Sampling seed."),
    passes: int = typer.Option(
        2, "--passes", help="Measure every network this many times, every other pass in "
        "reverse order (the median of the passes; with 2 or more the report states how well "
        "two passes agree, the ceiling of any predictor's share within +-10 %).",
    ),
    drift: bool = typer.Option(
        True, "--drift/--no-drift", help="With a table measured in context: re-measure up to 8 "
        "of its networks before each pass and after the last, and report the prediction times "
        "how much slower or faster the machine runs now than when the table was built.",
    ),
    progress: bool | None = typer.Option(None, "--progress/--no-progress", help="Progress bar."),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Spearman / Kendall of every FLOPs dialect, params and a latency table vs measured ms."""
    from archtools.deploy.correlate import correlate as run_correlate
    from archtools.deploy.correlate import write_report
    from archtools.deploy.latency import Protocol
    from archtools.deploy.runtime import check_backend
    from archtools.flops.latency_table import LatencyTable
    from archtools.space.macro import parse_resolution

    check_backend("onnxruntime")
    h, w = parse_resolution(resolution)
    lut = None if table is None else LatencyTable.load(str(table))
    proto = Protocol(2, 5, runs, max_seconds, clock)
    bar, step = _progress(sys.stderr.isatty() if progress is None else progress)
    try:
        res, lut = run_correlate(n, h, w, keypoints, 1, lut, proto, seed,
                                 step, passes, drift=drift)  # type: ignore[arg-type]  # fmt: skip
    finally:
        bar.close()  # type: ignore[attr-defined]
    written = write_report(res, lut, str(report))
    d = res.as_dict()
    rows = [[s["predictor"], round(s["spearman"], 4), round(s["kendall"], 4)] for s in d["stats"]]
    summary = [
        ("machine", d["machine_line"]),
        ("table within +-10 %", f"{d['within_10pct']} of {d['n']}"),
        *([("pass 2 within +-10 % of pass 1", f"{d['repeatability']['within_10pct']} of "
            f"{d['n']}")] if d["repeatability"] else []),
        *([("x the drift: within +-10 %", f"{d['drift']['within_10pct']} of {d['n']}")]
          if d["drift"] else []),
        ("wrote", ", ".join(written)),
    ]
    out = {k: v for k, v in d.items() if k != "rows"}
    emit(Output(data=out, tables=[Table(["predictor", "Spearman", "Kendall"], rows)],
                summary=summary), fmt)  # fmt: skip
