"""The study's statistics (archtools.study.stats) and what the report makes of them."""

from __future__ import annotations

import itertools
import json
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from archtools.errors import ArchtoolsError
from archtools.study.report import summary_table, write_report
from archtools.study.stats import (
    RESAMPLES,
    SEED,
    bootstrap_interval,
    describe,
    paired_differences,
)

# measured: the nine runs of an early version of the committed study (64x64, 120 steps),
# keypoint error px per gate and seed 0, 1, 2
MEASURED = {
    "polarized": [13.791582, 14.108352, 14.947122],
    "softmax": [13.928290, 14.440052, 13.699412],
    "sigmoid": [13.911175, 14.057492, 14.017655],
}


def _rows(extra: dict[str, list[float]] | None = None) -> list[dict[str, Any]]:
    rows = []
    for gate, values in {**MEASURED, **(extra or {})}.items():
        for seed, kp in enumerate(values):
            rows.append(
                {
                    "run": f"{gate}-b0.03-s{seed}",
                    "gate": gate,
                    "budget_gflops": 0.03,
                    "seed": seed,
                    "expected_gflops": None if gate == "random" else 0.029,
                    "thresholded_gflops": None if gate == "random" else 0.031,
                    "fitted_gflops": 0.02 + 0.003 * seed,
                    "meets_budget": True,
                    "removed": None if gate == "random" else 2,
                    "params": 500_000 + 1000 * seed,
                    "candidates": 16 + seed,
                    "candidates_per_layer": ".".join(["1"] * 15 + [str(1 + seed)]),
                    "keypoint_error_px": kp,
                    "add_s_accuracy": 0.01 * seed,
                    "search_s": 0.0 if gate == "random" else 10.0,
                    "train_s": 20.0,
                }
            )
    return rows


def _numpy_bootstrap(x: np.ndarray, seed: int, resamples: int) -> tuple[float, float]:
    """The percentile interval spelled with Generator.choice and np.percentile."""
    means = np.random.default_rng(seed).choice(x, size=(resamples, len(x)), replace=True)
    lo, hi = np.percentile(means.mean(axis=1), [2.5, 97.5])
    return float(lo), float(hi)


def test_interval_against_numpy_and_the_exact_bootstrap() -> None:
    x = np.array(MEASURED["polarized"] + MEASURED["softmax"])  # six measured errors
    assert bootstrap_interval(x) == pytest.approx(_numpy_bootstrap(x, SEED, RESAMPLES), abs=1e-12)
    # the exact bootstrap distribution (all 6**6 resamples, equally likely) and its quantiles
    means = np.array([np.mean(c) for c in itertools.product(x, repeat=len(x))])
    exact = np.quantile(means, [0.025, 0.975])
    lo, hi = bootstrap_interval(x)
    assert abs(lo - exact[0]) < 0.02 * np.ptp(x) and abs(hi - exact[1]) < 0.02 * np.ptp(x)
    # three values: each all-one-value resample has probability 1/27 > 2.5 %: [min, max]
    three = np.array(MEASURED["sigmoid"])
    assert bootstrap_interval(three) == pytest.approx((three.min(), three.max()), abs=1e-12)
    assert all(math.isnan(v) for v in bootstrap_interval([14.0]))
    assert bootstrap_interval(x, seed=1) != bootstrap_interval(x)


def test_describe_drops_missing_values() -> None:
    x = MEASURED["softmax"]
    d = describe([*x, None, float("nan")])
    assert d.n == 3
    assert d.mean == pytest.approx(np.mean(x)) and d.std == pytest.approx(np.std(x, ddof=1))
    assert (d.ci_low, d.ci_high) == bootstrap_interval(x)


def test_paired_differences_match_by_budget_and_seed() -> None:
    """Shuffled rows, one sigmoid seed missing and one NaN: only the complete pairs count."""
    df = pd.DataFrame(_rows()).sample(frac=1.0, random_state=4)
    df = df[~((df["gate"] == "sigmoid") & (df["seed"] == 2))]
    df.loc[(df["gate"] == "softmax") & (df["seed"] == 1), "add_s_accuracy"] = math.nan
    diffs = {d.other: d for d in paired_differences(df, "keypoint_error_px")}
    assert set(diffs) == {"softmax", "sigmoid"}
    pol, sig = MEASURED["polarized"], MEASURED["sigmoid"]
    want = np.array([pol[0] - sig[0], pol[1] - sig[1]])
    d = diffs["sigmoid"]
    assert d.n_pairs == 2 and d.mean == pytest.approx(want.mean())
    assert (d.ci_low, d.ci_high) == bootstrap_interval(want)
    (acc,) = [x for x in paired_differences(df, "add_s_accuracy") if x.other == "softmax"]
    assert acc.n_pairs == 2
    assert paired_differences(df[df["gate"] != "polarized"], "keypoint_error_px") == []


