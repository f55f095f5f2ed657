"""FLOPs against latency: how every FLOPs dialect, params and a latency table rank measured latency.

:func:`correlate` samples architectures (half uniformly over the space, half uniformly under
the paper's two budgets scaled to the resolution by pixel count), measures each end to end on
ONNX Runtime (a network wired from exported parts, :mod:`archtools.deploy.compose`: exporting
~150-block uniform samples one by one would take hours here) and reports the Spearman and
Kendall correlations of each predictor with the measured latency, and for the table's
prediction the share within +-10 %. :func:`write_report` writes the Markdown page, a scatter
plot and the raw rows as JSON.

The networks are measured in ``passes`` (default 2; :func:`measure_in_passes`), the second in
reverse order, and each network's latency is the median of its passes' medians. The passes say
how far one measurement of a network is from the next one on this machine
(:meth:`Correlation.repeatability`): on a machine whose speed drifts by more than 10 % from
minute to minute no table can be judged within +-10 % of a single measurement, and the report
states that ceiling beside the table's figure.

A table measured in context (``--in-context``) records its networks and their end-to-end
latency when it was built. Before each pass and after the last one, up to
:data:`DRIFT_REFERENCES` of them are measured again (:func:`drift_checks`); the median of now /
then is how much faster or slower the machine runs now than when the table was built, and the
report gives the table's share within +-10 % beside the same prediction times that factor
(``table_ms_drift``). The factor comes from the table's own networks only, never from the
architectures judged.

Example:
    >>> import numpy as np
    >>> round(spearman(np.array([1, 2, 3, 4]), np.array([1, 3, 2, 4])), 3)
    0.8
    >>> round(kendall(np.array([1, 2, 3, 4]), np.array([1, 3, 2, 4])), 3)
    0.667
"""

from __future__ import annotations

import json
import os
import statistics
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from archtools.deploy.compose import PartModels
from archtools.deploy.latency import Protocol
from archtools.deploy.runtime import Timing, ort_session, torch_threads
from archtools.deploy.table import TABLE_PROTOCOL, build_table
from archtools.errors import ArchtoolsError
from archtools.flops import arch_cost
from archtools.flops.conventions import CONVENTIONS
from archtools.flops.latency_table import LatencyTable
from archtools.flops.machine import load_line, machine_info, machine_line
from archtools.io import atomic_write_bytes, atomic_write_text, ensure_dir
from archtools.space import SearchSpace
from archtools.space.arch import Arch

PAPER_BUDGETS_GFLOPS_512 = (5.0, 10.0)
"""The paper's budgets, GFLOPs at 512 x 512 (scaled by pixel count to other resolutions)."""
CORRELATE_PROTOCOL = Protocol(warmup=2, min_runs=5, max_runs=30, max_seconds=1.0)
DRIFT_REFERENCES = 8
"""The table's in-context networks measured again at each drift check."""


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks with ties averaged (1-based)."""
    order = np.argsort(x, kind="mergesort")
    r = np.empty(len(x), dtype=np.float64)
    r[order] = np.arange(1, len(x) + 1)
    for v in np.unique(x):
        m = x == v
        if m.sum() > 1:
            r[m] = r[m].mean()
    return r


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (Pearson's of the tie-averaged ranks)."""
    return float(np.corrcoef(_ranks(np.asarray(x, float)), _ranks(np.asarray(y, float)))[0, 1])


