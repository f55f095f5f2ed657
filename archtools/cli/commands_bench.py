"""``archtools bench ...``: benchmarks that measure a ratio against a named baseline in one run
and write their figures into ``reports/``."""

from __future__ import annotations

from pathlib import Path

import typer

from archtools.bench.supernet import DEFAULT_STEPS, DEFAULT_WARMUP
from archtools.cli import commands_data
from archtools.cli.common import FORMAT_OPTION
from archtools.cli.output import Format, Output, Table, emit

bench_app = typer.Typer(
    help="Benchmarks; each writes its figures to reports/bench-*.md.", no_args_is_help=True
)

REPORTS = Path("reports")


@bench_app.command("flops")
def bench_flops(
    out: Path = typer.Option(
        REPORTS / "bench-flops.md", "--out", "-o", help="Markdown report to write."
    ),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Analytic FLOPs table vs one fvcore trace; `archtools flops` vs `import torch`."""
    from archtools.bench.flops import run_flops_bench, write_flops_report

    res = run_flops_bench()
    write_flops_report(res, out)
    rows = [
        ["analytic table (s)", res["analytic_table_s"]],
        ["fvcore trace (s)", res["fvcore_trace_s"]],
        ["table speedup", res["table_speedup"]],
        ["archtools flops CLI (s)", res["cli_flops_s"]],
        ["import torch (s)", res["import_torch_s"]],
        ["CLI / import torch", res["cli_over_torch_import"]],
    ]
    emit(
        Output(data=res, tables=[Table(["figure", "value"], rows)], summary=[("report", str(out))]),
        fmt,
    )


@bench_app.command("analysis")
def bench_analysis(
    out: Path = typer.Option(
        REPORTS / "bench-analysis.md", "--out", "-o", help="Markdown report to write."
    ),
    rows: int = typer.Option(10_000_000, "--rows", help="Largest trace size (rows)."),
    repeats: int = typer.Option(3, "--repeats", help="Reads per size (median)."),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Read a 10M-row gate trace (CSV and Parquet), all metrics and the gate plot."""
    from archtools.bench.analysis import run_analysis_bench, write_analysis_report

    sizes = sorted({max(1, rows // 10), max(1, rows * 3 // 10), rows})
    res = run_analysis_bench(sizes, repeats=repeats)
    write_analysis_report(res, out)
    table = [[r["rows"], r["csv_read_s"], r["parquet_read_s"]] for r in res["sizes"]]
    summary = [
        (f"{f} total (s)", f"{res[f'pipeline_{f}']['total_s']:.2f}") for f in ("parquet", "csv")
    ]
    emit(
        Output(
            data=res,
            tables=[Table(["rows", "CSV read (s)", "Parquet read (s)"], table)],
            summary=[*summary, ("report", str(out))],
        ),
        fmt,
    )


@bench_app.command("budget")
def bench_budget(
    out: Path = typer.Option(
        REPORTS / "bench-budget.md", "--out", "-o", help="Markdown report to write."
    ),
    preset: str = typer.Option("linemod", "--preset", help="Preset resolution and keypoints."),
    budget_gflops: list[float] = typer.Option([5.0, 10.0], "--budget-gflops", "-b"),
    samples: int = typer.Option(50_000, "--samples", help="Samples timed under the first budget."),
    repeats: int = typer.Option(3, "--repeats", help="Runs per figure (median)."),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Count under budgets (width <= 1e-3) vs np.convolve at 1 MFLOP; samples/s; memory."""
    from archtools.bench.budget import run_budget_bench, write_budget_report

    res = run_budget_bench(preset, None, budget_gflops, n_samples=samples, repeats=repeats)
    write_budget_report(res, out)
    rows = [
        [c["budget_gflops"], c["count_s"], c["relative_width"], c["speedup_at_equal_width"]]
        for c in res["counts"]
    ]
    summary = [("samples/s", f"{res['samples_per_s']:,.0f}"), ("report", str(out))]
    table = Table(["budget GFLOPs", "count (s)", "relative width", "ratio at equal width"], rows)
    emit(Output(data=res, tables=[table], summary=summary), fmt)


@bench_app.command("search")
def bench_search(
    out: Path | None = typer.Option(
        None,
        "--out",
        "-o",
        help="Markdown report to write (default reports/bench-search.md; "
        "reports/bench-allocator.md with --part allocator).",
    ),
    part: str = typer.Option(
        "all",
        "--part",
        help="impl: the whole search step, fused against naive, float32 and bf16 (children in "
        "turn); discrete: the naive supernet step against discrete networks; all: both; "
        "allocator: the step of each with and without glibc's allocator setting (batch 4).",
    ),
    steps: int = typer.Option(2, "--steps", help="Timed steps per configuration."),
    warmup: int = typer.Option(1, "--warmup", help="Untimed steps first (per child)."),
    threads: int | None = typer.Option(
        None, "--threads", help="torch threads (default: 1 for discrete, all CPUs for impl)."
    ),
    sizes: str = typer.Option(
        "64,128", "--sizes", help="Input sides to time, comma-separated (square inputs)."
    ),
    amp: str = typer.Option(
        "off,bf16", "--amp", help="impl: the autocast modes to time, comma-separated (off, bf16)."
    ),
    repeat: int = typer.Option(
        1, "--repeat", help="impl: run the whole set this many times (fresh children each)."
    ),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Search step (batch 8): fused vs naive, float32 and bf16, per input size; vs discrete.

    The impl part's figures go to the cache `impl: auto` reads (archtools.nn.backend).
    """
    from archtools.bench.search import (
        parse_amps,
        parse_sizes,
        run_allocator_bench,
        run_search_bench,
        run_step_bench,
        write_search_report,
    )
    from archtools.errors import ArchtoolsError

    if part not in ("impl", "discrete", "all", "allocator"):
        raise ArchtoolsError(f"--part must be impl, discrete, all or allocator, got {part!r}")
    if steps < 1 or warmup < 0 or repeat < 1:
        raise ArchtoolsError(
            f"--steps and --repeat must be >= 1 and --warmup >= 0, got {steps}, {repeat} and "
            f"{warmup}"
        )
    side, amps = parse_sizes(sizes), parse_amps(amp)
    if part == "allocator":
        report = out or REPORTS / "bench-allocator.md"
        alloc = run_allocator_bench(side, steps, warmup, threads, report=report)
        cols = ["input", "impl", "without / with", "peak MiB without", "peak MiB with", "adopt"]
        vrows = [[v["size"], v["impl"], v["ratio"], v["peak_off_mib"], v["peak_on_mib"],
                  v["adopt"]] for v in alloc["verdicts"]]  # fmt: skip
        summary = [("report", str(report))]
        emit(Output(data=alloc, tables=[Table(cols, vrows)], summary=summary), fmt)
        return
    out = out or REPORTS / "bench-search.md"
    step, res = None, None
    if part != "discrete":
        variants = tuple((impl, a) for a in amps for impl in ("naive", "fused"))
        step = run_step_bench(side, steps, warmup, threads, variants, repeat=repeat)
    if part != "impl":
        res = run_search_bench(side, steps=steps, warmup=warmup, threads=threads or 1)
    write_search_report(res, out, step)
    cols = ["input", "network", "amp", "s/step", "peak MiB"]
    rows = [[r["size"], f"supernet {r['impl']}", r["amp"], r["step_s"], r["peak_mib"]]
            for r in (step or {}).get("rows", [])]  # fmt: skip
    rows += [[r["size"], r["kind"], "off", r["step_s"], r["peak_mib"]]
             for r in (res or {}).get("rows", [])]  # fmt: skip
    data = {"impl": step, "discrete": res}
    emit(Output(data=data, tables=[Table(cols, rows)], summary=[("report", str(out))]), fmt)


@bench_app.command("gpu")
def bench_gpu(
    out: Path = typer.Option(REPORTS / "bench-gpu.md", "--out", "-o", help="Markdown report."),
    dry_run: bool = typer.Option(
        False,
        "--dry-run",
        help="Every part at a tiny size on the CPU (32x32, batch 2, bf16, 2 steps killed at 1).",
    ),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """GPU check at 512x512 (5-8 min, one H100): steps, memory vs estimate, kill+resume, DDP,
    20 networks' latency by CUDA events against the FLOPs dialects."""
    from archtools.bench.gpu import run_gpu_bench, write_gpu_report

    res = run_gpu_bench(dry_run=dry_run)
    if "skipped" in res:
        emit(Output(data=res, summary=[("skipped", res["skipped"])]), fmt)
        return
    write_gpu_report(res, out)
    cols = ["impl", "batch", "amp", "s/step", "peak GiB", "estimate GiB", "error"]
    rows = [[r["impl"], r["batch"], r["amp"], r["step_s"],
             (r.get("cuda_peak_bytes") or 0) / 2**30, (r.get("estimate_bytes") or 0) / 2**30,
             r["error"] or ""] for r in res["steps"]]  # fmt: skip
    summary = [("every step logged once", str(res["resume"]["every_step_once"])),
               ("report", str(out))]  # fmt: skip
    emit(Output(data=res, tables=[Table(cols, rows)], summary=summary), fmt)


@bench_app.command("supernet")
def bench_supernet(
    out: Path = typer.Option(
        REPORTS / "bench-supernet.md", "--out", "-o", help="Markdown report to write."
    ),
    resolution: str = typer.Option("128x128", "--resolution", help="Input HxW."),
    batch_size: int = typer.Option(8, "--batch-size", help="Batch."),
    steps: int = typer.Option(
        DEFAULT_STEPS,
        "--steps",
        help="Timed steps per implementation (median; naive and fast in turn).",
    ),
    warmup: int = typer.Option(DEFAULT_WARMUP, "--warmup", help="Untimed steps first (per child)."),
    threads: int | None = typer.Option(None, "--threads", help="torch threads (default: CPUs)."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda (AMP on CUDA)."),
    checkpoint: str = typer.Option(
        "lean", "--checkpoint", help="Fast layers: lean (default), all, auto, none."
    ),
    allocator_check: bool = typer.Option(
        False,
        "--allocator-check",
        help="Also time each implementation with and without glibc's allocator set to keep "
        "freed memory (four children in turn; a section of the report).",
    ),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Naive vs fast supernet step: time, memory, same result, after pruning; CPU features."""
    from archtools.bench.supernet import (
        run_allocator_bench,
        run_supernet_bench,
        write_supernet_report,
    )
    from archtools.errors import ArchtoolsError
    from archtools.nn.fused.layer import CHECKPOINT_MODES
    from archtools.space.macro import parse_resolution

    if checkpoint not in CHECKPOINT_MODES:
        modes = ", ".join(CHECKPOINT_MODES)
        raise ArchtoolsError(f"--checkpoint must be one of {modes}, got {checkpoint!r}")
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            emit(Output(data={"skipped": "no CUDA device"}, summary=[("skipped", "no CUDA")]), fmt)
            return
    h, w = parse_resolution(resolution)
    if steps < 1 or warmup < 0:
        raise ArchtoolsError(f"--steps must be >= 1 and --warmup >= 0, got {steps} and {warmup}")
    res = run_supernet_bench(h, w, batch_size, steps, warmup, threads, device, checkpoint)
    if allocator_check:
        res["allocator"] = run_allocator_bench(h, w, batch_size, threads=threads)
    write_supernet_report(res, out)
    cols = ["implementation", "s/step", "CPU s/step", "peak MiB", "net MiB"]
    rows = [[r["kind"], r["step_s"], r["step_cpu_s"], r["peak_mib"], r["peak_net_mib"]]
            for r in res["rows"]]  # fmt: skip
    keys = ("speedup", "memory_ratio", "same_result", "pruned_ratio")
    summary = [(k, str(res[k])) for k in keys] + [("report", str(out))]
    emit(Output(data=res, tables=[Table(cols, rows)], summary=summary), fmt)


@bench_app.command("train")
def bench_train(
    spec: Path = typer.Option(
        REPORTS / "train-synthetic-spec.json", "--spec", help="The spec trained (its input size)."
    ),
    part: str = typer.Option(
        "sweep", "--part", help="sweep (the recipe's variants) or throughput (bare vs ours)."
    ),
    out: Path = typer.Option(
        REPORTS / "train-synthetic.md", "--out", "-o", help="Markdown report (sweep)."
    ),
    runs: Path = typer.Option(
        Path("runs") / "bench-train", "--runs", help="Run directories of the sweep."
    ),
    variants: str = typer.Option(
        "default,mse,sigma2.5,lr1e-3,constant,batch16",
        "--variants",
        help="Comma-separated: default, mse, sigma2.5, lr1e-3, constant, batch16.",
    ),
    steps: int = typer.Option(400, "--steps", help="Steps per variant."),
    batch_size: int = typer.Option(8, "--batch-size", help="Batch (batch16 overrides it)."),
    checkpoint_every: int = typer.Option(100, "--checkpoint-every", help="Steps between scores."),
    test: int = typer.Option(200, "--test", help="Test-range scenes the kept weights score."),
    val_size: int = typer.Option(100, "--val-size", help="Validation scenes per checkpoint."),
    threads: int = typer.Option(1, "--threads", help="torch threads per run."),
    repeat: int = typer.Option(3, "--repeat", help="Throughput: rounds of timed pairs."),
    options: str = typer.Option(
        "channels_last", "--options", help="Throughput: also time these (channels_last, compile)."
    ),
    extra_run: list[Path] | None = typer.Option(
        None, "--extra-run", help="Sweep: also read this finished train run (repeatable)."
    ),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """The training recipe's variants (learning curves), or a bare PyTorch step against ours."""
    import json
    import shlex
    import sys

    from archtools.bench.train import (
        parse_variants,
        run_throughput,
        run_train_sweep,
        write_train_report,
    )
    from archtools.errors import ArchtoolsError
    from archtools.io import atomic_write_text

    if min(steps, checkpoint_every, test, threads, repeat, val_size) < 1:
        raise ArchtoolsError(
            "--steps, --checkpoint-every, --test, --val-size, --threads, --repeat: give >= 1"
        )
    if part == "throughput":
        opts = tuple(o.strip() for o in options.split(",") if o.strip())
        res = run_throughput(spec, batch_size=batch_size, threads=threads, repeat=repeat,
                             options=opts)  # fmt: skip
        rows = [["bare PyTorch (s/step)", res["bare_s"]], ["archtools train (s/step)",
                res["archtools_s"]], ["bare / archtools", res["ratio"]]]  # fmt: skip
        rows += [[f"{o} (s/step; default / it)", f"{v['s']} ({v['vs_default']})"]
                 for o, v in res["options"].items()]  # fmt: skip
        saved = out.with_name(out.stem + "-throughput.json")  # the sweep's report reads it
        atomic_write_text(saved, json.dumps(res, indent=2) + "\n")
        emit(Output(data=res, tables=[Table(["figure", "value"], rows)]), fmt)
        return
    if part != "sweep":
        raise ArchtoolsError(f"--part must be sweep or throughput, got {part!r}")
    names = parse_variants(variants)
    res = run_train_sweep(
        spec, runs, variants=names, steps=steps, batch_size=batch_size,
        checkpoint_every=checkpoint_every, test=test, threads=threads, val_size=val_size,
        extra_runs=tuple(extra_run or ()),
    )  # fmt: skip
    res["command"] = "archtools " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    files = write_train_report(res, out)
    rows = [[r["variant"], r["test_kp_err_px"], r["test_add_s"], r["s_per_step"]]
            for r in res["results"]]  # fmt: skip
    emit(Output(data=res, tables=[Table(["variant", "test px", "test ADD(-S)", "s/step"], rows)],
                summary=[("report", str(files[0]))]), fmt)  # fmt: skip


app = typer.Typer()
"""The commands of this module (the ``bench`` group), added to the main app by ``cli.main``."""
bench_app.add_typer(commands_data.bench_commands)
app.add_typer(bench_app, name="bench")


@bench_app.command("latency")
def bench_latency(
    resolution: str = typer.Option("64x64", "--resolution", "-r", help="Search and timing HxW."),
    budgets: str = typer.Option(
        "0.3,0.5",
        "--budgets",
        help="Budgets as fractions of the restricted space's dearest "
        "architecture's table latency (comma-separated).",
    ),
    steps: int = typer.Option(80, "--steps", help="Search steps per budget."),
    threads: int = typer.Option(1, "--threads", help="ONNX Runtime intra-op threads."),
    n_error: int = typer.Option(20, "--n-error", help="Architectures timed for the table's error."),
    table: Path | None = typer.Option(
        None, "--table", help="A latency table at the resolution (default: build one)."
    ),
    clock: str = typer.Option("wall", "--clock", help="wall or cpu."),
    runs: Path = typer.Option(
        Path("runs") / "bench-latency", "--runs", help="Directory of the table and searches."
    ),
    out: Path = typer.Option(
        REPORTS / "latency-budget.md", "--out", "-o", help="Markdown report (.json beside)."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bars."),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Latency-budgeted searches: each fitted architecture measured against its budget plus the
    table's measured error (ONNX Runtime)."""
    from archtools.bench.latency import run_latency_budget_bench
    from archtools.errors import ArchtoolsError
    from archtools.space.macro import parse_resolution

    h, w = parse_resolution(resolution)
    try:
        fracs = tuple(float(b) for b in budgets.split(",") if b.strip())
    except ValueError:
        bad = f"--budgets must be comma-separated numbers, got {budgets!r}"
        raise ArchtoolsError(bad) from None
    res = run_latency_budget_bench(
        h, w, fracs, steps=steps, threads=threads, n_error=n_error,
        table_path=None if table is None else str(table), runs=str(runs), report=str(out),
        clock=clock, progress=progress,
    )  # fmt: skip
    cols = ["budget ms", "fitted ms (table)", "measured ms", "bound ms", "within bound"]
    rows = [[r["budget_ms"], r["fitted_ms"], r["measured_ms"], r["bound_ms"],
             r["within_bound"]] for r in res["results"]]  # fmt: skip
    summary = [("table error 5-95 %", f"{res['error_quantiles'][5]:+.3f} .. "
                                      f"{res['error_quantiles'][95]:+.3f}"),
               ("report", str(out))]  # fmt: skip
    emit(Output(data=res, tables=[Table(cols, rows)], summary=summary), fmt)


@bench_app.command("export")
def bench_export(
    presets: str = typer.Option(
        "linemod,speedplus", "--presets", help="Presets whose sizes to check (comma-separated)."
    ),
    exporter: str = typer.Option("torchscript", "--exporter", help="torchscript or dynamo."),
    out: Path = typer.Option(
        REPORTS / "export-equality.md", "--out", "-o", help="Markdown report (.json beside)."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bars."),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Every part of the space (stem, candidates, adds, fusions, head) exported to ONNX at the
    presets' sizes and compared with PyTorch on ONNX Runtime."""
    from archtools.bench.export import run_export_bench
    from archtools.space.macro import get_preset

    names = tuple(p.strip() for p in presets.split(",") if p.strip())
    for n in names:
        get_preset(n)  # an unknown preset: a clear error before any work
    res = run_export_bench(names, exporter=exporter, report=str(out), progress=progress)
    cols = ["preset", "parts", "equal", "worst relative error", "s"]
    rows = [[n, p["parts"], p["equal"], p["worst"]["rel_err"] if p["worst"] else None,
             p["seconds"]] for n, p in res["presets"].items()]  # fmt: skip
    slim = {**res, "presets": {n: {k: v for k, v in p.items() if k != "rows"}
                               for n, p in res["presets"].items()}}  # fmt: skip
    emit(Output(data=slim, tables=[Table(cols, rows)], summary=[("report", str(out))]), fmt)
