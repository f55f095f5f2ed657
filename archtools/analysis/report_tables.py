"""What the analysis commands print: summary lines and tables of traces, specs, diffs, consensus.

The CLI (``archtools trace``, ``discretize``, ``diff``) renders these in any ``--format``; each
function takes a library result (a :class:`~archtools.analysis.trace.Trace` and its metrics, a
spec, the dict of :func:`~archtools.analysis.diff.diff_specs` or
:func:`~archtools.analysis.diff.consensus`) and returns plain rows and ``(label, text)`` lines.

Example:
    >>> from archtools.analysis.synth import synth_trace
    >>> from archtools.analysis.metrics import compute_metrics
    >>> t = synth_trace(steps=20, height=64, width=64)
    >>> cols, rows = trace_layer_table(t, compute_metrics(t, 0.5), 0.5)
    >>> cols, len(rows)
    (['layer', 'flips', 'kept'], 16)
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from archtools.analysis.diff import spec_cost
from archtools.analysis.document import cell
from archtools.flops import GFLOP
from archtools.space.macro import NUM_LAYERS
from archtools.spec import ArchSpec, parse_spec

if TYPE_CHECKING:
    from archtools.analysis.metrics import TraceMetrics as Metrics
    from archtools.analysis.trace import Trace

Rows = list[list[Any]]
Table = tuple[list[str], Rows]
Summary = list[tuple[str, str]]


def trace_data(trace: Trace, metrics: Metrics) -> dict[str, Any]:
    """The JSON of ``archtools trace``: run info, damage, notes and the metrics' summary."""
    return {
        "info": trace.info.as_dict(),
        "damage": [d.as_dict() for d in trace.damage],
        "notes": trace.notes,
        "summary": metrics.summary,
    }


def trace_summary(trace: Trace, metrics: Metrics) -> Summary:
    """The scalar metrics of a trace (floats to 4 significant digits, as the tables' cells),
    then one line per damaged part of its files."""
    lines = [(k, cell(v)) for k, v in metrics.summary.items() if not isinstance(v, list | dict)]
    return lines + [(f"damage {k}", d.message()) for k, d in enumerate(trace.damage, 1)]


def trace_layer_table(trace: Trace, metrics: Metrics, threshold: float) -> Table:
    """Per layer: threshold crossings (flips) over the trace and candidates kept at the end."""
    g = metrics.gates
    flips = g[g["layer"] < NUM_LAYERS].groupby("layer")["flips"].sum()
    rows: Rows = [
        [i, int(n), int((trace.weights[-1, i] >= threshold).sum())] for i, n in enumerate(flips)
    ]
    return ["layer", "flips", "kept"], rows


def spec_layer_table(spec: ArchSpec) -> Table:
    """Per layer of a spec: the selected candidates, their count, MFLOPs and params."""
    cost = spec_cost(spec)
    rows: Rows = [
        [
            i,
            ", ".join(spec.layers[i]),
            len(spec.layers[i]),
            cost.layer_flops(i) / 1e6,
            cost.layer_params(i),
        ]
        for i in range(len(spec.layers))
    ]
    return ["layer", "selected", "n", "MFLOPs", "params"], rows


def diff_table(d: dict[str, Any]) -> Table:
    """Per layer of a diff: added, removed, kept, Jaccard, MFLOPs and params deltas (B - A)."""
    rows: Rows = [
        [
            x["layer"],
            x["stage"],
            " ".join(x["added"]) or "-",
            " ".join(x["removed"]) or "-",
            len(x["kept"]),
            x["jaccard"],
            x["flops_delta"] / 1e6,
            x["params_delta"],
        ]
        for x in d["layers"]
    ]
    cols = ["layer", "stage", "added", "removed", "kept", "jaccard", "MFLOPs delta", "params delta"]
    return cols, rows


def diff_summary(d: dict[str, Any]) -> Summary:
    """The two architectures, the total deltas, the fusion change and the notes of a diff."""
    fusion = d["fusion"]
    return [
        ("A", f"{d['a']['name']} ({d['a']['total_flops'] / GFLOP:.4f} GFLOPs)"),
        ("B", f"{d['b']['name']} ({d['b']['total_flops'] / GFLOP:.4f} GFLOPs)"),
        ("total GFLOPs delta (B - A)", f"{d['total_flops_delta'] / GFLOP:+.4f}"),
        ("total params delta", f"{d['total_params_delta']:+,}"),
        (
            "fusion",
            f"{fusion['a']} -> {fusion['b']}"
            if fusion["changed"]
            else f"{fusion['a']} (unchanged)",
        ),
        *[("note", n) for n in d["notes"]],
    ]


def consensus_table(c: dict[str, Any]) -> Table:
    """Per layer of a consensus: each candidate's selection frequency, and the majority's."""
    maj = parse_spec(c["majority"])
    rows: Rows = [
        [
            i,
            " ".join(f"{k}:{v:.0%}" for k, v in sorted(f.items(), key=lambda kv: -kv[1])),
            " ".join(maj.layers[i]),
        ]
        for i, f in enumerate(c["frequency"])
    ]
    return ["layer", "selection frequency", "majority"], rows


def consensus_summary(c: dict[str, Any]) -> Summary:
    """The number of specs, the majority architecture and its GFLOPs, the fusion frequencies."""
    maj = parse_spec(c["majority"])
    return [
        ("specs", str(c["n"])),
        ("majority", c["majority_compact_id"]),
        ("majority GFLOPs", f"{spec_cost(maj).total_flops / GFLOP:.4f}"),
        ("fusion frequency", ", ".join(f"{k} {v:.0%}" for k, v in c["fusion_frequency"].items())),
        *[("note", n) for n in c["notes"]],
    ]
