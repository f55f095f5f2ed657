"""Analysis commands: ``trace``, ``discretize``, ``plot ...``, ``graph``, ``diff``, ``report``.

Thin typer commands over :mod:`archtools.analysis` (torch-free): parse the flags, call the
library, print through :func:`~archtools.cli.output.emit`. A RUN is a run directory holding
``gates.csv|parquet`` (and usually ``scalars.*``); where a run does not say its resolution,
``--resolution HxW`` gives it (default: the linemod preset, and the output says so).

Example:
    >>> from typer.testing import CliRunner
    >>> from archtools.cli.main import app
    >>> r = CliRunner().invoke(app, ["plot", "--help"])
    >>> r.exit_code, "gates" in r.output
    (0, True)
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Any

import typer

from archtools.cli.common import FORMAT_OPTION, architecture
from archtools.cli.output import Format, Output, Table, emit, say
from archtools.errors import ArchtoolsError
from archtools.space.macro import parse_resolution

app = typer.Typer()
"""The commands of this module (the ``plot`` group among them)."""

plot_app = typer.Typer(
    help="Plots of a run (gates, heatmap, flops, polarization, sensitivity) or a spec (arch); "
    "PNG, SVG or PDF by the suffix of -o.",
    no_args_is_help=True,
)

RUN_HELP = "Run directory (gates.csv|parquet, scalars.*, optional config and final_spec.json)."
RES_HELP = (
    "Input resolution HxW of a run whose directory does not say it (default 512x512, linemod)."
)
THRESHOLD_HELP = "Keep candidates whose weight is >= this."
OUT_FILE_HELP = "Image to write: .png, .svg or .pdf."


def _res(resolution: str | None) -> tuple[int, int] | None:
    return parse_resolution(resolution) if resolution else None


def _trace(run: Path, resolution: str | None) -> Any:
    from archtools.analysis.trace import read_trace

    return read_trace(run, resolution=_res(resolution))


def _say(msg: str) -> None:
    say(msg)  # once: a warning the CLI printed already is not repeated


def _notes(trace: Any) -> None:
    for d in trace.damage:
        _say(f"warning: {d.message()}")
    for n in trace.notes:
        _say(f"note: {n}")


@app.command("trace")
def trace_summary(
    run: Path = typer.Argument(..., help=RUN_HELP, show_default=False),
    threshold: float = typer.Option(0.5, "--threshold", "-t", help=THRESHOLD_HELP),
    resolution: str | None = typer.Option(None, "--resolution", "-r", help=RES_HELP),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Summary of a run's gate trace: steps, damage, gate, budget, polarisation, flips, FLOPs."""
    from archtools.analysis.metrics import compute_metrics
    from archtools.analysis.report_tables import trace_data, trace_layer_table, trace_summary

    t = _trace(run, resolution)
    m = compute_metrics(t, threshold)
    cols, rows = trace_layer_table(t, m, threshold)
    emit(Output(trace_data(t, m), [Table(cols, rows, "per layer")], trace_summary(t, m)), fmt)
    if fmt is not Format.json:
        _notes(t)


def _fit_rows(meta: dict[str, Any], budget: float | None, fit: str) -> list[tuple[str, str]]:
    """Budget, expected, thresholded and fitted: GFLOPs, or ms against a latency table."""
    f = meta["fit"]
    if f.get("unit") == "ms":  # a latency budget (archtools.budget.latency)
        unit, b, digits = "ms", float(f["budget_ms"]), 4
        vals = {k: f[f"{k}_ms"] for k in ("expected", "thresholded", "fitted")}
        head = f"{b:.4f} (fit: {fit}; latency table {f.get('latency_table')})"
    else:
        assert budget is not None  # a fit is made only to a budget
        unit, b, digits = "GFLOPs", budget, 5
        vals = {"expected": meta["expected_gflops"],
                **{k: f[f"{k}_gflops"] for k in ("thresholded", "fitted")}}  # fmt: skip
        head = f"{b:.5f} (fit: {fit})"
    return [(f"budget {unit}", head)] + [
        (f"{k} {unit}", f"{v:.{digits}f} ({(v - b) / b:+.2%})") for k, v in vals.items()
    ]


