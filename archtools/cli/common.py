"""Shared option types and small helpers of the CLI commands.

Example:
    >>> resolve_resolution("200x328", "linemod")
    (200, 328, 9)
"""

from __future__ import annotations

import typer

from archtools.cli.output import Format
from archtools.flops.conventions import GFLOP
from archtools.space.macro import DEFAULT_PRESET, get_preset, parse_resolution

FORMAT_OPTION = typer.Option(
    Format.table, "--format", "-f", help="Output format: table, json or md."
)
CONVENTION_HELP = (
    "FLOPs convention (dialect): fvcore (default), torch (alias fma2), torch-train, "
    "torch-train-corrected, thop, ptflops-pytorch, ptflops-pytorch-nofunc, ptflops-aten, "
    "deepspeed, calflops, torchinfo, macs. `archtools conventions` lists their rules."
)
CONVENTION_OPTION = typer.Option("fvcore", "--convention", "-c", help=CONVENTION_HELP)
"""``--convention/-c`` of every command that counts FLOPs."""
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
