"""The study's table and report: ``study.csv``, a Table-3-like summary, figures, consensus.

Written into the study directory by :func:`write_report` from the runs' rows:

- ``study.csv``: one row per run (:func:`archtools.study.runner.run_one`);
- ``summary.csv`` and the table of ``report.md``: per arm (the ``gate`` column: the gates and
  the ``random`` control) and budget, mean +- std over seeds of the keypoint error, ADD(-S)
  accuracy, fitted GFLOPs, params and candidates (the paper's Table 3 compares gates this way at
  equal budget), with the 95 % bootstrap interval of the keypoint error's and ADD(-S)'s mean
  (``*_ci_low``/``*_ci_high``) and, for every arm but polarized, the paired difference
  ``polarized - arm`` at that budget (``*_diff_*`` columns); :mod:`archtools.study.stats` says
  how;
- ``differences.csv`` and the report's statistics section: polarized against each other arm,
  the paired differences over (budget, seed) pairs with their intervals, and in words which are
  resolved (the interval excludes 0) and which are not;
- ``baselines.json``, when the study directory has it (or ``baselines=`` is given): the centre
  guess's and the untrained network's keypoint error and ADD(-S) (``centre_px``,
  ``centre_add_s``, ``untrained_px``, ``untrained_add_s``, ``n`` scenes), shown in the tables
  and as reference lines in ``pareto.png``;
- ``pareto.png``: keypoint error (px) and ADD(-S) accuracy against fitted GFLOPs, two panels, one
  marker per run, one colour per arm;
- ``candidates.png``: candidates per layer, mean over seeds, per gate (polarized and sigmoid
  gates may keep several, softmax keeps one);
- ``consensus.json`` and the consensus table: selection frequencies over seeds per gate
  (:func:`archtools.analysis.diff.consensus`);
- ``gates-<gate>.png``: the gate trajectories of each gate's first seed
  (:func:`archtools.analysis.plots.plot_gates`; arms without a search trace have none, and
  arms without ``search/final_spec.json`` no consensus);
- ``flops.png``: expected, thresholded and fitted GFLOPs per run against the budget.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from archtools.analysis.diff import consensus
from archtools.analysis.plots import new_figure, plot_gates, save_figure
from archtools.analysis.trace import read_trace
from archtools.errors import ArchtoolsError
from archtools.io import atomic_write_text, loads_json, read_text_file
from archtools.spec import load_spec
from archtools.study.runner import RUNS_DIR, candidate_counts
from archtools.study.stats import (
    CONFIDENCE,
    REFERENCE_ARM,
    RESAMPLES,
    SEED,
    STAT_METRICS,
    PairedDifference,
    all_differences,
    describe,
    paired_differences,
)

METRICS = ("keypoint_error_px", "add_s_accuracy", "fitted_gflops", "params", "candidates")
GATE_COLORS = {
    "polarized": "tab:red",
    "softmax": "tab:blue",
    "sigmoid": "tab:green",
    "random": "tab:gray",
}
BASELINES_NAME = "baselines.json"
BASELINE_KEYS = ("centre_px", "centre_add_s", "untrained_px", "untrained_add_s")
BASELINE_LINES = (
    ("centre", "centre guess", ":"),
    ("untrained", "untrained network", "-."),
)  # key prefix, label, line style


def summary_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per arm and budget: mean and std over seeds of :data:`METRICS` (``n`` runs each), the
    bootstrap interval of each :data:`~archtools.study.stats.STAT_METRICS` mean
    (``<metric>_ci_low``/``_ci_high``), and, for the arms other than polarized, the paired
    difference ``polarized - arm`` at that budget (``<metric>_diff_mean``, ``_diff_ci_low``,
    ``_diff_ci_high``, ``_diff_pairs``, ``_diff_resolved``; empty for polarized itself)."""
    g = df.groupby(["gate", "budget_gflops"], sort=False)
    cols = [m for m in METRICS if m in df]
    out = g[cols].agg(["mean", "std"])
    out.columns = [f"{col[0]}_{col[1]}" for col in out.columns]
    out["n"] = g.size()
    out["meets_budget"] = g["meets_budget"].all()
    out = out.reset_index()
    for metric in STAT_METRICS:
        if metric not in df:
            continue
        ci = [describe(part[metric]) for _, part in g]
        out[f"{metric}_ci_low"] = [c.ci_low for c in ci]
        out[f"{metric}_ci_high"] = [c.ci_high for c in ci]
        diffs: dict[tuple[str, float], PairedDifference] = {
            (d.other, float(b)): d
            for b in dict.fromkeys(df["budget_gflops"])
            for d in paired_differences(df, metric, budget=b)
        }
        keys = zip(out["gate"], out["budget_gflops"], strict=True)
        found = [diffs.get((str(a), float(b))) for a, b in keys]
        for name, attr in (
            ("mean", "mean"),
            ("ci_low", "ci_low"),
            ("ci_high", "ci_high"),
            ("pairs", "n_pairs"),
            ("resolved", "resolved"),
        ):
            vals = [None if d is None else getattr(d, attr) for d in found]
            col = f"{metric}_diff_{name}"
            out[col] = pd.array(vals, dtype="Int64") if name == "pairs" else vals
    return out


