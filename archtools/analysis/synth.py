"""A synthetic but realistic gate trace in SPEC section 8's format: tests, notebooks, benchmarks.

:func:`synth_frames` simulates a FLOPs-aware gated search without a network: every candidate
gate has a hidden utility, the task pulls useful gates up, the hinge
``lambda * ReLU(FLOPs_expected - budget)`` (paper eq. 3, FLOPs from :mod:`archtools.flops`)
pushes expensive ones down while the expected FLOPs exceed the budget, and noisy gradients make
gates near the edge flip. The architecture parameters follow AdamW with a cosine learning
rate, the gate's epsilon decays geometrically along the polarized gate's default schedule (0.1
to 1e-3, for every gate kind), lambda rises linearly from 0.1 to 1 (paper defaults, SPEC
section 9). So the gates polarise toward 0 and 1, the expected FLOPs
fall to the budget and hover there, and a few gates cross the threshold more than once.
The fusion is a softmax over 4 logits (its logged weight is the probability).

``gate`` picks the gate function: ``polarized`` (``a^2 / (a^2 + eps)``), ``softmax`` (DARTS,
per layer) or ``sigmoid`` (DNAL, ``sigmoid(a / eps)``); the formulas and their gradients are
the numpy references of :data:`archtools.space.selection.GATE_RULES`, the ones the trainer's
torch gates are tested against.

Example:
    >>> g, s = synth_frames(steps=30, height=64, width=64, seed=1)
    >>> list(g.columns), len(g) == 30 * 308
    (['step', 'epoch', 'layer', 'candidate', 'alpha', 'weight', 'eps'], True)
    >>> list(s.columns)[:4]
    ['step', 'epoch', 'loss_task', 'loss_flops']
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from archtools.analysis.tracefile import GATE_DTYPE
from archtools.flops import GFLOP
from archtools.traceformat import SCALAR_COLUMNS

if TYPE_CHECKING:
    from archtools.analysis.trace import Trace
from archtools.errors import ArchtoolsError, unknown_name
from archtools.flops import space_costs
from archtools.io import atomic_open, atomic_write_text
from archtools.space.candidates import NUM_CANDIDATES, NUM_FUSIONS
from archtools.space.macro import FUSION_LAYER_INDEX, NUM_LAYERS
from archtools.space.selection import GATE_RULES, softmax_weights

DEFAULT_BUDGET_SHARE: Final = 0.45
"""Default budget: this share of the expected FLOPs at the initial gates (polarized gates at
512 x 512: about 10 of 22 GFLOPs, the paper's budget A)."""
EPS_START, EPS_END = GATE_RULES["polarized"].default_eps
"""The eps schedule of the simulator, whatever the gate (the paper's polarized gates)."""

Array = np.ndarray

INITIAL_ALPHA: Final[dict[str, float]] = {"polarized": 1.0, "softmax": 0.0, "sigmoid": 0.05}
"""The initial alpha of the simulator per gate kind (one entry per kind of ``GATE_RULES``)."""


def default_budget(gate: str, height: int, width: int, keypoints: int = 9) -> float:
    """The default budget (GFLOPs, 3 digits): 45 % of the expected FLOPs at the initial gates.

    Example:
        >>> default_budget("polarized", 512, 512)
        10.1
    """
    sc = space_costs(height, width, keypoints)
    a0 = np.full(sc.candidate_flops.shape, INITIAL_ALPHA[gate])
    w = GATE_RULES[gate].weights(a0, None, EPS_START)
    e = (w * sc.candidate_flops).sum() + sc.fusion_flops.mean() + sc.fixed_flops
    return float(f"{DEFAULT_BUDGET_SHARE * e / GFLOP:.3g}")


class _AdamW:
    def __init__(self, shape: tuple[int, ...], wd: float = 1e-3) -> None:
        self.m, self.v, self.t, self.wd = np.zeros(shape), np.zeros(shape), 0, wd

    def step(self, p: Array, grad: Array, lr: float) -> None:
        self.t += 1
        self.m = 0.9 * self.m + 0.1 * grad
        self.v = 0.999 * self.v + 0.001 * grad * grad
        mh = self.m / (1 - 0.9**self.t)
        vh = self.v / (1 - 0.999**self.t)
        p -= lr * (mh / (np.sqrt(vh) + 1e-8) + self.wd * p)


def synth_frames(
    steps: int = 600,
    *,
    height: int = 512,
    width: int = 512,
    keypoints: int = 9,
    budget_gflops: float | None = None,
    gate: str = "polarized",
    seed: int = 0,
    log_every: int = 1,
    noise: float = 0.6,
    steps_per_epoch: int | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Simulate a search and return its (gates, scalars) tables in SPEC section 8's format.

    Args:
        steps: optimiser steps.
        height, width, keypoints: the input the FLOPs are computed at.
        budget_gflops: the FLOPs budget (default: :func:`default_budget`).
        gate: ``polarized``, ``softmax`` or ``sigmoid``.
        seed: random seed (the trace is a pure function of the arguments).
        log_every: log every n-th step (and the last).
        noise: gradient noise (relative); more noise, more flips.
        steps_per_epoch: steps per epoch (default: a twentieth of the steps).

    Returns:
        The long gate table (``candidate`` categorical) and the scalar log (one row per logged
        step, with ``lr_arch`` and ``lr_weights``).
    """
    if gate not in GATE_RULES:
        raise unknown_name("gate", gate, GATE_RULES)
    if steps < 1 or log_every < 1:
        raise ArchtoolsError(f"steps and log_every must be >= 1, got {steps}, {log_every}")
    rng = np.random.default_rng(seed)
    sc = space_costs(height, width, keypoints)
    cf = sc.candidate_flops / GFLOP
    ff = sc.fusion_flops / GFLOP
    fixed = sc.fixed_flops / GFLOP
    rule, fusion_rule = GATE_RULES[gate], GATE_RULES["softmax"]
    a0 = INITIAL_ALPHA[gate]
    cost = cf / cf.mean()
    fcost = ff / max(ff.mean(), 1e-12)
    # hidden utilities: a few useful candidates per layer, most of them not
    util = rng.normal(0.1, 1.0, (NUM_LAYERS, NUM_CANDIDATES))
    util[np.arange(NUM_LAYERS), rng.integers(0, NUM_CANDIDATES, NUM_LAYERS)] += 2.0
    futil = rng.normal(0.0, 1.0, NUM_FUSIONS)
    alpha = np.full((NUM_LAYERS, NUM_CANDIDATES), a0) + rng.normal(
        0, 0.01, (NUM_LAYERS, NUM_CANDIDATES)
    )
    beta = np.zeros(NUM_FUSIONS)
    budget = (
        default_budget(gate, height, width, keypoints) if budget_gflops is None else budget_gflops
    )
    opt_a, opt_b = _AdamW(alpha.shape), _AdamW(beta.shape)
    lr0 = float(np.clip(6.0 / steps, 1e-3, 0.2))
    spe = steps_per_epoch or max(1, steps // 20)
    logged = sorted(set(range(0, steps, log_every)) | {steps - 1})
    n = len(logged)
    rec_w = np.empty((n, NUM_LAYERS * NUM_CANDIDATES + NUM_FUSIONS), np.float32)
    rec_a = np.empty_like(rec_w)
    sca = np.empty((n, 8))
    j = 0
    for t in range(steps):
        frac = t / max(1, steps - 1)
        eps = EPS_START * (EPS_END / EPS_START) ** frac
        lam = 0.1 + 0.9 * frac
        lr = 1e-2 * lr0 + 0.5 * (lr0 - 1e-2 * lr0) * (1 + math.cos(math.pi * frac))
        w = rule.weights(alpha, None, eps)
        p = softmax_weights(beta, None, 1.0)
        expected = float((w * cf).sum() + (p * ff).sum() + fixed)
        over = expected > budget
        g = -0.25 * util + (lam * cost if over else 0.0)
        g = g + noise * rng.normal(0, 1, g.shape) * (0.3 + np.abs(g))
        gb = (
            -0.25 * futil + (lam * fcost if over else 0.0) + noise * rng.normal(0, 0.5, NUM_FUSIONS)
        )
        if j < n and logged[j] == t:
            rec_w[j, : NUM_LAYERS * NUM_CANDIDATES] = w.reshape(-1)
            rec_w[j, NUM_LAYERS * NUM_CANDIDATES :] = p
            rec_a[j, : NUM_LAYERS * NUM_CANDIDATES] = alpha.reshape(-1)
            rec_a[j, NUM_LAYERS * NUM_CANDIDATES :] = beta
            task = 1.2 * math.exp(-3 * frac) + 0.35 - 0.02 * float((util * w).sum()) / NUM_LAYERS
            sca[j] = (
                t,
                t // spe,
                task + 0.02 * rng.normal(),
                lam * max(0.0, expected - budget),
                lam,
                eps,
                expected,
                lr,
            )
            j += 1
        opt_a.step(alpha, rule.vjp(alpha, w, None, eps, g), lr)
        opt_b.step(beta, fusion_rule.vjp(beta, p, None, 1.0, gb), lr)
    return _long_table(
        np.array(logged), sca[:, 1].astype(np.int64), sca[:, 5], rec_w, rec_a
    ), _scalar_table(sca)


def _long_table(steps: Array, epochs: Array, eps: Array, w: Array, a: Array) -> pd.DataFrame:
    n, g = w.shape
    layer = np.r_[
        np.repeat(np.arange(NUM_LAYERS), NUM_CANDIDATES), np.full(NUM_FUSIONS, FUSION_LAYER_INDEX)
    ].astype(np.int8)
    codes = np.r_[
        np.tile(np.arange(NUM_CANDIDATES), NUM_LAYERS), NUM_CANDIDATES + np.arange(NUM_FUSIONS)
    ].astype(np.int8)
    return pd.DataFrame(
        {
            "step": np.repeat(steps.astype(np.int32), g),
            "epoch": np.repeat(epochs.astype(np.int32), g),
            "layer": np.tile(layer, n),
            "candidate": pd.Categorical.from_codes(np.tile(codes, n), dtype=GATE_DTYPE),
            "alpha": a.reshape(-1),
            "weight": w.reshape(-1),
            "eps": np.repeat(eps.astype(np.float32), g),
        }
    )


def frames_from_arrays(
    weights: Array,
    fusion: Array,
    *,
    steps: Array | None = None,
    alphas: Array | None = None,
    fusion_alphas: Array | None = None,
    eps: float = EPS_START,
) -> pd.DataFrame:
    """The long gate table of given weights: (n, 16, 19) candidates and (n, 4) fusion.

    For hand-made traces (tests, examples). Steps default to 0..n-1, epochs to 0, alphas to
    the weights, eps to ``eps``.

    Example:
        >>> w = np.full((2, 16, 19), 0.5); f = np.full((2, 4), 0.25)
        >>> df = frames_from_arrays(w, f)
        >>> len(df), int(df["step"].max())
        (616, 1)
    """
    w = np.asarray(weights, np.float32).reshape(len(weights), -1)
    f = np.asarray(fusion, np.float32).reshape(len(fusion), -1)
    n = len(w)
    a = w if alphas is None else np.asarray(alphas, np.float32).reshape(n, -1)
    fa = f if fusion_alphas is None else np.asarray(fusion_alphas, np.float32).reshape(n, -1)
    st = np.arange(n) if steps is None else np.asarray(steps)
    return _long_table(
        st,
        np.zeros(n, np.int64),
        np.full(n, eps),
        np.concatenate([w, f], 1),
        np.concatenate([a, fa], 1),
    )


def _scalar_table(sca: Array) -> pd.DataFrame:
    df = pd.DataFrame(
        sca,
        columns=[*SCALAR_COLUMNS, "lr_arch"],
    )
    df["lr_weights"] = 1e-3
    return df.astype({"step": np.int32, "epoch": np.int32})


def write_table(
    df: pd.DataFrame, path: str | os.PathLike[str], row_group_size: int | None = None
) -> Path:
    """Write a trace table as CSV or Parquet by suffix, atomically (fast: pyarrow)."""
    p = Path(path)
    table = pa.Table.from_pandas(df, preserve_index=False)
    if p.suffix == ".parquet":
        with atomic_open(p, "wb") as fh:
            pq.write_table(table, fh, row_group_size=row_group_size)
    elif p.suffix == ".csv":
        cols = [
            pc.cast(c, pa.string()) if pa.types.is_dictionary(c.type) else c for c in table.columns
        ]
        table = pa.table(cols, names=table.column_names)
        with atomic_open(p, "wb") as fh:
            pacsv.write_csv(table, fh, pacsv.WriteOptions(quoting_style="needed"))
    else:
        raise ArchtoolsError(
            f"unknown table suffix {p.suffix!r} (expected .csv or .parquet)", where=str(p)
        )
    return p


def synth_trace(**kwargs: Any) -> Trace:
    """A synthetic :class:`~archtools.analysis.trace.Trace` in memory, its run info set as a
    config would set it (resolution, K, budget, gate); ``kwargs`` go to :func:`synth_frames`.

    Example:
        >>> t = synth_trace(steps=20, height=64, width=64, gate="softmax")
        >>> t.name, t.gate, t.info.gate_source, t.info.height
        ('synthetic', 'softmax', 'synthetic', 64)
    """
    from archtools.analysis.runinfo import run_info
    from archtools.analysis.trace import Trace

    gates, scalars = synth_frames(**kwargs)
    h, w = kwargs.get("height", 512), kwargs.get("width", 512)
    gate = kwargs.get("gate", "polarized")
    budget = kwargs.get("budget_gflops") or default_budget(gate, h, w, kwargs.get("keypoints", 9))
    info = run_info(
        None,
        resolution=(h, w),
        keypoints=kwargs.get("keypoints", 9),
        budget_gflops=budget,
        scalars=scalars,
    )
    info.gate, info.gate_source = gate, "synthetic"
    info.resolution_source = info.keypoints_source = info.budget_source = "synthetic"
    info.run_name = "synthetic"
    return Trace.from_frames(gates, scalars, info)


def synth_run(
    run_dir: str | os.PathLike[str],
    *,
    fmt: str = "csv",
    config: bool = True,
    **kwargs: Any,
) -> Path:
    """Write a synthetic run directory: ``gates.<fmt>``, ``scalars.<fmt>`` and ``config.json``.

    Args:
        run_dir: the directory (created).
        fmt: ``csv`` or ``parquet``.
        config: also write the resolved config (input, keypoints, budget, gate, seed); without
            it the directory holds only the trace, as a foreign trainer's might.
        **kwargs: passed to :func:`synth_frames`.

    Returns:
        The run directory.
    """
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    gates, scalars = synth_frames(**kwargs)
    write_table(gates, d / f"gates.{fmt}")
    write_table(scalars, d / f"scalars.{fmt}")
    if config:
        h, w = kwargs.get("height", 512), kwargs.get("width", 512)
        k = kwargs.get("keypoints", 9)
        budget = kwargs.get("budget_gflops") or default_budget(
            kwargs.get("gate", "polarized"), h, w, k
        )
        cfg = {
            "generator": "archtools.analysis.synth",
            "input": {"height": h, "width": w},
            "keypoints": k,
            "budget_gflops": budget,
            "gate": kwargs.get("gate", "polarized"),
            "seed": kwargs.get("seed", 0),
            "steps": kwargs.get("steps", 600),
        }
        atomic_write_text(d / "config.json", json.dumps(cfg, indent=2) + "\n")
    return d