def test_resolved_and_not_resolved_in_words() -> None:
    # the measured polarized errors against themselves plus 1-2 px: every pair agrees in sign
    worse = [v + 1.0 + 0.5 * k for k, v in enumerate(MEASURED["polarized"])]
    df = pd.DataFrame(_rows({"random": worse}))
    by = {d.other: d for d in paired_differences(df, "keypoint_error_px")}
    r = by["random"]
    assert r.resolved and r.ci_high < 0
    assert r.sentence().endswith("resolved, polarized lower (better)")
    assert f"{r.mean:+.2f} px" in r.sentence()
    s = by["softmax"]  # measured: signs differ over the three seeds
    diffs = np.subtract(MEASURED["polarized"], MEASURED["softmax"])
    assert (diffs > 0).any() and (diffs < 0).any()
    assert not s.resolved and s.ci_low < 0 < s.ci_high
    assert s.sentence().endswith("not resolved (the interval includes 0)")
    acc = {d.other: d for d in paired_differences(df, "add_s_accuracy")}
    assert not acc["random"].resolved  # equal ADD(-S) on every pair: a zero-width interval at 0
    higher = df.copy()
    higher.loc[higher["gate"] == "polarized", "add_s_accuracy"] += 0.2
    (up, *_) = [d for d in paired_differences(higher, "add_s_accuracy") if d.other == "random"]
    assert up.resolved and up.sentence().endswith("resolved, polarized higher (better)")
    one = paired_differences(df[df["seed"] == 0], "keypoint_error_px")[0]
    assert not one.resolved and one.sentence().endswith("not resolved (fewer than 2 pairs)")


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = struct.unpack(">II", data[16:24])
    return w, h


def test_report_carries_intervals_differences_and_baselines(tmp_path: Path) -> None:
    worse = [v + 1.0 + 0.5 * k for k, v in enumerate(MEASURED["polarized"])]
    rows = _rows({"random": worse})
    base = {
        "centre_px": 13.44,
        "centre_add_s": 0.0,
        "untrained_px": 21.1,
        "untrained_add_s": 0.0,
        "n": 200,
    }
    (tmp_path / "baselines.json").write_text(json.dumps(base))
    files = write_report(rows, tmp_path, "stats")
    assert all(f.is_file() and f.stat().st_size > 0 for f in files)
    summ = pd.read_csv(tmp_path / "summary.csv")
    df = pd.DataFrame(rows)
    for r in summ.to_dict("records"):
        vals = df[df["gate"] == r["gate"]]["keypoint_error_px"]
        lo, hi = bootstrap_interval(vals)
        assert (r["keypoint_error_px_ci_low"], r["keypoint_error_px_ci_high"]) == pytest.approx(
            (lo, hi), abs=1e-9
        )
    rnd = summ[summ["gate"] == "random"].iloc[0]
    assert bool(rnd["keypoint_error_px_diff_resolved"]) and rnd["keypoint_error_px_diff_pairs"] == 3
    assert pd.isna(summ[summ["gate"] == "polarized"].iloc[0]["keypoint_error_px_diff_mean"])
    diff_csv = pd.read_csv(tmp_path / "differences.csv")
    want = paired_differences(df, "keypoint_error_px")
    got = diff_csv[diff_csv["metric"] == "keypoint_error_px"]
    assert list(got["other"]) == [d.other for d in want]
    assert list(got["resolved"]) == [d.resolved for d in want]
    assert got["ci_low"].to_numpy() == pytest.approx([d.ci_low for d in want], abs=1e-9)
    text = (tmp_path / "report.md").read_text()
    for d in want:
        assert d.sentence() in text
    assert "1 of 6 differences are resolved (random on keypoint error)" in text
    assert "*centre guess* (baseline)" in text and "13.44" in text and "21.10" in text
    assert "0 of 12 runs beat the centre guess by a factor of 2" in text
    w, h = _png_size(tmp_path / "pareto.png")
    assert w > 2 * h  # two panels side by side
    # arms without run directories: no consensus, no gate trajectories, the rest written
    assert json.loads((tmp_path / "consensus.json").read_text()) == {}
    assert not list(tmp_path.glob("gates-*.png"))
    # bad baselines, given or in the file, are refused before anything is written
    again = tmp_path / "again"
    again.mkdir()
    with pytest.raises(ArchtoolsError, match=r"baselines: \$.centre_add_s"):
        write_report(rows, again, "stats", baselines={**base, "centre_add_s": float("nan")})
    (again / "baselines.json").write_text(json.dumps({**base, "untrained_px": "x"}))
    with pytest.raises(ArchtoolsError, match=r"baselines.json: \$.untrained_px"):
        write_report(rows, again, "stats")
    assert [p.name for p in again.iterdir()] == ["baselines.json"]


def test_summary_without_baselines_or_other_arms() -> None:
    df = pd.DataFrame(_rows()).query("gate == 'polarized'")
    summ = summary_table(df)
    assert len(summ) == 1 and summ["keypoint_error_px_diff_pairs"].isna().all()
    assert summ["keypoint_error_px_ci_low"].iloc[0] == bootstrap_interval(MEASURED["polarized"])[0]