def read_baselines(study_dir: str | Path) -> dict[str, float] | None:
    """The study directory's ``baselines.json``, checked; None when it has none.

    Raises:
        ArchtoolsError: not a JSON object of finite numbers with the :data:`BASELINE_KEYS`
            (naming the file and the key).
    """
    path = Path(study_dir) / BASELINES_NAME
    if not path.exists():
        return None
    where = str(path)
    return check_baselines(loads_json(read_text_file(path), where), where)


def check_baselines(obj: Any, where: str = "baselines") -> dict[str, float]:
    """``obj`` as baselines: an object with a finite number at each of :data:`BASELINE_KEYS`
    (``n``, the scenes, optional); raises :class:`ArchtoolsError` naming ``where`` and the key."""
    if not isinstance(obj, dict):
        raise ArchtoolsError("expected a JSON object of baselines", where=where)
    out: dict[str, float] = {}
    for key in (*BASELINE_KEYS, "n"):
        v = obj.get(key)
        if v is None and key == "n":
            continue
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ArchtoolsError(f"expected a finite number, got {v!r}", where=f"{where}: $.{key}")
        out[key] = float(v)
    return out


def _pm(mean: float, std: float, digits: int) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "-"
    s = "" if std is None or math.isnan(std) else f" ± {std:.{digits}f}"
    return f"{mean:.{digits}f}{s}"


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
        *("| " + " | ".join(r) + " |" for r in rows),
    ]


def _pareto(df: pd.DataFrame, path: Path, baselines: dict[str, float] | None = None) -> None:
    """Keypoint error and ADD(-S) against fitted GFLOPs, with the baselines as horizontal lines."""
    fig = new_figure(11, 4.5, left=0.07, right=0.98, bottom=0.12, wspace=0.25)
    panels = (
        ("keypoint_error_px", "_px", "keypoint error (px, lower is better)"),
        ("add_s_accuracy", "_add_s", "ADD(-S) accuracy (higher is better)"),
    )
    for k, (col, suffix, label) in enumerate(panels):
        ax = fig.add_subplot(1, 2, k + 1)
        for gate, part in df.groupby("gate", sort=False):
            ax.scatter(
                part["fitted_gflops"].astype(float),
                pd.to_numeric(part[col], errors="coerce"),
                label=str(gate),
                color=GATE_COLORS.get(str(gate)),
                alpha=0.8,
            )
        for b in sorted(df["budget_gflops"].unique()):
            ax.axvline(b, color="0.5", ls="--", lw=0.8)
        for key, name, ls in BASELINE_LINES if baselines else ():
            assert baselines is not None
            v = baselines[f"{key}{suffix}"]
            ax.axhline(v, color="k", ls=ls, lw=1, label=f"{name} ({v:.3g})")
        if col == "add_s_accuracy":  # a fraction: 0 stays visible at the bottom
            top = pd.to_numeric(df[col], errors="coerce").max()
            ax.set_ylim(-0.02, max(0.1, 1.1 * (0.0 if pd.isna(top) else float(top))))
        ax.set_xlabel("fitted GFLOPs (dashed: budget)")
        ax.set_ylabel(label)
        ax.legend(fontsize=7)
    fig.suptitle("accuracy against FLOPs, one marker per run")
    save_figure(fig, path)


