"""The study's table and report: ``study.csv``, a Table-3-like summary, figures, consensus.

Written into the study directory by :func:`write_report` from the runs' rows:

- ``study.csv``: one row per run (:func:`archtools.study.runner.run_one`);
- ``summary.csv`` and the table of ``report.md``: per gate and budget, mean +- std over seeds of
  the keypoint error, ADD(-S) accuracy, fitted GFLOPs, params and candidates (the paper's
  Table 3 compares gates this way at equal budget);
- ``pareto.png``: ADD(-S) accuracy against fitted GFLOPs, one marker per run, one colour per gate;
- ``candidates.png``: candidates per layer, mean over seeds, per gate (polarized and sigmoid
  gates may keep several, softmax keeps one);
- ``consensus.json`` and the consensus table: selection frequencies over seeds per gate
  (:func:`archtools.analysis.diff.consensus`);
- ``gates-<gate>.png``: the gate trajectories of each gate's first seed
  (:func:`archtools.analysis.plots.plot_gates`);
- ``flops.png``: expected, thresholded and fitted GFLOPs per run against the budget.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from archtools.analysis.diff import consensus
from archtools.analysis.plots import new_figure, plot_gates, save_figure
from archtools.analysis.trace import read_trace
from archtools.io import atomic_write_text
from archtools.spec import load_spec
from archtools.study.runner import RUNS_DIR, candidate_counts

METRICS = ("keypoint_error_px", "add_s_accuracy", "fitted_gflops", "params", "candidates")
GATE_COLORS = {"polarized": "tab:red", "softmax": "tab:blue", "sigmoid": "tab:green"}


def summary_table(df: pd.DataFrame) -> pd.DataFrame:
    """Mean and std over seeds of :data:`METRICS` per gate and budget (``n`` runs each)."""
    g = df.groupby(["gate", "budget_gflops"], sort=False)
    out = g[list(METRICS)].agg(["mean", "std"])
    out.columns = [f"{col[0]}_{col[1]}" for col in out.columns]
    out["n"] = g.size()
    out["meets_budget"] = g["meets_budget"].all()
    return out.reset_index()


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


def _pareto(df: pd.DataFrame, path: Path) -> None:
    fig = new_figure(6, 4.5, left=0.13, bottom=0.12)
    ax = fig.add_subplot()
    for gate, part in df.groupby("gate", sort=False):
        ax.scatter(
            part["fitted_gflops"],
            part["add_s_accuracy"],
            label=str(gate),
            color=GATE_COLORS.get(str(gate)),
            alpha=0.8,
        )
    for b in sorted(df["budget_gflops"].unique()):
        ax.axvline(b, color="0.5", ls="--", lw=0.8)
    ax.set_xlabel("fitted GFLOPs (dashed: budget)")
    ax.set_ylabel("ADD(-S) accuracy")
    ax.set_title("accuracy against FLOPs, one marker per run")
    ax.legend()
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
        ax.bar(x + (k - 1) * 0.27, df[col].astype(float), 0.27, label=lab)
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


def write_report(rows: list[dict[str, Any]], study_dir: str | Path, title: str) -> list[Path]:
    """Write ``study.csv``, ``summary.csv``, the figures, ``consensus.json`` and ``report.md``.

    Returns:
        The files written.
    """
    out = Path(study_dir)
    df = pd.DataFrame(rows)
    written = [out / "study.csv", out / "summary.csv"]
    atomic_write_text(written[0], df.to_csv(index=False))
    summ = summary_table(df)
    atomic_write_text(written[1], summ.to_csv(index=False))
    for name, fn in (
        ("pareto.png", _pareto),
        ("candidates.png", _candidates),
        ("flops.png", _flops),
    ):
        fn(df, out / name)
        written.append(out / name)
    cons: dict[str, Any] = {}
    traj: list[str] = []
    for gate, part in df.groupby("gate", sort=False):
        runs = [out / RUNS_DIR / r / "search" for r in part["run"]]
        specs = [load_spec(r / "final_spec.json") for r in runs]
        cons[str(gate)] = consensus(specs, name=f"consensus-{gate}")
        first = runs[0]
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
        ],
    )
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
                    f"{v:.5f} ({(v - r['budget_gflops']) / r['budget_gflops']:+.1%})"
                    for v in (
                        float(r["expected_gflops"]),
                        float(r["thresholded_gflops"] or math.nan),
                        float(r["fitted_gflops"]),
                    )
                ),
                str(r["removed"]),
                f"{r['keypoint_error_px']:.2f}",
                f"{r['add_s_accuracy']:.3f}",
                r["candidates_per_layer"],
                f"{r['search_s']:.0f}",
                f"{r['train_s']:.0f}",
            ]
            for r in df.to_dict("records")
        ],
    )
    lines += [
        "",
        "![FLOPs per run](flops.png)",
        "",
        "## Accuracy against FLOPs",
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
