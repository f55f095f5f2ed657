"""``archtools validate``, ``archtools spec schema|id|from-id`` and ``archtools sample``.

Thin commands over :mod:`archtools.spec`: parse the flags, call the library, print. Bad input
raises :class:`~archtools.errors.ArchtoolsError` (one line, exit 2, via ``cli.main.main``);
``validate`` reports every file and exits 2 when any is invalid.

Example:
    >>> r = validate_files([Path("/nonexistent/a.json")])[0]
    >>> r["valid"], r["error"]
    (False, '/nonexistent/a.json: cannot read spec: file not found')
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from archtools.cli.common import (
    CONVENTION_OPTION,
    FORMAT_OPTION,
    PRESET_HELP,
    RESOLUTION_HELP,
    resolve_resolution,
)
from archtools.cli.output import Format, Output, Table, emit
from archtools.errors import ArchtoolsError
from archtools.io import atomic_write_text
from archtools.space.macro import DEFAULT_PRESET
from archtools.spec import (
    SAMPLE_NAME_FORMAT,
    dumps_spec,
    load_spec,
    sample_specs,
    save_spec,
    spec_from_id,
    spec_schema,
    spec_to_dict,
    validate_files,
)

app = typer.Typer()
"""The commands of this module (``validate``, ``sample``, the ``spec`` group)."""

spec_app = typer.Typer(
    help="Discrete-architecture spec files (archtools.arch/1): JSON schema and compact ids.",
    no_args_is_help=True,
)

KEYPOINTS_HELP = "Keypoint count K; overrides the preset's."
OUTPUT_HELP = "Write to this file (atomically) instead of printing."


def _shape(
    resolution: str | None, preset: str | None, keypoints: int | None
) -> tuple[int, int, int]:
    """(height, width, keypoints) from the flags; the preset fills what is not given."""
    h, w, k = resolve_resolution(resolution, preset)
    if keypoints is not None and keypoints < 1:
        raise ArchtoolsError(f"must be >= 1, got {keypoints}", where="--keypoints")
    return h, w, k if keypoints is None else keypoints


def _write_or_print(text: str, output: Path | None) -> None:
    if output is None:
        sys.stdout.write(text)
    else:
        atomic_write_text(output, text)
        if str(output) != "-":
            typer.echo(f"wrote {output}", err=True)


@app.command("validate")
def validate(
    specs: list[Path] = typer.Argument(..., help="Spec files to check.", show_default=False),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Check spec files: "ok PATH (compact id)" per valid one, the error per invalid one.

    Exits 2 when any file is invalid.
    """
    results = validate_files(specs)
    if fmt is Format.table:
        for r in results:
            if r["valid"]:
                typer.echo(f"ok {r['path']} ({r['id']})")
            else:
                typer.echo(f"invalid: {r['error']}", err=True)
    else:
        rows = [
            [r["path"], "ok" if r["valid"] else "invalid", r["id"] or r["error"]] for r in results
        ]
        emit(Output(data=results, tables=[Table(["path", "status", "id / error"], rows)]), fmt)
    if not all(r["valid"] for r in results):
        raise typer.Exit(code=2)


@spec_app.command("schema")
def schema(
    output: Path | None = typer.Option(None, "--output", "-o", help=OUTPUT_HELP),
) -> None:
    """Print the JSON Schema (draft 2020-12) of a spec file."""
    _write_or_print(json.dumps(spec_schema(), indent=2) + "\n", output)


@spec_app.command("id")
def spec_id(spec: Path = typer.Argument(..., help="A spec file.", show_default=False)) -> None:
    """Print the compact id of a spec file's architecture."""
    typer.echo(load_spec(spec).compact_id())