def _candidates(df: pd.DataFrame, path: Path) -> None:
    fig = new_figure(7, 4, left=0.1, bottom=0.13)
    ax = fig.add_subplot()
    x = np.arange(16)
    gates = list(dict.fromkeys(df["gate"]))
    width = 0.8 / max(1, len(gates))
    for k, gate in enumerate(gates):
        counts = np.array([candidate_counts(r) for r in df[df["gate"] == gate].to_dict("records")])
        ax.bar(
            x + k * width,
            counts.mean(axis=0),
            width,
            label=gate,
            color=GATE_COLORS.get(gate),
            yerr=counts.std(axis=0) if len(counts) > 1 else None,
        )
    ax.set_xticks(x + 0.4 - width / 2, [str(i) for i in x])
    ax.set_xlabel("layer")
    ax.set_ylabel("candidates kept (mean over seeds)")
    ax.set_title("candidates per layer after fitting")
    ax.legend()
    save_figure(fig, path)


def _flops(df: pd.DataFrame, path: Path) -> None:
    fig = new_figure(8, 4, left=0.09, bottom=0.3)
    ax = fig.add_subplot()
    x = np.arange(len(df))
    for k, (col, lab) in enumerate(
        [
            ("expected_gflops", "expected"),
            ("thresholded_gflops", "thresholded"),
            ("fitted_gflops", "fitted"),
        ]
    ):
        vals = pd.to_numeric(df[col], errors="coerce") if col in df else np.full(len(df), np.nan)
        ax.bar(x + (k - 1) * 0.27, vals, 0.27, label=lab)
    ax.step(
        np.r_[x - 0.5, x[-1] + 0.5],
        np.r_[df["budget_gflops"], df["budget_gflops"].iloc[-1]],
        where="post",
        color="k",
        lw=1,
        label="budget",
    )
    ax.set_xticks(x, list(df["run"]), rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("GFLOPs")
    ax.set_title("expected (search), thresholded and fitted FLOPs per run")
    ax.legend(fontsize=7)
    save_figure(fig, path)


def _num(v: Any) -> float:
    """A cell as a float (None and non-numbers: NaN)."""
    try:
        return math.nan if v is None else float(v)
    except (TypeError, ValueError):
        return math.nan


def _cell(v: Any, fmt: str) -> str:
    x = _num(v)
    return "-" if math.isnan(x) else format(x, fmt)


def _interval(lo: Any, hi: Any, digits: int) -> str:
    if math.isnan(_num(lo)) or math.isnan(_num(hi)):
        return "-"
    return f"[{_num(lo):.{digits}f}, {_num(hi):.{digits}f}]"


def _statistics(
    df: pd.DataFrame, diffs: list[PairedDifference], baselines: dict[str, float] | None
) -> list[str]:
    """The report's statistics section: per-arm intervals, the paired differences in words."""
    lines = [
        "## Statistics: intervals and paired differences",
        "",
        f"Per arm, pooled over budgets: mean ± std (ddof 1) over runs and the "
        f"{CONFIDENCE:.0%} percentile bootstrap interval of the mean ({RESAMPLES} resamples, "
        f"`numpy.random.default_rng({SEED})`; `archtools.study.stats`).",
        "",
    ]
    rows = []
    for gate, part in df.groupby("gate", sort=False):
        cells = [str(gate)]
        for metric in STAT_METRICS:
            d = describe(part[metric]) if metric in part else describe([])
            digits = 2 if metric == "keypoint_error_px" else 3
            cells += [str(d.n), _pm(d.mean, d.std, digits), _interval(d.ci_low, d.ci_high, digits)]
        rows.append(cells)
    lines += _md_table(
        ["arm", "n", "keypoint error px", "95 % interval", "n", "ADD(-S) acc.", "95 % interval"],
        rows,
    )
    if baselines:
        lines += [
            "",
            f"Baselines ({BASELINES_NAME}, {_cell(baselines.get('n'), '.0f')} scenes): centre "
            f"guess {baselines['centre_px']:.2f} px, ADD(-S) {baselines['centre_add_s']:.3f}; "
            f"untrained network {baselines['untrained_px']:.2f} px, ADD(-S) "
            f"{baselines['untrained_add_s']:.3f}.",
        ]
        if "keypoint_error_px" in df:
            kp = pd.to_numeric(df["keypoint_error_px"], errors="coerce")
            half = int((kp <= baselines["centre_px"] / 2).sum())
            lines.append(
                f"{half} of {len(df)} runs beat the centre guess by a factor of 2 or more in "
                f"keypoint error (at most {baselines['centre_px'] / 2:.2f} px)."
            )
    pooled = [d for d in diffs if d.budget is None]
    lines += [
        "",
        f"Paired differences {REFERENCE_ARM} - arm over the (budget, seed) pairs both ran "
        "(same seed: same data and initialisation), with the bootstrap interval of their mean; "
        "resolved means the interval excludes 0.",
        "",
    ]
    if not pooled:
        lines.append(f"No paired differences: the study has no `{REFERENCE_ARM}` arm or no other.")
    lines += [f"- {d.sentence()}" for d in diffs if d.budget is None]
    per_budget = [d for d in diffs if d.budget is not None]
    if per_budget:
        lines += ["", "Per budget:", ""]
        lines += [f"- at {d.budget:g} GFLOPs: {d.sentence()}" for d in per_budget]
    if pooled:

        def which(ds: list[PairedDifference]) -> str:
            return "; ".join(f"{d.other} on {STAT_METRICS[d.metric][0]}" for d in ds) or "none"

        res = [d for d in pooled if d.resolved]
        lines += [
            "",
            f"In short: {len(res)} of {len(pooled)} differences are resolved ({which(res)}); "
            f"not resolved: {which([d for d in pooled if not d.resolved])}.",
        ]
        if any(d.n_pairs == 3 for d in pooled):
            lines += [
                "",
                "With 3 pairs the 95 % interval runs from the smallest to the largest of the "
                "three differences (each resample repeating one pair has probability 1/27 > "
                "2.5 %): a difference is resolved exactly when all three pairs agree in sign.",
            ]
    return lines


def write_report(
    rows: list[dict[str, Any]],
    study_dir: str | Path,
    title: str,
    *,
    baselines: dict[str, float] | None = None,
) -> list[Path]:
    """Write ``study.csv``, ``summary.csv``, ``differences.csv``, the figures,
    ``consensus.json`` and ``report.md``.

    Args:
        rows: the runs' rows (:func:`archtools.study.runner.run_one`).
        study_dir: the study directory (its ``runs/``; the report's files go here).
        title: the report's title.
        baselines: the centre-guess and untrained-network figures (:func:`check_baselines`);
            default: the study directory's ``baselines.json``, if any.

    Returns:
        The files written.

    Raises:
        ArchtoolsError: a malformed ``baselines.json`` (naming the file and the key).
    """
    out = Path(study_dir)
    base = read_baselines(out) if baselines is None else check_baselines(baselines)
    df = pd.DataFrame(rows)
    written = [out / "study.csv", out / "summary.csv", out / "differences.csv"]
    atomic_write_text(written[0], df.to_csv(index=False))
    summ = summary_table(df)
    atomic_write_text(written[1], summ.to_csv(index=False))
    diffs = all_differences(df)
    diff_cols = [f.name for f in dataclasses.fields(PairedDifference)] + ["resolved"]
    table = pd.DataFrame([d.as_row() for d in diffs], columns=diff_cols)
    atomic_write_text(written[2], table.to_csv(index=False))
    _pareto(df, out / "pareto.png", base)
    written.append(out / "pareto.png")
    for name, fn in (
        ("candidates.png", _candidates),
        ("flops.png", _flops),
    ):
        fn(df, out / name)
        written.append(out / name)
    cons: dict[str, Any] = {}
    traj: list[str] = []
    for gate, part in df.groupby("gate", sort=False):
        runs = [out / RUNS_DIR / r / "search" for r in part["run"]]
        have = [r for r in runs if (r / "final_spec.json").is_file()]
        if have:
            specs = [load_spec(r / "final_spec.json") for r in have]
            cons[str(gate)] = consensus(specs, name=f"consensus-{gate}")
        first = next((r for r in runs if any(r.glob("gates.*"))), None)
        if first is None:  # an arm without a search (the random control)
            continue
        png = out / f"gates-{gate}.png"
        save_figure(plot_gates(read_trace(first)), png)
        traj.append(f"![{gate} gates]({png.name}) ({first.parent.name})")
        written.append(png)
    atomic_write_text(out / "consensus.json", json.dumps(cons, indent=2) + "\n")
    written.append(out / "consensus.json")
    lines = [
        f"# {title}",
        "",
        f"{len(df)} runs: gates {', '.join(dict.fromkeys(df['gate']))}; "
        f"budgets {', '.join(f'{b:g}' for b in dict.fromkeys(df['budget_gflops']))} GFLOPs; "
        f"seeds {', '.join(str(s) for s in dict.fromkeys(df['seed']))}.",
        "",
    ]
    lines += ["## Table 3 (mean ± std over seeds)", ""]
    lines += _md_table(
        [
            "gate",
            "budget GFLOPs",
            "n",
            "keypoint error px",
            "ADD(-S) acc.",
            "fitted GFLOPs",
            "params",
            "candidates",
            "all meet budget",
        ],
        [
            [
                str(r["gate"]),
                f"{r['budget_gflops']:g}",
                str(r["n"]),
                _pm(r["keypoint_error_px_mean"], r["keypoint_error_px_std"], 2),
                _pm(r["add_s_accuracy_mean"], r["add_s_accuracy_std"], 3),
                _pm(r["fitted_gflops_mean"], r["fitted_gflops_std"], 4),
                _pm(r["params_mean"], r["params_std"], 0),
                _pm(r["candidates_mean"], r["candidates_std"], 1),
                str(bool(r["meets_budget"])),
            ]
            for r in summ.to_dict("records")
        ]
        + [
            [
                f"*{name}* (baseline)",
                "-",
                _cell(base.get("n"), ".0f"),
                f"{base[f'{key}_px']:.2f}",
                f"{base[f'{key}_add_s']:.3f}",
                *["-"] * 4,
            ]
            for key, name, _ in (BASELINE_LINES if base else ())
            if base is not None
        ],
    )
    lines += ["", *_statistics(df, diffs, base)]
    lines += ["", "## Every run: FLOPs side by side (gap to the budget)", ""]
    lines += _md_table(
        [
            "run",
            "budget",
            "expected",
            "thresholded",
            "fitted",
            "removed",
            "kp err px",
            "ADD(-S)",
            "candidates/layer",
            "search s",
            "train s",
        ],
        [
            [
                r["run"],
                f"{r['budget_gflops']:g}",
                *(
                    "-" if math.isnan(v)  # e.g. the random arm searched nothing
                    else f"{v:.5f} ({(v - r['budget_gflops']) / r['budget_gflops']:+.1%})"
                    for v in (
                        _num(r.get("expected_gflops")),
                        _num(r.get("thresholded_gflops")),
                        _num(r["fitted_gflops"]),
                    )
                ),
                _cell(r.get("removed"), ".0f"),
                _cell(r.get("keypoint_error_px"), ".2f"),
                _cell(r.get("add_s_accuracy"), ".3f"),
                r["candidates_per_layer"],
                _cell(r.get("search_s"), ".0f"),
                _cell(r.get("train_s"), ".0f"),
            ]
            for r in df.to_dict("records")
        ],
    )
    lines += [
        "",
        "![FLOPs per run](flops.png)",
        "",
        "## Accuracy against FLOPs (keypoint error and ADD(-S); baselines as horizontal lines)",
        "",
        "![pareto](pareto.png)",
        "",
        "## Candidates per layer",
        "",
        "![candidates](candidates.png)",
        "",
        "## Consensus over seeds, per gate",
        "",
    ]
    for gate, c in cons.items():
        freq = ["/".join(f"{k}:{v:.2f}" for k, v in layer.items()) for layer in c["frequency"]]
        lines += [
            f"**{gate}** (majority `{c['majority_compact_id']}`, fusion "
            f"{max(c['fusion_frequency'], key=c['fusion_frequency'].get)})",
            "",
        ]
        lines += _md_table(
            ["layer", "selection frequency over seeds"], [[str(i), f] for i, f in enumerate(freq)]
        )
        lines.append("")
    lines += ["## Gate trajectories (first seed of each gate)", "", *traj, ""]
    atomic_write_text(out / "report.md", "\n".join(lines))
    written.append(out / "report.md")
    return written
