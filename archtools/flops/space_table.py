"""The ``archtools space`` report: size of the space, per-layer shapes and FLOPs ranges, fusions.

Torch-free. The CLI wraps the :class:`SpaceTable` in its output type and prints it.

Example:
    >>> t = space_table(64, 64)
    >>> t.columns[:2], len(t.rows), [r[0] for r in t.fusion_rows][:2]
    (['layer', 'stage'], 16, ['simple', 'dilated'])
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from archtools.flops.conventions import DEFAULT_CONVENTION, GFLOP
from archtools.flops.tables import DEFAULT_KEYPOINTS, space_costs
from archtools.space.candidates import FUSION_NAMES
from archtools.space.macro import LAYERS
from archtools.space.searchspace import SearchSpace

Rows = list[list[Any]]


@dataclass
class SpaceTable:
    """The report as data: the JSON payload, the layer and fusion tables, the summary lines."""

    data: dict[str, Any]
    columns: list[str]
    rows: Rows
    fusion_columns: list[str]
    fusion_rows: Rows
    summary: list[tuple[str, str]]


def _g(x: float) -> float:
    return x / GFLOP


def space_table(
    height: int,
    width: int,
    keypoints: int = DEFAULT_KEYPOINTS,
    convention: str = DEFAULT_CONVENTION,
) -> SpaceTable:
    """The size of the space and its per-layer shapes and FLOPs ranges at one resolution."""
    sp = SearchSpace.full()
    sc = space_costs(height, width, keypoints, convention)
    rows: Rows = []
    layers: list[dict[str, Any]] = []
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
                _g(lo),
                _g(single_max),
                _g(hi),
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
            f"{_g(lo):.4f} .. {_g(hi):.4f} (supernet {_g(sc.supernet_flops):.4f})",
        ),
        ("stem + head GFLOPs", f"{_g(sc.fixed_flops):.4f}"),
    ]
    columns = [
        "layer",
        "stage",
        "in CxHxW",
        "out CxHxW",
        "s",
        "cand GFLOPs min",
        "cand GFLOPs max",
        "all 19 GFLOPs",
    ]
    fusion_rows: Rows = [
        [n, _g(int(f))] for n, f in zip(FUSION_NAMES, sc.fusion_flops, strict=True)
    ]
    return SpaceTable(data, columns, rows, ["fusion", "GFLOPs"], fusion_rows, summary)