def kendall(x: np.ndarray, y: np.ndarray) -> float:
    """Kendall's tau-b."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    dx = np.sign(x[:, None] - x[None, :])
    dy = np.sign(y[:, None] - y[None, :])
    iu = np.triu_indices(len(x), 1)
    a, b = dx[iu], dy[iu]
    num = float((a * b).sum())
    den = float(np.sqrt((a != 0).sum() * (b != 0).sum()))
    return num / den if den else float("nan")


COST_PREDICTORS: tuple[str, ...] = (*(f"flops.{c}" for c in CONVENTIONS), "params")
"""The predictors that need no measurement (:func:`cost_columns`)."""


def cost_columns(a: Arch, height: int, width: int, keypoints: int) -> dict[str, int]:
    """``a``'s count in every FLOPs dialect and its params: the :data:`COST_PREDICTORS`.

    Example:
        >>> cols = cost_columns(Arch((1 << 18,) * 16, 0), 32, 32, 9)
        >>> list(cols) == list(COST_PREDICTORS) and cols["params"] > 0
        True
    """
    out = {f"flops.{c}": arch_cost(a, height, width, keypoints, c).total_flops
           for c in CONVENTIONS}  # fmt: skip
    out["params"] = arch_cost(a, height, width, keypoints).total_params
    return out


def rank_stats(rows: list[dict[str, Any]], predictors: Iterable[str]) -> list[dict[str, Any]]:
    """Per predictor column of ``rows``: Spearman and Kendall against ``measured_ms``, over all
    rows and (``spearman_<kind>``) over each ``kind`` with more than two rows."""
    y = np.array([r["measured_ms"] for r in rows])
    out = []
    for p in predictors:
        x = np.array([r[p] for r in rows], dtype=float)
        d = {"predictor": p, "spearman": spearman(x, y), "kendall": kendall(x, y)}
        for kind in ("uniform", "budget"):
            m = np.array([r["kind"] == kind for r in rows])
            if m.sum() > 2:
                d[f"spearman_{kind}"] = spearman(x[m], y[m])
        out.append(d)
    return out


@dataclass
class Correlation:
    """Sampled architectures, their predictors and measured latency."""

    height: int
    width: int
    keypoints: int
    machine: dict[str, Any]
    protocol: Protocol
    rows: list[dict[str, Any]] = field(default_factory=list)
    table_seconds: float | None = None
    load: str = ""
    checks: list[float] = field(default_factory=list)
    """Drift factors (now / when the table was built), before each pass and after the last."""

    def predictors(self) -> list[str]:
        """Predictor columns: every FLOPs dialect, params, the table's prediction."""
        return [*COST_PREDICTORS, "table_ms"]

    def stats(self) -> list[dict[str, Any]]:
        """Per predictor: Spearman and Kendall against measured ms, over all and per kind."""
        return rank_stats(self.rows, self.predictors())

    def errors(self) -> np.ndarray:
        """(table - measured) / measured per architecture."""
        return np.array([(r["table_ms"] - r["measured_ms"]) / r["measured_ms"] for r in self.rows])

    def calibration(self, n_fit: int = 20, seed: int = 0) -> dict[str, Any]:
        """One scale factor (median of measured / table) fitted on ``n_fit`` random rows, the
        rest held out: how much of the table's error is a constant factor on this machine."""
        idx = np.random.default_rng(seed).permutation(len(self.rows))
        fit, held = idx[:n_fit], idx[n_fit:]
        y = np.array([r["measured_ms"] for r in self.rows])
        x = np.array([r["table_ms"] for r in self.rows])
        scale = float(np.median(y[fit] / x[fit]))
        e = (scale * x[held] - y[held]) / y[held]
        qs = {q: float(np.quantile(e, q / 100)) for q in (5, 50, 95)}
        # an affine fit too, measured = a + b * table (least squares on the same rows): a
        # constant per-run cost beside a factor on the parts
        b, a = (float(v) for v in np.polyfit(x[fit], y[fit], 1))
        ea = (a + b * x[held] - y[held]) / y[held]
        affine = {"offset_ms": a, "slope": b, "within_10pct": int((np.abs(ea) <= 0.1).sum()),
                  "error_quantiles": {q: float(np.quantile(ea, q / 100)) for q in (5, 50, 95)}}
        return {"n_fit": n_fit, "scale": scale, "held_out": len(held),
                "within_10pct": int((np.abs(e) <= 0.1).sum()), "error_quantiles": qs,
                "affine": affine}  # fmt: skip

    def drift(self) -> dict[str, Any] | None:
        """The table's prediction times the machine's drift factor (:func:`drift_checks`)
        against the measured latency; None when the table records no networks to check."""
        if not self.checks or not self.rows or "table_ms_drift" not in self.rows[0]:
            return None
        e = np.array([(r["table_ms_drift"] - r["measured_ms"]) / r["measured_ms"]
                      for r in self.rows])  # fmt: skip
        return {
            "checks": self.checks, "within_10pct": int((np.abs(e) <= 0.1).sum()),
            "error_quantiles": {q: float(np.quantile(e, q / 100)) for q in (5, 50, 95)},
        }  # fmt: skip

    def repeatability(self) -> dict[str, Any] | None:
        """How far a network's second pass is from its first: (pass 2 - pass 1) / pass 1.

        ``within_10pct`` counts the networks whose two passes agree within +-10 %: the share
        a perfect predictor would reach against a single measurement. None with one pass.

        Example:
            >>> from archtools.flops.machine import machine_info
            >>> res = Correlation(32, 32, 9, machine_info("onnxruntime", 1), Protocol())
            >>> res.rows = [{"pass_ms": [10.0, 10.5]}, {"pass_ms": [10.0, 12.0]}]
            >>> r = res.repeatability()
            >>> r["passes"], r["within_10pct"], round(r["median_abs"], 3)
            (2, 1, 0.125)
        """
        if not self.rows or len(self.rows[0].get("pass_ms", [])) < 2:
            return None
        d = np.array([(r["pass_ms"][1] - r["pass_ms"][0]) / r["pass_ms"][0] for r in self.rows])
        return {
            "passes": len(self.rows[0]["pass_ms"]),
            "within_10pct": int((np.abs(d) <= 0.1).sum()),
            "median_abs": float(np.median(np.abs(d))),
            "quantiles": {q: float(np.quantile(d, q / 100)) for q in (5, 50, 95)},
        }

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON."""
        e = self.errors()
        return {
            "input": {"height": self.height, "width": self.width}, "keypoints": self.keypoints,
            "machine": self.machine, "machine_line": machine_line(self.machine),
            "protocol": self.protocol.as_dict(), "load": self.load,
            "within_10pct": int((np.abs(e) <= 0.1).sum()), "n": len(self.rows),
            "error_quantiles": {q: float(np.quantile(e, q / 100)) for q in (5, 25, 50, 75, 95)},
            "calibration": self.calibration() if len(self.rows) > 25 else None,
            "repeatability": self.repeatability(), "drift": self.drift(),
            "wall_over_cpu": float(np.median([r["wall_ms"] / r["cpu_ms"] for r in self.rows])),
            "stats": self.stats(), "rows": self.rows,
        }  # fmt: skip


def sample_archs(
    n: int, height: int, width: int, keypoints: int, seed: int
) -> list[tuple[str, Arch]]:
    """``n`` architectures: a quarter under each scaled paper budget, the rest uniform."""
    from archtools.budget import sample_under_budget

    rng = np.random.default_rng(seed)
    per_budget = n // 4
    out = [("uniform", a) for a in SearchSpace.full().sample(n - 2 * per_budget, rng)]
    scale = height * width / (512 * 512)
    for b in PAPER_BUDGETS_GFLOPS_512:
        masks, fus = sample_under_budget(
            None, b * 1e9 * scale, per_budget, height, width, rng, keypoints=keypoints
        )
        out += [("budget", Arch(tuple(int(v) for v in row), int(f)))
                for row, f in zip(masks, fus, strict=True)]  # fmt: skip
    return out


def measure_in_passes(n: int, time_one: Callable[[int], Timing], passes: int = 2,
                      progress: Callable[[int, int, int], None] | None = None,
                      between: Callable[[], None] | None = None,
                      ) -> list[list[Timing]]:  # fmt: skip
    """Time ``n`` things in ``passes`` passes, odd passes in reverse order; per thing its timings
    in pass order. Whatever drifts during the run (the machine's speed) then reaches the first
    and the last thing alike. ``progress(done, total, i)`` after each timing; ``between()``
    before each pass and after the last.

    Example:
        >>> from archtools.deploy.runtime import Timing
        >>> order = []
        >>> def one(i):
        ...     order.append(i)
        ...     return Timing(1, float(i), float(i), float(i), 0.0, float(i), 0.0)
        >>> got = measure_in_passes(3, one, passes=2)
        >>> order, [[t.median_ms for t in ts] for ts in got]
        ([0, 1, 2, 2, 1, 0], [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    """
    if passes < 1:
        raise ArchtoolsError(f"need at least one pass, got {passes}", where="--passes")
    out: list[list[Timing]] = [[] for _ in range(n)]
    done = 0
    for p in range(passes):
        if between is not None:
            between()
        for i in range(n) if p % 2 == 0 else reversed(range(n)):
            out[i].append(time_one(i))
            done += 1
            if progress is not None:
                progress(done, n * passes, i)
    if between is not None:
        between()
    return out


def drift_checks(table: LatencyTable, time_arch: Callable[[Arch], float],
                 limit: int = DRIFT_REFERENCES) -> float | None:  # fmt: skip
    """How much slower (> 1) or faster the machine runs now than when ``table`` was built: the
    median over its first ``limit`` in-context networks of the latency ``time_arch`` measures
    now over the one the table recorded. None for a table that records no networks.

    Example:
        >>> from dataclasses import replace
        >>> from archtools.space import Arch
        >>> nets = [{"compact_id": Arch((1 << 18,) * 16, k).compact_id(), "measured_ms": 10.0}
        ...         for k in range(3)]
        >>> t = LatencyTable.synthetic(32, 32, 9)
        >>> t = replace(t, extra={"in_context": {"per_network": nets}})
        >>> drift_checks(t, lambda a: 12.0 + a.fusion)
        1.3
        >>> drift_checks(LatencyTable.synthetic(32, 32, 9), lambda a: 1.0) is None
        True
    """
    ctx = table.extra.get("in_context")
    nets = ctx.get("per_network", []) if isinstance(ctx, dict) else []
    if not nets:
        return None
    ratios = [time_arch(Arch.from_compact_id(r["compact_id"])) / float(r["measured_ms"])
              for r in nets[:limit]]  # fmt: skip
    return float(statistics.median(ratios))


def correlate(
    n: int,
    height: int,
    width: int,
    keypoints: int,
    threads: int = 1,
    table: LatencyTable | None = None,
    protocol: Protocol = CORRELATE_PROTOCOL,
    seed: int = 0,
    progress: Callable[[int, int, str], None] | None = None,
    passes: int = 2,
    archs: list[tuple[str, Arch]] | None = None,
    drift: bool = True,
) -> tuple[Correlation, LatencyTable]:
    """Sample ``n`` architectures, measure them on ONNX Runtime, correlate the predictors.

    A table is built at the resolution first (with the same protocol clock) unless given. Each
    network is measured in ``passes`` passes (:func:`measure_in_passes`); its latency is the
    median of the passes' medians. ``archs`` (kind, architecture) pairs are measured instead
    of ``n`` sampled ones (:func:`sample_archs`). With ``drift`` and a table measured in
    context, the drift checks (:func:`drift_checks`) run before each pass and after the last.
    """
    if (n if archs is None else len(archs)) < 4:
        raise ArchtoolsError(f"need at least 4 architectures, got {n}", where="--n")
    if passes < 1:
        raise ArchtoolsError(f"need at least one pass, got {passes}", where="--passes")
    pm = PartModels(height, width, keypoints, seed)
    if table is None:
        table = build_table(height, width, keypoints, "onnxruntime", threads,
                            replace(TABLE_PROTOCOL, clock=protocol.clock), models=pm,
                            progress=progress)  # fmt: skip
    table.check_resolution(height, width, keypoints)
    here = machine_info("onnxruntime", threads)
    table.check_machine(here)
    res = Correlation(height, width, keypoints, here, protocol,
                      table_seconds=table.extra.get("seconds"), load=_load())  # fmt: skip
    archs = sample_archs(n, height, width, keypoints, seed) if archs is None else archs
    x = np.random.default_rng(seed).standard_normal((1, 3, height, width)).astype(np.float32)

    def timing(a: Arch) -> Timing:
        sess = ort_session(pm.network(a).SerializeToString(), threads)
        return protocol.time(lambda: sess.run(None, {"image": x}))

    def step(done: int, total: int, i: int) -> None:
        if progress is not None:
            progress(done, total, archs[i][0])

    def check() -> None:
        f = drift_checks(table, lambda a: timing(a).median_ms) if drift else None
        if f is not None:
            res.checks.append(f)

    with torch_threads(threads):
        timed = measure_in_passes(len(archs), lambda i: timing(archs[i][1]), passes, step,
                                  between=check)  # fmt: skip
    for (kind, a), ts in zip(archs, timed, strict=True):
        med = statistics.median
        row: dict[str, Any] = {"kind": kind, "compact_id": a.compact_id(),
                               "measured_ms": med(t.median_ms for t in ts),
                               "p90_ms": med(t.p90_ms for t in ts),
                               "wall_ms": med(t.wall_median_ms for t in ts),
                               "cpu_ms": med(t.cpu_median_ms for t in ts),
                               "pass_ms": [t.median_ms for t in ts]}  # fmt: skip
        row.update(cost_columns(a, height, width, keypoints))
        row["table_ms"] = table.predict_ms(a)
        if len(res.checks) == passes + 1:  # the drift around each of its passes, averaged
            row["drift"] = statistics.fmean((res.checks[p] + res.checks[p + 1]) / 2
                                            for p in range(passes))  # fmt: skip
            row["table_ms_drift"] = row["table_ms"] * row["drift"]
        res.rows.append(row)
    res.load = f"{res.load} -> {_load()}"
    return res, table


def _load() -> str:
    return "load average " + load_line()


def scatter_png(res: Correlation) -> bytes:
    """Measured ms against the table's prediction and against fvcore GFLOPs."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    y = np.array([r["measured_ms"] for r in res.rows])
    kinds = np.array([r["kind"] for r in res.rows])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, key, label in ((axes[0], "table_ms", "latency table prediction (ms)"),
                           (axes[1], "flops.fvcore", "FLOPs (fvcore, GFLOPs)")):  # fmt: skip
        x = np.array([r[key] for r in res.rows], dtype=float)
        x = x / 1e9 if key.startswith("flops") else x
        for kind, mk in (("uniform", "o"), ("budget", "^")):
            m = kinds == kind
            ax.scatter(x[m], y[m], s=14, marker=mk, label=kind, alpha=0.7)
        if key == "table_ms":
            lim = [0, max(x.max(), y.max()) * 1.05]
            ax.plot(lim, lim, "k-", lw=0.8, label="y = x")
            ax.plot(lim, [v * 1.1 for v in lim], "k:", lw=0.6, label="+-10 %")
            ax.plot(lim, [v * 0.9 for v in lim], "k:", lw=0.6)
        ax.set_xlabel(label)
        ax.set_ylabel(f"measured ({res.protocol.clock} clock, median, ms)")
        ax.legend(fontsize=8)
    fig.suptitle(f"{res.height}x{res.width}, onnxruntime, 1 thread: {machine_line(res.machine)}",
                 fontsize=8)  # fmt: skip
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def _context_line(table: Any) -> str:
    """How the table's entries were measured: alone, or in context (``--in-context``)."""
    ctx = table.extra.get("in_context")
    if not isinstance(ctx, dict):
        return "; each part timed alone"
    return (f"; entries measured in context (`--in-context {ctx['networks']}`: {ctx['keys_seen']}"
            f" of {ctx['keys']} keys inside {ctx['networks']} networks drawn with seed "
            f"{ctx['seed']}, kernel-to-latency scale {ctx['scale']}, the other keys x "
            f"{ctx['unseen_factor']}; {ctx['seconds']} s more)")  # fmt: skip


def _repeat_lines(rep: dict[str, Any] | None, n: int) -> list[str]:
    """The measurement's own spread: the ceiling of any predictor's share within +-10 %."""
    if rep is None:
        return ["- measured in one pass: the measurement's own spread is not known (`--passes`)"]
    q = rep["quantiles"]
    return [
        f"- the measurement itself: each network measured in {rep['passes']} passes (the "
        f"second in reverse order); pass 2 within +-10 % of pass 1 for **{rep['within_10pct']} "
        f"of {n}** (median |difference| {rep['median_abs']:.1%}; 5 % {q[5]:+.1%}, median "
        f"{q[50]:+.1%}, 95 % {q[95]:+.1%}). A perfect predictor, judged against one pass, would "
        "reach about that share: below 90 the machine's drift, not the table, sets the limit",
    ]


def _drift_lines(drift: dict[str, Any] | None, n: int) -> list[str]:
    """The prediction against the machine's speed now (the table's own networks re-measured)."""
    if drift is None:
        return ["- the machine's drift since the table was built: not checked (a table measured "
                "in context records the networks to re-measure)"]  # fmt: skip
    q = drift["error_quantiles"]
    factors = ", ".join(f"x{f:.2f}" for f in drift["checks"])
    return [
        f"- the machine's drift since the table was built: the table's own in-context networks "
        f"(up to {DRIFT_REFERENCES}), re-measured before each pass and after the last, ran at "
        f"{factors} of their latency then (median of now / then); the table's prediction times "
        f"that factor is within +-10 % for **{drift['within_10pct']} of {n}** (error 5 % "
        f"{q[5]:+.1%}, median {q[50]:+.1%}, 95 % {q[95]:+.1%})",
    ]


def _calibration_lines(cal: dict[str, Any] | None) -> list[str]:
    if cal is None:
        return []
    q = cal["error_quantiles"]
    lines = [
        f"- with one scale factor fitted on {cal['n_fit']} random architectures (measured / "
        f"table, median: {cal['scale']:.2f}), {cal['within_10pct']} of the {cal['held_out']} "
        f"held out are within +-10 % (error 5 % {q[5]:+.1%}, median {q[50]:+.1%}, 95 % "
        f"{q[95]:+.1%})",
    ]
    if "affine" in cal:
        a = cal["affine"]
        qa = a["error_quantiles"]
        lines.append(
            f"- with an affine fit on the same architectures (measured = {a['offset_ms']:.3f} ms "
            f"+ {a['slope']:.3f} x table), {a['within_10pct']} of the {cal['held_out']} held out "
            f"are within +-10 % (error 5 % {qa[5]:+.1%}, median {qa[50]:+.1%}, 95 % "
            f"{qa[95]:+.1%})"
        )
    return lines


def report_markdown(res: Correlation, png_name: str, table: LatencyTable) -> str:
    """The report page."""
    d = res.as_dict()
    e = res.errors()
    kinds = np.array([r["kind"] for r in res.rows])
    lines = [
        "# Latency on this CPU: FLOPs dialects, params and a latency table against measured ms",
        "",
        "Generated by `archtools latency correlate` (archtools.deploy.correlate).",
        "",
        f"- machine: {machine_line(res.machine)}",
        f"- while measuring: {res.load} (1-, 5- and 15-minute load averages on "
        f"{os.cpu_count()} CPUs, the start -> the end)",
        f"- resolution {res.height}x{res.width}, K = {res.keypoints}, batch 1, ONNX Runtime, "
        f"1 intra-op thread; {res.protocol.clock} clock; per architecture "
        f"{res.protocol.warmup} warm-up runs then {res.protocol.min_runs}-"
        f"{res.protocol.max_runs} runs within {res.protocol.max_seconds} s, median; "
        f"{len(res.rows[0].get('pass_ms', [0])) if res.rows else 1} pass(es), the median of "
        "the passes' medians",
        f"- architectures: {d['n']} ({sum(r['kind'] == 'uniform' for r in res.rows)} uniform "
        f"over the space, the rest uniform under the paper's 5 and 10 GFLOPs budgets scaled by "
        "pixel count)",
        f"- latency table: {len(table.entries)} entries, built in "
        f"{table.extra.get('seconds', '?')} s on the same machine{_context_line(table)}",
        "",
        "## Rank correlation with measured latency",
        "",
        "| predictor | Spearman | Kendall | Spearman (uniform) | Spearman (budget) |",
        "|---|---|---|---|---|",
    ]
    for s in res.stats():
        lines.append(
            f"| {s['predictor']} | {s['spearman']:.3f} | {s['kendall']:.3f} | "
            f"{s.get('spearman_uniform', float('nan')):.3f} | "
            f"{s.get('spearman_budget', float('nan')):.3f} |"
        )
    q = d["error_quantiles"]
    lines += [
        "",
        "## The table's prediction",
        "",
        f"- within +-10 %: **{d['within_10pct']} of {d['n']}** (goal: 90 of 100)",
        f"- error (predicted - measured) / measured: 5 % {q[5]:+.1%}, 25 % {q[25]:+.1%}, "
        f"median {q[50]:+.1%}, 75 % {q[75]:+.1%}, 95 % {q[95]:+.1%}",
        f"- median error of the uniform samples {np.median(e[kinds == 'uniform']):+.1%}, of the "
        f"budgeted ones {np.median(e[kinds == 'budget']):+.1%}",
        f"- each run timed on both clocks: median wall / cpu time per architecture "
        f"{d['wall_over_cpu']:.2f} (the time the thread waited, preempted, on the loaded machine)",
        *_repeat_lines(d["repeatability"], d["n"]),
        *_drift_lines(d["drift"], d["n"]),
        *_calibration_lines(d["calibration"]),
        "",
        f"![measured against predicted]({png_name})",
        "",
    ]
    adds = table.extra.get("additivity", [])
    if adds:
        lines += ["## Are candidates in one layer additive?", "",
                  "| layer | candidates | measured together (ms) | table sum (ms) | error |",
                  "|---|---|---|---|---|"]  # fmt: skip
        for a in adds:
            err = "n/a" if a["error"] is None else f"{a['error']:+.1%}"
            lines.append(f"| {a['layer']} | {'+'.join(a['candidates'])} | {a['measured_ms']:.4f} "
                         f"| {a['predicted_ms']:.4f} | {err} |")  # fmt: skip
        lines.append("")
    return "\n".join(lines)


def write_report(res: Correlation, table: LatencyTable, path: str) -> list[str]:
    """Write ``path`` (Markdown), the scatter PNG, the rows' JSON and the table beside it."""
    base, _ = os.path.splitext(path)
    ensure_dir(os.path.dirname(path) or ".")
    png, js = base + ".png", base + ".json"
    atomic_write_bytes(png, scatter_png(res))
    atomic_write_text(js, json.dumps(res.as_dict(), indent=1) + "\n")
    lut = base + "-table.json"
    table.save(lut)
    atomic_write_text(path, report_markdown(res, os.path.basename(png), table))
    return [path, png, js, lut]
