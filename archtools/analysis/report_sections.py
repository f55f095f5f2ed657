"""The sections of a report (:mod:`archtools.analysis.report`), each appending blocks to a
:class:`~archtools.analysis.document.Document`.

Example:
    >>> from archtools.analysis.document import Document
    >>> doc = Document("t")
    >>> reference_section(doc, [], None)
    >>> doc.blocks[0].text
    "The paper's reference numbers"
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from archtools.analysis.archplot import plot_arch
from archtools.analysis.diff import consensus, diff_specs, selection_frequency, spec_cost
from archtools.analysis.document import Document, Heading, Image, KeyValues, Note, Para, Pre, Table
from archtools.analysis.metrics import TraceMetrics, compute_metrics
from archtools.analysis.plots import (
    figure_bytes,
    plot_flops,
    plot_frequency,
    plot_gates,
    plot_heatmap,
    plot_polarization,
    plot_sensitivity,
)
from archtools.analysis.reference import PAPER_LABEL, PAPER_RESULTS, PAPER_SEARCH_COST
from archtools.analysis.sources import Source
from archtools.errors import ArchtoolsError
from archtools.flops import GFLOP
from archtools.spec import dumps_spec, load_spec, parse_spec


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-.")[:60] or "x"


def _img(doc: Document, k: int, label: str, what: str, fig: Any, caption: str) -> None:
    doc.add(Image(f"{k:02d}-{_slug(label)}-{what}.png", figure_bytes(fig, "png"), caption))


def _gf(flops: float) -> float:
    return flops / GFLOP


def _arch_section(doc: Document, k: int, src: Source) -> None:
    spec = src.spec
    cost = spec_cost(spec, src.convention)
    sc = cost.costs
    doc.add(
        Heading("Final architecture", 3),
        KeyValues(
            [
                ("name", spec.name),
                ("compact id", spec.compact_id()),
                ("fusion", spec.fusion),
                ("input", f"{spec.input.height}x{spec.input.width} (HxW), K={spec.keypoints}"),
                (f"total GFLOPs ({cost.convention})", _gf(cost.total_flops)),
                ("total params", cost.total_params),
                ("selected candidates", sum(len(x) for x in spec.layers)),
            ]
        ),
    )
    rows: list[list[Any]] = [["stem", "", "", "", 1, _gf(sc.stem_flops) * 1e3, sc.stem_params]]
    for ls in sc.shapes.layers:
        i = ls.layer.index
        names = spec.layers[i]
        rows.append(
            [
                i,
                ls.layer.stage,
                "x".join(map(str, ls.in_shape)) + " -> " + "x".join(map(str, ls.out_shape)),
                ", ".join(names),
                len(names),
                _gf(cost.layer_flops(i)) * 1e3,
                cost.layer_params(i),
            ]
        )
    rows.append(
        [f"fusion ({spec.fusion})", "", "", "", 1, _gf(cost.fusion_flops) * 1e3, cost.fusion_params]
    )
    rows.append(["head", "", "", "", 1, _gf(sc.head_flops) * 1e3, sc.head_params])
    rows.append(["total", "", "", "", "", _gf(cost.total_flops) * 1e3, cost.total_params])
    doc.add(
        Table(
            ["layer", "stage", "shape", "selected", "n", f"MFLOPs ({cost.convention})", "params"],
            rows,
            "Per-layer FLOPs of the final architecture",
        )
    )
    _img(
        doc,
        k,
        spec.name,
        "arch",
        plot_arch(spec, src.convention),
        "The architecture: selected blocks stacked per layer, coloured by FLOPs; fusion and head.",
    )


def _run_section(doc: Document, k: int, src: Source, m: TraceMetrics) -> None:
    t = src.trace
    assert t is not None
    s = m.summary
    doc.add(
        Heading("Search trace", 3),
        KeyValues(
            [
                (
                    "steps logged",
                    f"{s['steps']} ({s['first_step']}..{s['last_step']}), {s['rows']:,} rows",
                ),
                ("gate", f"{t.gate} ({t.info.gate_source})"),
                (
                    "final polarisation",
                    f"{s['final_polarization']:.1%} of gates within {m.delta:g} of 0 or 1",
                ),
                (
                    "threshold flips",
                    f"{s['flips_total']} in all; {s['gates_flipping_more_than_once']} gates "
                    "flipped more than once",
                ),
                ("last decision step", s["last_decision_step"]),
                ("final expected GFLOPs (supernet)", s["final_expected_gflops"]),
                ("final discrete GFLOPs", s["final_discrete_gflops"]),
                ("supernet-to-child gap (GFLOPs)", s["final_gap_gflops"]),
                (
                    "budget (GFLOPs)",
                    "unknown"
                    if t.info.budget_gflops is None
                    else f"{t.info.budget_gflops:g} ({t.info.budget_source})",
                ),
                (
                    "hinge active",
                    f"{s['hinge_active_share']:.1%} of steps, {s['hinge_intervals']} spans",
                ),
                (
                    "final fusion probabilities",
                    ", ".join(f"{n} {p:.3f}" for n, p in s["fusion_final"].items()),
                ),
                *_data_rows(t.info.summary),
            ]
        ),
    )
    _img(
        doc,
        k,
        src.label,
        "gates",
        plot_gates(t, m.threshold),
        "Gate trajectories per layer and the fusion; dashed: threshold; dots: decision steps.",
    )
    _img(
        doc,
        k,
        src.label,
        "flops",
        plot_flops(t, m),
        "Expected FLOPs (paper eq. 4), the FLOPs of the architecture discretised at each step, "
        "the budget; shaded: steps where the FLOPs hinge is active; grey: eps.",
    )
    _img(
        doc,
        k,
        src.label,
        "polarization",
        plot_polarization(t, threshold=m.threshold),
        "Share of polarised gates over steps, and survivors per layer.",
    )
    _img(
        doc,
        k,
        src.label,
        "heatmap",
        plot_heatmap(t, None, m.threshold),
        "Layer x candidate weights at the last step; outlined: selected.",
    )
    sens = m.sensitivity
    doc.add(
        Heading("Threshold sensitivity", 3),
        Table(
            ["threshold", "GFLOPs", "params", "candidates", "empty layers", "compact id"],
            [
                [
                    r["threshold"],
                    r["gflops"],
                    int(r["params"]),
                    int(r["candidates"]),
                    int(r["empty_layers"]),
                    r["compact_id"],
                ]
                for r in sens.to_dict("records")
            ],
            f"The discrete architecture at step {s['last_step']} as the threshold sweeps "
            "(an empty layer keeps its largest candidate)",
        ),
    )
    _img(doc, k, src.label, "sensitivity", plot_sensitivity(t, m), "GFLOPs against the threshold.")
    if t.info.final_spec_path is not None:
        final = load_spec(t.info.final_spec_path)
        same = final.compact_id() == src.spec.compact_id()
        doc.add(
            Note(
                f"the trainer's {t.info.final_spec_path.name} ({final.name}) "
                + (
                    "is the same architecture."
                    if same
                    else f"differs from this discretisation: {final.compact_id()}"
                ),
                "info" if same else "warning",
            )
        )


def _data_rows(summary: dict[str, Any]) -> list[tuple[str, Any]]:
    """The run's data check (``run.json``'s ``data``): items skipped under ``on_error: skip``."""
    data = summary.get("data")
    if not isinstance(data, dict):
        return []
    skipped = [s for r in data.get("ranks", []) for k in ("train", "val")
               for s in r.get(k, {}).get("skipped", [])]  # fmt: skip
    rows: list[tuple[str, Any]] = [("data items skipped", data.get("skipped", len(skipped)))]
    rows += [(f"skipped: {s.get('source', '?')}", s.get("error", "")) for s in skipped[:20]]
    return rows


def source_section(doc: Document, k: int, src: Source, threshold: float) -> TraceMetrics | None:
    doc.add(
        Heading(f"Input {k}: {src.label}"), KeyValues([("path", str(src.path)), ("kind", src.kind)])
    )
    m = None
    if src.trace is not None:
        t = src.trace
        for d in t.damage:
            doc.add(Note(f"damaged trace: {d.message()}", "warning"))
        m = compute_metrics(t, threshold)
        i = t.info
        doc.add(
            KeyValues(
                [
                    ("resolution", f"{i.height}x{i.width} ({i.resolution_source})"),
                    ("keypoints", f"{i.keypoints} ({i.keypoints_source})"),
                    ("config", str(i.config_path) if i.config_path else "none"),
                ]
            )
        )
        for n in t.notes:
            doc.add(
                Note(n, "warning" if "default" in n or "differ" in n or "unknown" in n else "info")
            )
    _arch_section(doc, k, src)
    if m is not None:
        _run_section(doc, k, src, m)
    doc.add(Heading("Spec JSON", 3), Pre(dumps_spec(src.spec)))
    return m


def diff_section(doc: Document, a: Source, b: Source) -> None:
    d = diff_specs(a.spec, b.spec)
    doc.add(
        Heading(f"Diff: {a.label} -> {b.label}"),
        KeyValues(
            [
                ("A", f"{d['a']['name']} ({_gf(d['a']['total_flops']):.4g} GFLOPs)"),
                ("B", f"{d['b']['name']} ({_gf(d['b']['total_flops']):.4g} GFLOPs)"),
                ("total GFLOPs delta (B - A)", _gf(d["total_flops_delta"])),
                ("total params delta", d["total_params_delta"]),
                (
                    "fusion",
                    f"{d['fusion']['a']} -> {d['fusion']['b']}"
                    if d["fusion"]["changed"]
                    else f"{d['fusion']['a']} (unchanged)",
                ),
                ("identical", d["identical"]),
            ]
        ),
    )
    for n in d["notes"]:
        doc.add(Note(n, "warning"))
    doc.add(
        Table(
            [
                "layer",
                "stage",
                "added",
                "removed",
                "kept",
                "Jaccard",
                "MFLOPs delta",
                "params delta",
            ],
            [
                [
                    x["layer"],
                    x["stage"],
                    ", ".join(x["added"]),
                    ", ".join(x["removed"]),
                    len(x["kept"]),
                    x["jaccard"],
                    x["flops_delta"] / 1e6,
                    x["params_delta"],
                ]
                for x in d["layers"]
            ],
            "Per layer, B against A",
        )
    )


def frequency_section(doc: Document, sources: Sequence[Source]) -> None:
    specs = [s.spec for s in sources]
    freq = selection_frequency(specs)
    c = consensus(specs)
    maj = load_majority(c)
    doc.add(Heading(f"Selection frequency over {len(specs)} inputs"))
    doc.add(
        Para(
            "How often each candidate of each layer survives across the inputs (e.g. seeds), "
            "and the majority architecture (selected by more than half; an empty layer keeps "
            "its most frequent; most frequent fusion)."
        )
    )
    doc.add(
        Image("frequency.png", figure_bytes(plot_frequency(freq), "png"), "Selection frequency")
    )
    doc.add(
        Table(
            ["layer", *freq.columns],
            [[i, *(f"{v:.0%}" for v in freq.loc[i])] for i in freq.index],
            "Selection frequency per layer and candidate",
        )
    )
    doc.add(
        KeyValues(
            [
                ("majority compact id", c["majority_compact_id"]),
                ("majority GFLOPs", _gf(spec_cost(maj).total_flops)),
                (
                    "fusion frequency",
                    ", ".join(f"{k} {v:.0%}" for k, v in c["fusion_frequency"].items()),
                ),
            ]
        )
    )


def load_majority(c: dict[str, Any]) -> Any:
    """The majority spec of a :func:`~archtools.analysis.diff.consensus` result."""
    return parse_spec(c["majority"])


def _scalar(v: Any) -> bool:
    return isinstance(v, str | int | float | bool) or v is None


EVAL_MAX_ROWS = 100
"""Rows shown of a list in the eval JSON (per-sample records can be many)."""
ADD_KEYS = ("mean_object_accuracy", "add_s_accuracy")
"""Eval keys read as the ADD(-S) figure beside the paper's, in this order; else any 'add' key."""


