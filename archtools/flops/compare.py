"""Every dialect's count of one architecture, side by side, with the spread explained per op kind.

``archtools flops SPEC --compare`` prints this. Each dialect's total is the sum over op kinds of
its rule applied to the architecture's op list; the difference from the reference (fvcore) is
shown per op kind with both rules in words, so every ratio is accounted for. Torch-free.

Example:
    >>> from archtools.space import SearchSpace
    >>> c = compare_dialects(SearchSpace.full().unrank(0), 64, 64)
    >>> [d["name"] for d in c.data["dialects"]][:3]
    ['fvcore', 'torch', 'torch-train']
    >>> all(sum(d["by_op"].values()) == d["total_flops"] for d in c.data["dialects"])
    True
    >>> all(sum(x["delta"] for x in d["differences"]) == d["total_flops"] - c.data["dialects"][0][
    ...     "total_flops"] for d in c.data["dialects"])
    True
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from archtools.flops.conventions import CONVENTIONS, DEFAULT_CONVENTION, GFLOP, get_convention
from archtools.flops.ops import Op, OpKind
from archtools.flops.tables import DEFAULT_KEYPOINTS, arch_cost
from archtools.space.arch import Arch

KIND_ORDER: tuple[OpKind, ...] = (
    OpKind.conv,
    OpKind.batchnorm,
    OpKind.activation,
    OpKind.adaptive_avg_pool,
    OpKind.upsample_bilinear,
    OpKind.elementwise,
    OpKind.reduction,
    OpKind.linear,
)
"""Op kinds in the order reports list them."""


@dataclass
class Comparison:
    """Dialects side by side on one architecture.

    Attributes:
        data: the JSON-ready payload.
        tables: (title, columns, rows) of each table.
        summary: (label, text) lines.
    """

    data: dict[str, Any]
    tables: list[tuple[str, list[str], list[list[Any]]]] = field(default_factory=list)
    summary: list[tuple[str, str]] = field(default_factory=list)


def _by_kind(ops: Sequence[Op], name: str, training: bool) -> dict[str, int]:
    conv = get_convention(name)
    out = {k.value: 0 for k in KIND_ORDER}
    for o in ops:
        out[o.kind.value] += conv.flops(o, training)
    return out


def op_quantities(ops: Sequence[Op]) -> dict[str, int]:
    """The raw quantities the rules are stated in, summed over ``ops`` (M, B, E, S, Pin, Uout)."""
    q = {"M": 0, "B": 0, "M_grouped": 0, "E": 0, "S_silu": 0, "S_sigmoid": 0, "Pin": 0, "Uout": 0}
    for o in ops:
        if o.kind is OpKind.conv:
            q["M"] += o.macs
            q["B"] += o.bias_outputs
            q["M_grouped"] += o.macs if o.groups > 1 else 0
        elif o.kind is OpKind.batchnorm:
            q["E"] += o.elems
        elif o.kind is OpKind.activation:
            q[f"S_{o.act}"] += o.elems
        elif o.kind is OpKind.adaptive_avg_pool:
            q["Pin"] += o.elems
        elif o.kind is OpKind.upsample_bilinear:
            q["Uout"] += o.elems
    return q


def compare_dialects(
    arch: Arch,
    height: int,
    width: int,
    keypoints: int = DEFAULT_KEYPOINTS,
    training: bool = False,
    names: Sequence[str] | None = None,
    reference: str = DEFAULT_CONVENTION,
) -> Comparison:
    """Every dialect's total, its ratio to the reference, per-op-kind counts and differences.

    Args:
        arch: the architecture.
        height, width: input resolution.
        keypoints: heatmaps K.
        training: count training mode (dialects whose tool honours it).
        names: dialects to compare (default: all).
        reference: the dialect ratios and differences are taken against.

    Returns:
        The comparison.
    """
    ref = get_convention(reference)
    ops = arch_cost(arch, height, width, keypoints, ref, training).ops
    ref_kinds = _by_kind(ops, ref.name, training)
    ref_total = sum(ref_kinds.values())
    dialects = []
    totals_rows: list[list[Any]] = []
    diff_rows: list[list[Any]] = []
    for name in names or list(CONVENTIONS):
        conv = get_convention(name)
        kinds = _by_kind(ops, conv.name, training)
        total = sum(kinds.values())
        diffs = []
        for k in KIND_ORDER:
            delta = kinds[k.value] - ref_kinds[k.value]
            if delta:
                diffs.append(
                    {
                        "kind": k.value,
                        "delta": delta,
                        "share_of_reference": delta / ref_total,
                        "rule": conv.rule_of(k),
                        "reference_rule": ref.rule_of(k),
                    }
                )
                diff_rows.append(
                    [
                        conv.name,
                        k.value,
                        conv.rule_of(k),
                        ref.rule_of(k),
                        f"{delta / 1e6:+,.2f}",
                        f"{100 * delta / ref_total:+.2f}%",
                    ]
                )
        dialects.append(
            {
                "name": conv.name,
                "tool": conv.tool,
                "version": conv.version,
                "mode": conv.mode,
                "total_flops": total,
                "total_gflops": total / GFLOP,
                "ratio": total / ref_total,
                "by_op": kinds,
                "differences": diffs,
                "bugs": [{"text": b.text, "refs": list(b.refs)} for b in conv.bugs],
            }
        )
        totals_rows.append(
            [
                conv.name,
                f"{total:,}",
                f"{total / ref_total:.4f}",
                *(f"{kinds[k.value] / 1e6:.2f}" for k in KIND_ORDER[:5]),
            ]
        )
    quantities = op_quantities(ops)
    data = {
        "id": arch.compact_id(),
        "input": {"height": height, "width": width},
        "keypoints": keypoints,
        "training": training,
        "reference": ref.name,
        "quantities": quantities,
        "dialects": dialects,
    }
    kind_cols = ["conv", "batchnorm", "activation", "pool", "upsample"]
    tables = [
        (
            f"Totals and per-op-kind counts (MFLOPs); ratio to {ref.name}",
            ["dialect", "total FLOPs", f"x {ref.name}", *kind_cols],
            totals_rows,
        ),
        (
            f"Every difference from {ref.name}, per op kind (MFLOPs, share of {ref.name}'s total)",
            ["dialect", "op kind", "its rule", f"{ref.name} rule", "difference", "share"],
            diff_rows,
        ),
    ]
    summary = [
        ("id", arch.compact_id()),
        ("input", f"{height}x{width} (HxW), K={keypoints}, batch 1"),
        ("mode", "training" if training else "eval"),
        ("reference", f"{ref.name}: {ref_total:,} FLOPs"),
        (
            "quantities",
            ", ".join(f"{k}={v:,}" for k, v in quantities.items()),
        ),
    ]
    return Comparison(data, tables, summary)


def conventions_table() -> tuple[list[str], list[list[Any]], list[dict[str, Any]]]:
    """Every convention with its tool, mode, rules and known bugs (``archtools conventions``).

    Returns:
        (columns, rows, data): a table and its JSON payload.

    Example:
        >>> cols, rows, data = conventions_table()
        >>> cols[0], rows[0][0], data[-1]["name"]
        ('name', 'fvcore', 'fma2')
    """
    from archtools.flops.conventions import ALIASES

    rows: list[list[Any]] = []
    data: list[dict[str, Any]] = []
    for conv in CONVENTIONS.values():
        rules = {k.value: conv.rule_of(k) for k in KIND_ORDER if conv.counts(k)}
        bugs = [b.text + (f" ({', '.join(b.refs)})" if b.refs else "") for b in conv.bugs]
        rows.append(
            [
                conv.name,
                f"{conv.tool} [{conv.version}]",
                conv.mode,
                "; ".join(f"{k}: {v}" for k, v in rules.items()),
                " | ".join(bugs) or "-",
            ]
        )
        data.append(
            {
                "name": conv.name,
                "description": conv.description,
                "tool": conv.tool,
                "version": conv.version,
                "mode": conv.mode,
                "rules": rules,
                "bugs": [{"text": b.text, "refs": list(b.refs)} for b in conv.bugs],
            }
        )
    for alias, target in ALIASES.items():
        rows.append([alias, f"alias of {target}", "", "", "-"])
        data.append({"name": alias, "alias_of": target})
    return ["name", "tool [version]", "mode", "rules (others count 0)", "known bugs"], rows, data
