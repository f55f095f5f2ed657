"""The ``archtools flops`` cost table of one architecture, as data, rows and summary lines.

Torch-free and pandas-free. The CLI wraps the result in its output type and prints it; the
same :class:`CostTable` serves the JSON payload (``data``) and the text and Markdown tables.

Example:
    >>> from archtools.space import SearchSpace
    >>> arch = SearchSpace.full().unrank(0)
    >>> t = cost_table(arch, 64, 64, keypoints=9, name="a", source="a.json")
    >>> t.columns[4], [r[0] for r in t.rows][:2], t.rows[-1][0]
    ('FLOPs (fvcore)', ['stem', 0], 'head')
    >>> t.data["total_flops"] == sum(r[4] for r in t.rows)
    True
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from archtools.flops.conventions import DEFAULT_CONVENTION, GFLOP, Convention
from archtools.flops.tables import ArchCost, arch_cost, as_arch
from archtools.space.macro import FUSION_CHANNELS, STEM_CHANNELS


@dataclass
class CostTable:
    """A report as data: the JSON payload, one table and its summary lines.

    Attributes:
        data: the JSON-ready payload.
        columns: table header.
        rows: table rows.
        summary: (label, text) lines printed above the table.
        cost: the :class:`ArchCost` it was built from (None for reports of several).
    """

    data: dict[str, Any]
    columns: list[str]
    rows: list[list[Any]]
    summary: list[tuple[str, str]] = field(default_factory=list)
    cost: ArchCost | None = None


def _shape(*dims: int) -> str:
    return "x".join(map(str, dims))


def _share(x: int, total: int) -> str:
    return f"{100 * x / total:.1f}%"


def cost_table(
    arch: Any,
    height: int | None = None,
    width: int | None = None,
    keypoints: int | None = None,
    convention: str | Convention = DEFAULT_CONVENTION,
    *,
    name: str = "",
    source: str = "",
    training: bool = False,
) -> CostTable:
    """Per-layer FLOPs, params and share of one architecture (the ``archtools flops`` output).

    Args:
        arch: the architecture, or a spec (:class:`archtools.spec.ArchSpec`).
        height, width: input resolution (a spec's own when left out).
        keypoints: heatmaps K (a spec's own, else 9, when left out).
        convention: FLOPs convention.
        name: the spec's name (for the summary and the payload).
        source: where the spec came from (a path), for the summary.
        training: count training mode.

    Returns:
        The cost table.
    """
    arch, height, width, keypoints = as_arch(arch, height, width, keypoints)
    cost = arch_cost(arch, height, width, keypoints, convention, training)
    total = cost.total_flops
    sc = cost.costs
    shapes = sc.shapes
    by_layer = cost.by_layer()
    layers, rows = [], []
    rows.append(
        [
            "stem",
            "",
            _shape(STEM_CHANNELS, *shapes.stem_out),
            "conv3x3 s2",
            sc.stem_flops,
            sc.stem_params,
            _share(sc.stem_flops, total),
        ]
    )
    for ls in shapes.layers:
        i = ls.layer.index
        cands = by_layer[i]
        fl, pa = sum(cands.values()), cost.layer_params(i)
        layers.append(
            {
                "layer": i,
                "stage": ls.layer.stage,
                "out_shape": list(ls.out_shape),
                "candidates": cands,
                "flops": fl,
                "params": pa,
                "share": fl / total,
            }
        )
        row = [i, ls.layer.stage, _shape(*ls.out_shape), ", ".join(cands), fl, pa]
        rows.append([*row, _share(fl, total)])
    hw = shapes.fusion_hw
    rows += [
        [
            "fusion",
            "",
            _shape(FUSION_CHANNELS, *hw),
            arch.fusion_name,
            cost.fusion_flops,
            cost.fusion_params,
            _share(cost.fusion_flops, total),
        ],
        [
            "head",
            "",
            _shape(keypoints, *hw),
            "dw3x3 + 1x1",
            sc.head_flops,
            sc.head_params,
            _share(sc.head_flops, total),
        ],
    ]
    data = {
        "name": name,
        "id": arch.compact_id(),
        "convention": cost.convention,
        "input": {"height": height, "width": width},
        "keypoints": keypoints,
        "total_flops": total,
        "total_gflops": total / GFLOP,
        "total_params": cost.total_params,
        "stem": {"flops": sc.stem_flops, "params": sc.stem_params},
        "head": {"flops": sc.head_flops, "params": sc.head_params},
        "fusion": {
            "name": arch.fusion_name,
            "flops": cost.fusion_flops,
            "params": cost.fusion_params,
        },
        "layers": layers,
        "by_op": cost.by_op(),
        "uncounted_ops": cost.uncounted_ops(),
    }
    if training:
        data["training"] = True
    summary = [
        ("spec", f"{name} ({source})"),
        ("id", arch.compact_id()),
        ("input", f"{height}x{width} (HxW), K={keypoints}"),
        ("convention", cost.convention + (" (training mode)" if training else "")),
        (
            "total",
            f"{total:,} FLOPs = {total / GFLOP:.4f} GFLOPs, {cost.total_params:,} params",
        ),
    ]
    columns = [
        "layer",
        "stage",
        "out CxHxW",
        "candidates",
        f"FLOPs ({cost.convention})",
        "params",
        "share",
    ]
    return CostTable(data, columns, rows, summary, cost)