def _rows_of(v: Any) -> list[tuple[Any, dict[str, Any]]] | None:
    """(name, record) rows of a dict of objects or a list of objects, else None."""
    if isinstance(v, dict) and v and all(isinstance(x, dict) for x in v.values()):
        return list(v.items())
    if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
        return list(enumerate(v))
    return None


def eval_section(doc: Document, path: Path, data: Any) -> None:
    """Pose results from any JSON object: top-level scalars, flat objects as key-value lists,
    objects of objects (e.g. ``per_object``) and lists of objects as tables."""
    doc.add(Heading("Pose evaluation"), KeyValues([("file", str(path))]))
    if not isinstance(data, dict):
        raise ArchtoolsError("eval results must be a JSON object", where=str(path))
    doc.add(KeyValues([(k, v) for k, v in data.items() if _scalar(v)]))
    for key, v in data.items():
        if isinstance(v, dict) and v and all(_scalar(x) for x in v.values()):
            doc.add(Heading(str(key), 3), KeyValues(list(v.items())))
            continue
        rows = _rows_of(v)
        if rows is None:
            continue
        cols: list[str] = []
        for _, r in rows:
            cols += [c for c, x in r.items() if _scalar(x) and c not in cols]
        shown = rows[:EVAL_MAX_ROWS]
        cap = str(key) if len(rows) == len(shown) else f"{key} (first {len(shown)} of {len(rows)})"
        doc.add(
            Table([str(key), *cols], [[n, *(r.get(c, "") for c in cols)] for n, r in shown], cap)
        )


