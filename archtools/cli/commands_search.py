"""``archtools search`` (the supernet search) and ``archtools train SPEC`` (a discrete network).

Both read an optional YAML/JSON ``--config``, let the flags (and ``--set KEY=VALUE``) override
it, save the resolved config into ``--out`` and train there with a progress bar; at the end they
print a summary (``--format table|json|md``). ``--resume`` continues a run from its last
checkpoint with its saved config (only ``steps``/``epochs`` and runtime keys may change); on a
finished run it changes nothing and says so. ``--restart`` discards the run in ``--out`` and
starts over. A run directory is locked while its run lives: a second run on it is refused.
Under ``torchrun --nproc_per_node N -m archtools search ...`` (or ``srun``, whose task
variables are mapped) every process runs the command and rank 0 writes the run directory and
prints. SIGTERM writes a checkpoint and stops (exit 1); ``--resume`` continues.

Example:
    >>> _overrides("48x64", 5, None, ["seed=2", "gate=darts"], None, gate="sigmoid")
    {'seed': 2, 'gate': 'sigmoid', 'steps': 5, 'height': 48, 'width': 64}
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import typer

from archtools.cli.commands_data import (
    DATA_OPTION,
    LAYOUT_OPTION,
    OBJECT_OPTION,
    SPLIT_OPTION,
    SUBSET_OPTION,
    data_block,
)
from archtools.cli.common import ARCH_STEP_OPTION, CONVENTION_HELP, FORMAT_OPTION, architecture
from archtools.cli.output import Format, Output, Table, emit
from archtools.errors import ArchtoolsError
from archtools.search.config import DEFAULT_TRAIN_STEPS

OUT_HELP = "Run directory to write (config.yaml, traces, checkpoints, final spec, run.json)."
CONFIG_HELP = "YAML or JSON config file; the flags override it."
SET_HELP = "Override any config key: KEY=VALUE (repeatable; VALUE parsed as YAML)."
# options that `search` and `train` share
CONFIG_OPTION = typer.Option(None, "--config", "-c", help=CONFIG_HELP)
RESUME_OPTION = typer.Option(
    False, "--resume", help="Continue from checkpoints/last.pt (a finished run is left as it is)."
)
RESTART_OPTION = typer.Option(
    False,
    "--restart",
    help="Discard the run in --out (only the files a run writes) and start over, e.g. one "
    "killed before its first checkpoint.",
)
SET_OPTION = typer.Option(None, "--set", help=SET_HELP)
PROGRESS_OPTION = typer.Option(None, "--progress/--no-progress", help="Progress bar.")


def _resolution(text: str | None) -> tuple[int, int] | None:
    from archtools.space.macro import parse_resolution

    return parse_resolution(text) if text else None


def _overrides(
    resolution: str | None,
    steps: int | None,
    epochs: int | None,
    sets: list[str] | None,
    progress: bool | None,
    **flags: Any,
) -> dict[str, Any]:
    from archtools.data.options import merge_blocks
    from archtools.search.config import parse_set_options

    if steps is not None and epochs is not None:
        raise ArchtoolsError("give --steps or --epochs, not both")
    hw = _resolution(resolution)
    out = parse_set_options(sets)  # the flags given win over --set; those not given are None
    given = {**flags, "steps": steps, "epochs": epochs, "progress": progress}
    out = merge_blocks(out, {k: v for k, v in given.items() if v is not None})
    if steps is not None or epochs is not None:
        out.pop("epochs" if steps is not None else "steps", None)
    if hw is not None:
        out["height"], out["width"] = hw
    return out


def _merged(
    build: Any,
    out: Path,
    config: Path | None,
    overrides: dict[str, Any],
    resume: bool,
    base: dict[str, Any] | None = None,
) -> Any:
    """The config: (saved config on resume, or ``base``) <- the file <- the flags."""
    from archtools.search.config import CONFIG_NAME, check_resume_config, load_config_file

    file = load_config_file(config) if config else {}
    source = str(config) if config else None
    if file:
        build(file, None, source=source)  # the file's own faults are named by the file
    if not resume:
        return build({**(base or {}), **file}, overrides, source=source)
    saved_path = out / CONFIG_NAME
    if not saved_path.is_file():
        raise ArchtoolsError("nothing to resume: no config.yaml", where=str(out))
    saved = build(load_config_file(saved_path), None, source=str(saved_path))
    cfg = build(saved.to_dict(), {**file, **overrides}, source=str(saved_path))
    resolved = getattr(cfg, "resolved", None)
    check_resume_config(saved.resolved() if resolved else saved, resolved() if resolved else cfg)
    return cfg


def _is_main() -> bool:
    return os.environ.get("RANK", "0") == "0"


def _checkpoint_rows(summary: dict[str, Any]) -> list[tuple[str, str]]:
    """``run.json``'s ``checkpoint``: what the finished run kept, sizes before and after."""
    ck = summary.get("checkpoint")
    if not isinstance(ck, dict):
        return []
    mb = f"{ck['bytes_before'] / 1e6:.1f} MB -> {ck['bytes_after'] / 1e6:.1f} MB"
    what = {"last": "all kept (optimiser state too)", "weights": "weights kept, optimiser "
            "state dropped", "none": "removed"}.get(ck["keep"], ck["keep"])  # fmt: skip
    return [("checkpoint", f"{what}: {mb} (keep_checkpoint: {ck['keep']})")]


