"""``archtools space``: the size of the space and a per-layer table of shapes and FLOPs ranges.

Its sub-commands ``count`` and ``histogram`` are those of :mod:`archtools.cli.commands_budget`.
"""

from __future__ import annotations

import typer

from archtools.cli import commands_budget
from archtools.cli.common import (
    FORMAT_OPTION,
    PRESET_HELP,
    RESOLUTION_HELP,
    gflops,
    resolve_resolution,
)
from archtools.cli.output import Format, Output, Table, emit

app = typer.Typer()
"""The commands of this module (the ``space`` group), added to the main app by ``cli.main``."""

space_app = typer.Typer(
    help="The fpgnas-v1 search space: exact size and per-layer shapes and FLOPs ranges.",
    invoke_without_command=True,
    no_args_is_help=False,
)


def space_summary(height: int, width: int, keypoints: int, convention: str = "fvcore") -> Output:
    """The ``archtools space`` output at one resolution."""
    from archtools.flops import space_costs
    from archtools.space import FUSION_NAMES, LAYERS, SearchSpace

    sp = SearchSpace.full()
    sc = space_costs(height, width, keypoints, convention)
    rows, layers = [], []
    for ls in sc.shapes.layers:
        lo, hi = sc.layer_range(ls.layer.index)
        row = sc.candidate_flops[ls.layer.index]
        single_max = int(row.max())
        layers.append(
            {
                "layer": ls.layer.index,
                "stage": ls.layer.stage,
                "in_shape": list(ls.in_shape),
                "out_shape": list(ls.out_shape),
                "stride": ls.layer.stride,
                "choices": sp.layer_size(ls.layer.index),
                "candidate_flops_min": lo,
                "candidate_flops_max": single_max,
                "layer_flops_max": hi,
            }
        )
        rows.append(
            [
                ls.layer.index,
                ls.layer.stage,
                "x".join(map(str, ls.in_shape)),
                "x".join(map(str, ls.out_shape)),
                ls.layer.stride,
                gflops(lo),
                gflops(single_max),
                gflops(hi),
            ]
        )
    lo, hi = sc.min_max_flops()
    data = {
        "space": "fpgnas-v1",
        "size": str(sp.size()),
        "log10_size": sp.log10_size(),
        "input": {"height": height, "width": width},
        "keypoints": keypoints,
        "convention": sc.convention,
        "stem_flops": sc.stem_flops,
        "head_flops": sc.head_flops,
        "fusion_flops": {n: int(f) for n, f in zip(FUSION_NAMES, sc.fusion_flops, strict=True)},
        "min_flops": lo,
        "max_flops": hi,
        "supernet_flops": sc.supernet_flops,
        "layers": layers,
    }
    assert len(layers) == len(LAYERS)
    summary = [
        ("space", "fpgnas-v1"),
        ("size", f"{sp.size()}"),
        ("log10 size", f"{sp.log10_size():.4f}"),
        ("input", f"{height}x{width} (HxW), K={keypoints}"),
        ("convention", sc.convention),
        (
            "GFLOPs range",
            f"{gflops(lo):.4f} .. {gflops(hi):.4f} (supernet {gflops(sc.supernet_flops):.4f})",
        ),
        ("stem + head GFLOPs", f"{gflops(sc.fixed_flops):.4f}"),
    ]
    table = Table(
        [
            "layer",
            "stage",
            "in CxHxW",
            "out CxHxW",
            "s",
            "cand GFLOPs min",
            "cand GFLOPs max",
            "all 19 GFLOPs",
        ],
        rows,
    )
    fus = Table(
        ["fusion", "GFLOPs"],
        [[n, gflops(int(f))] for n, f in zip(FUSION_NAMES, sc.fusion_flops, strict=True)],
    )
    return Output(data=data, tables=[table, fus], summary=summary)


@space_app.callback()
def space(
    ctx: typer.Context,
    preset: str = typer.Option("linemod", "--preset", help=PRESET_HELP),
    resolution: str | None = typer.Option(None, "--resolution", "-r", help=RESOLUTION_HELP),
    convention: str = typer.Option(
        "fvcore", "--convention", "-c", help="FLOPs convention (`archtools conventions`)."
    ),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Print the exact size of the space and a per-layer table (shapes, candidate FLOPs min/max)."""
    if ctx.invoked_subcommand is not None:
        return
    h, w, k = resolve_resolution(resolution, preset)
    emit(space_summary(h, w, k, convention), fmt)


space_app.add_typer(commands_budget.app)
app.add_typer(space_app, name="space")