def _add_s(data: Any) -> str:
    """The eval's ADD(-S) figure and its key (``mean_object_accuracy`` first), or ''."""
    if not isinstance(data, dict):
        return ""
    flat = {k: v for k, v in data.items() if _scalar(v)}
    for v in data.values():
        if isinstance(v, dict):
            flat.update({k: x for k, x in v.items() if _scalar(x) and k not in flat})
    nums = {k: v for k, v in flat.items() if isinstance(v, int | float) and not isinstance(v, bool)}
    key = next((k for k in ADD_KEYS if k in nums), None)
    key = key or next((k for k in nums if "add" in k.lower()), None)
    return "" if key is None else f"{nums[key]:.4g} ({key})"


def reference_section(doc: Document, sources: Sequence[Source], eval_data: Any) -> None:
    doc.add(Heading("The paper's reference numbers"), Note(PAPER_LABEL, "info"))
    doc.add(
        Table(
            ["model (paper)", "dataset", "budget GFLOPs", "GFLOPs", "ADD(-S)"],
            [
                [
                    r.model,
                    r.dataset,
                    "" if r.budget_gflops is None else r.budget_gflops,
                    r.gflops,
                    "" if r.add_s is None else r.add_s,
                ]
                for r in PAPER_RESULTS
            ],
            "Reported in the paper",
        )
    )
    doc.add(Para(f"Paper: {PAPER_SEARCH_COST}."))
    add = _add_s(eval_data)
    rows = []
    for s in sources:
        cost = spec_cost(s.spec, s.convention)
        budget = (
            s.trace.info.budget_gflops if s.trace is not None else s.spec.meta.get("budget_gflops")
        )
        rows.append(
            [
                s.label,
                f"{s.spec.input.height}x{s.spec.input.width}",
                "" if budget is None else budget,
                _gf(cost.total_flops),
                add,
            ]
        )
    doc.add(
        Table(
            ["ours", "input", "budget GFLOPs", "GFLOPs", "ADD(-S) (eval)"],
            rows,
            "Ours (measured here; FLOPs at each input's own resolution, so compare with the "
            "paper's only at 512x512)",
        )
    )