@app.command("discretize")
def discretize_cmd(
    run: Path = typer.Argument(..., help=RUN_HELP, show_default=False),
    threshold: float | None = typer.Option(
        None,
        "--threshold",
        "-t",
        help="Keep candidates whose weight is >= this, at a trace step (default 0.5).",
    ),
    step: int | None = typer.Option(
        None,
        "--step",
        "-s",
        help="Logged step of the trace (default: the run's final selection, which gives its "
        "final_spec.json; else the last step).",
    ),
    mode: str = typer.Option(
        "auto", "--mode", help="auto (argmax for softmax/DARTS gates), threshold or argmax."
    ),
    gate: str | None = typer.Option(
        None, "--gate", help="Override the gate kind: polarized, softmax or sigmoid."
    ),
    name: str | None = typer.Option(None, "--name", help="Spec name (default: <run>-step<S>)."),
    output: Path | None = typer.Option(
        None, "--output", "-o", help="Write the spec here (atomically)."
    ),
    resolution: str | None = typer.Option(None, "--resolution", "-r", help=RES_HELP),
    fit: str | None = typer.Option(
        None,
        "--fit",
        help="Fit to the run's budget (archtools.budget.fit): budget "
        "(remove lowest-weight candidates until it fits), fill (then add back), or none "
        "(default: the run's final selection's, else budget).",
    ),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Discretise a run into a spec (weight >= threshold; empty layer keeps its largest), fitted
    to the run's budget; expected, thresholded and fitted GFLOPs (ms against the latency table,
    for a latency-budgeted search) shown side by side.

    Without --step, --threshold, --mode or --gate, a search's final selection
    (final_selection.json: the weights after its last architecture update) is decided again:
    the result is its final_spec.json. With them, a step of the trace (whose weights are those
    the step's architecture update started from). With --format json the spec itself is
    printed (pipe it to a file, or use -o).
    """
    import dataclasses

    from archtools.analysis.discrete import (
        discretize,
        discretize_final,
        fit_step_to_latency,
        trace_latency_budget,
    )
    from archtools.analysis.final import FINAL_SELECTION_NAME, read_selection
    from archtools.analysis.report_tables import spec_layer_table
    from archtools.budget.fit import fit_spec
    from archtools.spec import save_spec, spec_to_dict

    t = _trace(run, resolution)
    asked = step is not None or threshold is not None or mode != "auto" or gate is not None
    final = None if asked else read_selection(run)
    if final is not None:
        if fit is not None:
            final = dataclasses.replace(final, fit=fit)
        spec = discretize_final(t, final, name=name)
        budget, fit = final.budget_gflops, final.fit or "budget"
        source = f"{FINAL_SELECTION_NAME} (the trainer's final selection, after step {final.step})"
    else:
        spec = discretize(t, 0.5 if threshold is None else threshold, step, mode=mode, gate=gate,
                          name=name)  # fmt: skip
        budget, i, fit = spec.meta["budget_gflops"], t.step_index(step), fit or "budget"
        source = f"trace step {spec.meta['step']} (the weights before its architecture update)"
        latency = trace_latency_budget(t)
        if latency is not None:  # a latency-budgeted search: its fit, against its table
            spec = fit_step_to_latency(spec, t, i, latency, fit)
        elif budget is not None:
            held = {"held": t.held, "fusion_held": t.fusion_held, "mode": fit,
                    "keep_one": spec.meta.get("mode") == "argmax"}  # fmt: skip
            spec, _ = fit_spec(spec, t.weights[i], t.fusion[i], budget, t.costs(), **held)
    if output is not None:
        save_spec(spec, output)
        if str(output) == "-":  # stdout holds the spec alone, for a pipe
            return
    meta = spec.meta
    summary = [
        ("name", spec.name),
        ("source", source),
        ("compact id", spec.compact_id()),
        ("step", str(meta["step"])),
        ("mode", f"{meta['mode']} ({meta['mode_reason']})"),
        ("fusion", spec.fusion),
        ("GFLOPs", f"{meta['gflops']:.4f} (expected {meta['expected_gflops']:.4f})"),
    ]
    if "fit" in meta:  # side by side with their gaps to the budget
        rows = _fit_rows(meta, budget, fit)
        if meta["fit"].get("unit") == "ms":  # a latency budget: the GFLOPs row stays
            summary += rows
        else:
            summary[-1:] = rows
    summary += [
        ("input", f"{spec.input.height}x{spec.input.width} ({meta['resolution_source']})"),
    ]
    if output is not None:
        summary.append(("written", str(output)))
    table = Table(*spec_layer_table(spec))
    emit(Output(spec_to_dict(spec), [table], summary), fmt)
    if fmt is not Format.json:
        _notes(t)


def _save(fig: Any, out: Path) -> None:
    from archtools.analysis.plots import save_figure

    save_figure(fig, out)
    _say(f"wrote {out}")


OUT_OPT = typer.Option(..., "--output", "-o", help=OUT_FILE_HELP, show_default=False)
RUN_ARG = typer.Argument(..., help=RUN_HELP, show_default=False)
RES_OPT = typer.Option(None, "--resolution", "-r", help=RES_HELP)
THR_OPT = typer.Option(0.5, "--threshold", "-t", help=THRESHOLD_HELP)
ARCH_HELP = (
    "Spec file, or a run directory: its final_spec.json (fitted to the budget); "
    "--step/--threshold: a step of its trace, thresholded, not fitted."
)
ARCH_STEP_OPT = typer.Option(
    None, "--step", "-s", help="A run's trace at this logged step instead of its final_spec.json."
)
ARCH_THR_OPT = typer.Option(
    None,
    "--threshold",
    "-t",
    help="A run's trace step (the last, or --step) with this keep threshold instead of its "
    "final_spec.json (default 0.5 with --step).",
)


@plot_app.command("gates")
def plot_gates_cmd(
    run: Path = RUN_ARG,
    output: Path = OUT_OPT,
    threshold: float = THR_OPT,
    resolution: str | None = RES_OPT,
) -> None:
    """Gate trajectories: one panel per layer and the fusion, threshold line, decision steps."""
    from archtools.analysis.plots import plot_gates

    _save(plot_gates(_trace(run, resolution), threshold), output)


@plot_app.command("heatmap")
def plot_heatmap_cmd(
    run: Path = RUN_ARG,
    output: Path = OUT_OPT,
    threshold: float = THR_OPT,
    step: int | None = typer.Option(None, "--step", "-s", help="Logged step (default: the last)."),
    resolution: str | None = RES_OPT,
) -> None:
    """Layer x candidate weights at a step, the selected cells outlined, and the fusion."""
    from archtools.analysis.plots import plot_heatmap

    _save(plot_heatmap(_trace(run, resolution), step, threshold), output)


@plot_app.command("flops")
def plot_flops_cmd(
    run: Path = RUN_ARG,
    output: Path = OUT_OPT,
    threshold: float = THR_OPT,
    resolution: str | None = RES_OPT,
) -> None:
    """Expected and discretised FLOPs over steps, the budget line, hinge-active steps, eps."""
    from archtools.analysis.plots import plot_flops

    t = _trace(run, resolution)
    _save(plot_flops(t, threshold=threshold), output)
    _notes(t)


@plot_app.command("polarization")
def plot_polarization_cmd(
    run: Path = RUN_ARG,
    output: Path = OUT_OPT,
    threshold: float = THR_OPT,
    resolution: str | None = RES_OPT,
) -> None:
    """Share of polarised gates over steps, and survivors per layer."""
    from archtools.analysis.plots import plot_polarization

    _save(plot_polarization(_trace(run, resolution), threshold=threshold), output)


@plot_app.command("sensitivity")
def plot_sensitivity_cmd(
    run: Path = RUN_ARG,
    output: Path = OUT_OPT,
    threshold: float = THR_OPT,
    resolution: str | None = RES_OPT,
) -> None:
    """GFLOPs of the discrete architecture as the threshold sweeps 0.05..0.95."""
    from archtools.analysis.metrics import compute_metrics
    from archtools.analysis.plots import plot_sensitivity

    t = _trace(run, resolution)
    _save(plot_sensitivity(t, compute_metrics(t, threshold)), output)


@plot_app.command("arch")
def plot_arch_cmd(
    spec: Path = typer.Argument(..., help=ARCH_HELP, show_default=False),
    output: Path = OUT_OPT,
    resolution: str | None = RES_OPT,
    step: int | None = ARCH_STEP_OPT,
    threshold: float | None = ARCH_THR_OPT,
) -> None:
    """Draw an architecture like the paper's figure 3: stacked blocks per layer, FLOPs, fusion."""
    from archtools.analysis.archplot import plot_arch

    _save(plot_arch(architecture(spec, step, threshold, _res(resolution))), output)


@app.command("graph")
def graph_cmd(
    spec: Path = typer.Argument(..., help=ARCH_HELP, show_default=False),
    output: Path = typer.Option(
        ..., "--output", "-o", help="Graph file: .graphml or .json (node-link).", show_default=False
    ),
    resolution: str | None = RES_OPT,
    step: int | None = ARCH_STEP_OPT,
    threshold: float | None = ARCH_THR_OPT,
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Export an architecture as a networkx graph (stem, blocks, layer sums, fusion taps, head)."""
    from archtools.analysis.graph import arch_graph, write_graph

    g = arch_graph(architecture(spec, step, threshold, _res(resolution)))
    write_graph(g, output)
    data = {
        "output": str(output),
        "nodes": g.number_of_nodes(),
        "edges": g.number_of_edges(),
        **g.graph,
    }
    emit(Output(data, summary=[(k, str(v)) for k, v in data.items()]), fmt)


def _diff_output(d: dict[str, Any]) -> Output:
    from archtools.analysis.report_tables import diff_summary, diff_table

    return Output(d, [Table(*diff_table(d))], diff_summary(d))


def _consensus_output(c: dict[str, Any]) -> Output:
    from archtools.analysis.report_tables import consensus_summary, consensus_table

    return Output(c, [Table(*consensus_table(c))], consensus_summary(c))


@app.command("diff")
def diff_cmd(
    specs: list[Path] = typer.Argument(
        ...,
        help="Two specs or run directories (each its final_spec.json; --step/--threshold: "
        "a trace step, unfitted): A B; any number with --consensus.",
        show_default=False,
    ),
    consensus_flag: bool = typer.Option(
        False,
        "--consensus",
        help="Selection frequency per candidate and the majority architecture of all the specs.",
    ),
    threshold: float | None = ARCH_THR_OPT,
    step: int | None = ARCH_STEP_OPT,
    resolution: str | None = RES_OPT,
    output: Path | None = typer.Option(
        None, "--output", "-o", help="With --consensus: write the majority spec here."
    ),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Compare two architectures per layer: added, removed, kept, Jaccard, FLOPs/params deltas."""
    from archtools.analysis.diff import consensus, diff_specs

    if not consensus_flag and len(specs) != 2:
        raise ArchtoolsError(
            f"diff takes exactly two specs (A B), got {len(specs)}; use --consensus for more"
        )
    loaded = [architecture(p, step, threshold, _res(resolution)) for p in specs]
    if consensus_flag:
        c = consensus(loaded)
        if output is not None:
            from archtools.spec import parse_spec, save_spec

            save_spec(parse_spec(c["majority"]), output)
        emit(_consensus_output(c), fmt)
    else:
        emit(_diff_output(diff_specs(loaded[0], loaded[1])), fmt)


@app.command("report")
def report_cmd(
    inputs: list[Path] = typer.Argument(
        ...,
        help="Run directories (each its final_spec.json; --step/--threshold: a trace step, "
        "unfitted) and/or spec files.",
        show_default=False,
    ),
    output: Path = typer.Option(
        ..., "--output", "-o", help="Directory for report.html and report.md.", show_default=False
    ),
    resolution: str | None = RES_OPT,
    compare: Path | None = typer.Option(
        None, "--compare", help="A spec or run to diff the first input against."
    ),
    eval_file: Path | None = typer.Option(
        None, "--eval", help="Pose results (JSON object, e.g. archtools eval --format json)."
    ),
    threshold: float | None = ARCH_THR_OPT,
    step: int | None = ARCH_STEP_OPT,
    title: str | None = typer.Option(None, "--title", help="Report title."),
) -> None:
    """Write a self-contained HTML report and its Markdown twin of runs and specs."""
    from archtools.analysis.report import write_report

    flags = {
        "--resolution": resolution,
        "--compare": compare,
        "--eval": eval_file,
        "--threshold": threshold,
        "--step": step,
        "--title": title,
    }
    cmd = " ".join(
        [
            "archtools report",
            *(shlex.quote(str(p)) for p in inputs),
            "-o",
            shlex.quote(str(output)),
            *(f"{k} {shlex.quote(str(v))}" for k, v in flags.items() if v is not None),
        ]
    )
    files = write_report(
        inputs,
        output,
        resolution=_res(resolution),
        compare=compare,
        eval_path=eval_file,
        threshold=threshold,
        title=title,
        command=cmd,
        step=step,
    )
    typer.echo(f"wrote {files.html} and {files.markdown} ({len(files.images)} images)")


@app.command("synth-trace")
def synth_trace_cmd(
    run: Path = typer.Argument(..., help="Run directory to write.", show_default=False),
    steps: int = typer.Option(600, "--steps", help="Optimiser steps (308 rows each)."),
    resolution: str = typer.Option("512x512", "--resolution", "-r", help="Input HxW."),
    budget: float | None = typer.Option(
        None, "--budget", help="GFLOPs budget (default: 45% of the initial expected FLOPs)."
    ),
    gate: str = typer.Option("polarized", "--gate", help="polarized, softmax or sigmoid."),
    seed: int = typer.Option(0, "--seed", help="Random seed."),
    table: str = typer.Option("csv", "--table", help="csv or parquet."),
    config: bool = typer.Option(True, "--config/--no-config", help="Also write config.json."),
) -> None:
    """Write a synthetic gate trace (a simulated gated search) for trying the analysis commands."""
    from archtools.analysis.synth import synth_run

    if table not in ("csv", "parquet"):
        raise ArchtoolsError(f"expected csv or parquet, got {table!r}", where="--table")
    h, w = parse_resolution(resolution)
    d = synth_run(
        run,
        fmt=table,
        config=config,
        steps=steps,
        height=h,
        width=w,
        budget_gflops=budget,
        gate=gate,
        seed=seed,
    )
    typer.echo(f"wrote {d / ('gates.' + table)} ({steps * 308:,} rows)")


app.add_typer(plot_app, name="plot")
