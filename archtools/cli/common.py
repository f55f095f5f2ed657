"""Shared option types and small helpers of the CLI commands.

Example:
    >>> resolve_resolution("200x328", "linemod")
    (200, 328, 9)
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from archtools.cli.output import Format, say
from archtools.flops.conventions import GFLOP
from archtools.space.macro import DEFAULT_PRESET, get_preset, parse_resolution

if TYPE_CHECKING:
    from archtools.spec import ArchSpec

FORMAT_OPTION = typer.Option(
    Format.table, "--format", "-f", help="Output format: table, json or md."
)
CONVENTION_HELP = (
    "FLOPs convention (dialect): fvcore (default), torch (alias fma2), torch-train, "
    "torch-train-corrected, thop, ptflops-pytorch, ptflops-pytorch-nofunc, ptflops-aten, "
    "deepspeed, calflops, torchinfo, macs. `archtools conventions` lists their rules."
)
CONVENTION_OPTION = typer.Option("fvcore", "--convention", help=CONVENTION_HELP)
"""``--convention`` of every command that counts FLOPs (no short form: ``-c`` is ``--config``)."""
ARCH_STEP_OPTION = typer.Option(
    None,
    "--step",
    help="For a run directory: its trace at this logged step (thresholded, not fitted to the "
    "budget) instead of its final_spec.json.",
)
ARCH_THRESHOLD_OPTION = typer.Option(
    None,
    "--threshold",
    help="For a run directory: its trace's step (the last, or --step) with this keep threshold "
    "instead of its final_spec.json (default 0.5 with --step).",
)
PRESET_HELP = (
    "Preset resolution and keypoints: linemod (512x512, K=9) or speedplus (768x512 WxH, K=11)."
)
RESOLUTION_HELP = "Input resolution HxW (e.g. 256x256 or 200x328); overrides the preset's."


def resolve_resolution(resolution: str | None, preset: str | None) -> tuple[int, int, int]:
    """(height, width, keypoints) from an optional ``--resolution`` and ``--preset``."""
    p = get_preset(preset or DEFAULT_PRESET)
    h, w = parse_resolution(resolution) if resolution else (p.height, p.width)
    return h, w, p.keypoints


def gflops(x: float) -> float:
    """FLOPs -> GFLOPs."""
    return x / GFLOP



def architecture(
    path: Path,
    step: int | None = None,
    threshold: float | None = None,
    resolution: tuple[int, int] | None = None,
) -> ArchSpec:
    """The spec of a spec file or the architecture of a run directory, saying which for a run.

    The one rule (:func:`archtools.analysis.sources.run_architecture`): a run's
    ``final_spec.json``; with ``--step``/``--threshold`` a trace step, unfitted.
    """
    from archtools.analysis.sources import run_architecture

    spec, what = run_architecture(path, step, threshold, resolution=resolution)
    if Path(path).is_dir():
        say(f"note: the architecture of {what}")
    return spec