@spec_app.command("from-id")
def from_id(
    compact_id: str = typer.Argument(..., help="A compact id.", show_default=False),
    name: str | None = typer.Option(None, "--name", help="Spec name (default 'unnamed')."),
    resolution: str | None = typer.Option(None, "--resolution", "-r", help=RESOLUTION_HELP),
    keypoints: int | None = typer.Option(None, "--keypoints", "-k", help=KEYPOINTS_HELP),
    preset: str = typer.Option(DEFAULT_PRESET, "--preset", help=PRESET_HELP),
    output: Path | None = typer.Option(None, "--output", "-o", help=OUTPUT_HELP),
) -> None:
    """Print (or write) the spec of a compact id."""
    h, w, k = _shape(resolution, preset, keypoints)
    spec = spec_from_id(compact_id, name=name, height=h, width=w, keypoints=k)
    _write_or_print(dumps_spec(spec), output)


@app.command("sample")
def sample(
    n: int = typer.Option(1, "--n", "-n", help="Number of specs."),
    seed: int = typer.Option(0, "--seed", help="Seed; sample i depends only on (seed, i)."),
    out: Path | None = typer.Option(
        None, "--out", help="Write DIR/sample_0000.json, ... instead of JSON lines on stdout."
    ),
    resolution: str | None = typer.Option(None, "--resolution", "-r", help=RESOLUTION_HELP),
    keypoints: int | None = typer.Option(None, "--keypoints", "-k", help=KEYPOINTS_HELP),
    preset: str = typer.Option(DEFAULT_PRESET, "--preset", help=PRESET_HELP),
    budget_gflops: float | None = typer.Option(
        None, "--budget-gflops", help="Draw uniformly among the architectures within this budget."
    ),
    min_gflops: float | None = typer.Option(
        None,
        "--min-gflops",
        help="With --budget-gflops: only architectures of at least this many GFLOPs (inclusive).",
    ),
    convention: str = CONVENTION_OPTION,
    budget_ms: float | None = typer.Option(
        None, "--budget-ms", help="Instead, draw among those within a latency budget in ms "
        "(with --latency-table).",
    ),
    latency_table: Path | None = typer.Option(
        None, "--latency-table", help="Latency table (archtools latency table) for --budget-ms."
    ),
) -> None:
    """Draw N uniformly random architectures of fpgnas-v1 as specs."""
    if n < 1:
        raise ArchtoolsError(f"must be >= 1, got {n}", where="--n")
    if seed < 0:
        raise ArchtoolsError(f"must be >= 0, got {seed}", where="--seed")
    h, w, k = _shape(resolution, preset, keypoints)
    from archtools.cli.commands_budget import latency_budget

    flops_given = budget_gflops is not None or min_gflops is not None
    lat = latency_budget(budget_ms, latency_table, h, w, k, flops_given=flops_given)
    if lat is not None:
        from archtools.budget import sample_specs_under_budget

        costs, budget_ns = lat
        specs = sample_specs_under_budget(n, seed, h, w, k, budget_ns, costs=costs)
    elif budget_gflops is None:
        if min_gflops is not None:
            raise ArchtoolsError("needs --budget-gflops (the upper end)", where="--min-gflops")
        specs = sample_specs(n, seed, h, w, k)
    else:
        from archtools.budget import sample_specs_under_budget
        from archtools.cli.commands_budget import to_flops

        budget = to_flops(budget_gflops, "--budget-gflops")
        low = None if min_gflops is None else to_flops(min_gflops, "--min-gflops")
        if low is not None and low > budget:
            raise ArchtoolsError(
                f"{min_gflops} is above the budget {budget_gflops}", where="--min-gflops"
            )
        specs = sample_specs_under_budget(
            n, seed, h, w, k, budget, min_flops=low, convention=convention
        )
    if out is None:
        for s in specs:
            sys.stdout.write(json.dumps(spec_to_dict(s), ensure_ascii=False) + "\n")
        return
    if out.exists() and not out.is_dir():
        raise ArchtoolsError("not a directory", where=str(out))
    for i, s in enumerate(specs):
        save_spec(s, out / f"{SAMPLE_NAME_FORMAT.format(index=i)}.json")
    typer.echo(f"wrote {n} specs to {out}", err=True)


app.add_typer(spec_app, name="spec")