def _latency_rows(summary: dict[str, Any]) -> list[tuple[str, str]]:
    """``run.json``'s ``latency`` (a latency budget): expected, thresholded and fitted ms."""
    lat = summary.get("latency")
    if not isinstance(lat, dict):
        return []
    return [("latency (ms, table)", f"budget {lat['budget_ms']:.4g}, expected "
             f"{lat['expected_ms']:.4g}, thresholded {lat['thresholded_ms']:.4g}, fitted "
             f"{lat['fitted_ms']:.4g}")]  # fmt: skip


def _note(note: str | None) -> None:
    if note and _is_main():
        typer.echo(f"note: {note}", err=True)


app = typer.Typer()
"""The commands of this module (``search``, ``train``), added to the main app by ``cli.main``."""


@app.command("search")
def search(
    out: Path = typer.Option(..., "--out", "-o", help=OUT_HELP),
    config: Path | None = CONFIG_OPTION,
    gate: str | None = typer.Option(
        None, "--gate", help="polarized (FPG-NAS), softmax (DARTS) or sigmoid (DNAL)."
    ),
    budget_gflops: float | None = typer.Option(
        None,
        "--budget-gflops",
        help="FLOPs budget in GFLOPs at the search resolution "
        "(default: 40% of the supernet there).",
    ),
    budget_ms: float | None = typer.Option(
        None, "--budget-ms", help="Latency budget in ms (with --latency-table: the hinge and "
        "the fit are on the table's latency instead of FLOPs).",
    ),
    latency_table: Path | None = typer.Option(
        None, "--latency-table", help="Latency table (archtools latency table) at the search "
        "resolution, for --budget-ms.",
    ),
    resolution: str | None = typer.Option(None, "--resolution", help="Input HxW (default 64x64)."),
    steps: int | None = typer.Option(None, "--steps", help="Search steps (default 30)."),
    epochs: int | None = typer.Option(None, "--epochs", help="Search epochs (instead of steps)."),
    batch_size: int | None = typer.Option(
        None, "--batch-size", help="Batch per process (default 4)."
    ),
    seed: int | None = typer.Option(None, "--seed", help="Seed (default 0)."),
    impl: str | None = typer.Option(
        None,
        "--impl",
        help="Supernet implementation: auto (default: on the CPU, both timed for a few steps "
        "at the run's shape before step 1, or the cached verdict; run.json holds the figures), "
        "fused or naive.",
    ),
    convention: str | None = typer.Option(
        None, "--convention", help=CONVENTION_HELP + " Counts the budget and the hinge."
    ),
    resume: bool = RESUME_OPTION,
    restart: bool = RESTART_OPTION,
    data: Path | None = DATA_OPTION,
    layout: str | None = LAYOUT_OPTION,
    objects: list[int] | None = OBJECT_OPTION,
    split: str | None = SPLIT_OPTION,
    subset: float | None = SUBSET_OPTION,
    sets: list[str] | None = SET_OPTION,
    progress: bool | None = PROGRESS_OPTION,
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Search the gated supernet on synthetic, folder, BOP or SPEED+ data (--data,
    --layout); write the run directory."""
    from archtools.search.config import build_search_config as build
    from archtools.search.trainer import run_search

    flags = {
        "data": data_block(data, layout, objects, split, subset),
        "gate": gate,
        "budget_gflops": budget_gflops,
        "budget_ms": budget_ms,
        "latency_table": None if latency_table is None else str(latency_table),
        "batch_size": batch_size,
        "seed": seed,
        "impl": impl,
        "convention": convention,
    }
    over = _overrides(resolution, steps, epochs, sets, progress, **flags)
    cfg = _merged(build, out, config, over, resume)
    result = run_search(cfg, out, resume=resume, restart=restart)
    _note(result.note)
    if _is_main():
        s = result.summary
        rows = [[i, ", ".join(lay)] for i, lay in enumerate(result.spec.layers)]
        rows.append(["fusion", result.spec.fusion])
        emit(
            Output(
                data=s,
                tables=[Table(["layer", "kept"], rows, title="final_spec.json")],
                summary=[
                    ("run", str(out)),
                    ("gate", s["gate"]),
                    ("steps", f"{s['steps_done']} / {s['steps_total']}"),
                    ("budget (GFLOPs)", f"{s['budget_gflops']:.6g}"),
                    ("expected (GFLOPs)", f"{s['final']['flops_expected_gflops']:.6g}"),
                    ("final spec (GFLOPs)", f"{s['final']['spec_gflops']:.6g}"),
                    ("active candidates", str(s["final"]["active_candidates"])),
                    ("wall (s)", f"{s['wall_s']:.1f}"),
                    *_latency_rows(s),
                    *_checkpoint_rows(s),
                ],
            ),
            fmt,
        )


@app.command("train")
def train(
    spec_path: Path = typer.Argument(
        ...,
        metavar="SPEC",
        help="Spec JSON of the network, or a search's run directory (its final_spec.json).",
    ),
    out: Path = typer.Option(..., "--out", "-o", help="Run directory (model.pt at the end)."),
    config: Path | None = CONFIG_OPTION,
    resolution: str | None = typer.Option(
        None, "--resolution", help="Input HxW (default: the spec's)."
    ),
    steps: int | None = typer.Option(
        None, "--steps", help=f"Training steps (default {DEFAULT_TRAIN_STEPS}: the recipe)."
    ),
    epochs: int | None = typer.Option(None, "--epochs", help="Epochs (instead of steps)."),
    batch_size: int | None = typer.Option(None, "--batch-size", help="Batch per process."),
    seed: int | None = typer.Option(None, "--seed", help="Seed."),
    resume: bool = RESUME_OPTION,
    restart: bool = RESTART_OPTION,
    data: Path | None = DATA_OPTION,
    layout: str | None = LAYOUT_OPTION,
    objects: list[int] | None = OBJECT_OPTION,
    split: str | None = SPLIT_OPTION,
    subset: float | None = SUBSET_OPTION,
    sets: list[str] | None = SET_OPTION,
    progress: bool | None = PROGRESS_OPTION,
    step: int | None = ARCH_STEP_OPTION,
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Train the discrete network of SPEC on the search's data; write model.pt."""
    from archtools.search.config import build_train_config as build
    from archtools.search.train import train_network

    spec = architecture(spec_path, step)
    flags = {"batch_size": batch_size, "seed": seed,
             "data": data_block(data, layout, objects, split, subset)}  # fmt: skip
    over = _overrides(resolution, steps, epochs, sets, progress, **flags)
    base = {"height": spec.input.height, "width": spec.input.width, "keypoints": spec.keypoints}
    cfg = _merged(build, out, config, over, resume, base=base)
    result = train_network(spec, cfg, out, resume=resume, restart=restart)
    _note(result.note)
    if _is_main():
        s = result.summary
        emit(
            Output(
                data=s,
                summary=[
                    ("run", str(out)),
                    ("spec", s["spec"]),
                    ("GFLOPs", f"{s['gflops']:.6g}"),
                    ("steps", f"{s['steps_done']} / {s['steps_total']}"),
                    ("validation loss", f"{result.loss_val:.6g}"),
                    ("model", str(out / "model.pt")),
                    *_checkpoint_rows(s),
                ],
            ),
            fmt,
        )
