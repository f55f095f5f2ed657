"""``archtools flops SPEC`` and ``archtools conventions``: what an architecture costs, per dialect.

The analytic path imports neither torch nor pandas, so it answers in a fraction of a second;
``--verify`` builds the network and traces it with fvcore (torch imported only then). The
tables are built by the library (:mod:`archtools.flops.format`, :mod:`archtools.flops.compare`).
"""

from __future__ import annotations

from pathlib import Path

import typer

from archtools.cli.common import (
    ARCH_STEP_OPTION,
    ARCH_THRESHOLD_OPTION,
    CONVENTION_OPTION,
    FORMAT_OPTION,
    RESOLUTION_HELP,
    architecture,
)
from archtools.cli.output import Format, Output, Table, emit
from archtools.errors import ArchtoolsFailure

app = typer.Typer()
"""The commands of this module (``flops``, ``conventions``), added to the main app."""


@app.command("flops")
def flops(
    spec: Path = typer.Argument(
        ...,
        help="Discrete-architecture spec (archtools.arch/1 JSON), or a run directory (its "
        "final_spec.json; --step/--threshold: a trace step, unfitted).",
    ),
    resolution: str | None = typer.Option(
        None, "--resolution", "-r", help=RESOLUTION_HELP + " Default: the spec's input."
    ),
    convention: str = CONVENTION_OPTION,
    training: bool = typer.Option(
        False,
        "--training",
        help="Count training mode (batch norm in training, for the dialects whose tool "
        "honours the mode).",
    ),
    compare: bool = typer.Option(
        False,
        "--compare",
        help="Every dialect's total, its ratio to fvcore and the difference per op kind "
        "with both rules (analytic, no torch).",
    ),
    verify: bool = typer.Option(
        False,
        "--verify",
        help="Also build the network and count it with the convention's own tool (fvcore for "
        "fvcore, thop for thop, ...; fvcore's convention where that tool is not installed); "
        "exit 1 on any mismatch.",
    ),
    step: int | None = ARCH_STEP_OPTION,
    threshold: float | None = ARCH_THRESHOLD_OPTION,
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Per-layer FLOPs, params and share of total of a spec, analytic (no torch)."""
    from archtools.flops import get_convention
    from archtools.space.macro import parse_resolution

    sp = architecture(spec, step, threshold)
    h, w = parse_resolution(resolution) if resolution else (sp.input.height, sp.input.width)
    if compare:
        from archtools.flops.compare import compare_dialects

        c = compare_dialects(sp.to_arch(), h, w, sp.keypoints, training)
        tables = [Table(cols, rows, title) for title, cols, rows in c.tables]
        emit(Output(data=c.data, tables=tables, summary=c.summary), fmt)
        return
    from archtools.flops.format import cost_table

    conv = get_convention(convention).name
    t = cost_table(
        sp.to_arch(),
        h,
        w,
        sp.keypoints,
        conv,
        name=sp.name,
        source=str(spec),
        training=training,
    )
    out = Output(data=t.data, tables=[Table(t.columns, t.rows)], summary=t.summary)
    if verify:
        from archtools.verify import TOOL_OF, tool_status, verify_arch, verify_dialect_arch

        tool = TOOL_OF.get(conv)
        usable, why = tool_status(tool) if tool is not None else (False, "no tool of its own")
        if conv != "fvcore" and tool is not None and usable:
            check = verify_dialect_arch(conv, sp.to_arch(), h, w, sp.keypoints, training)
            checks, against = [check], f"{conv} ({tool})"
            said = f"{conv}: analytic {check.analytic} vs {tool} {check.measured}: " + (
                "equal" if check.ok else "MISMATCH"
            )
        else:
            rep = verify_arch(sp.to_arch(), h, w, sp.keypoints)
            checks, against, said = rep.checks, "fvcore", rep.summary()
            if conv != "fvcore":
                what = f"{tool} {why}" if tool else "no tool of its own (derived)"
                out.summary.append(("note", f"{conv}: {what}; verified fvcore's convention"))
        bad = [c for c in checks if not c.ok]
        out.data["verify"] = {
            "ok": not bad,
            "against": against,
            "checks": len(checks),
            "mismatches": [c.__dict__ for c in bad],
        }
        out.summary.append(("verify", said))
        emit(out, fmt)
        if bad:
            first = bad[0]
            raise ArchtoolsFailure(
                f"{len(bad)} mismatches against {against}, e.g. {first.item} "
                f"{first.quantity}: analytic {first.analytic} != measured {first.measured}"
            )
        return
    emit(out, fmt)


@app.command("conventions")
def conventions(
    report: Path | None = typer.Option(
        None,
        "--report",
        help="Instead, write the dialects page (e.g. reports/flops-dialects.md): the demo "
        "architecture and samples at the paper's budgets, counted in every dialect.",
    ),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """List the FLOPs conventions (dialects): tool, version, mode, rules and known bugs."""
    if report is not None:
        from archtools.bench.flops import write_dialects_report

        write_dialects_report(report)
        emit(Output(data={"written": str(report)}, summary=[("written", str(report))]), fmt)
        return
    from archtools.flops.compare import conventions_table
    from archtools.verify import TOOL_OF, tool_status

    cols, rows, data = conventions_table()
    cols.insert(2, "here")
    for row, d in zip(rows, data, strict=True):
        tool = TOOL_OF.get(d["name"], "torch-train" if d["name"] == "torch-train-corrected" else "")
        if "alias_of" in d or not tool:
            row.insert(2, "")
            continue
        ok, why = tool_status(tool)
        d["tool_imports"], d["tool_status"] = ok, why
        row.insert(2, why if tool == TOOL_OF.get(d["name"]) else f"derived from {tool}: {why}")
    emit(Output(data=data, tables=[Table(cols, rows)]), fmt)
