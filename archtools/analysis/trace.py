"""A gate trace as one object: the tidy tables, dense per-step arrays, and what the run says.

:func:`read_trace` reads a run directory (only ``gates.*`` is required; ``scalars.*``, a config
and ``final_spec.json`` are used when present) into a :class:`Trace`. Beside the tidy long
table it holds dense arrays, one row per logged step, which every metric reads:
``weights`` (steps, 16, 19), ``fusion`` (steps, 4), ``alphas``, ``fusion_alphas`` (same
shapes), ``eps`` and ``epochs`` (steps,). Duplicate (step, gate) rows (a resumed run
re-logging steps) keep the last one; a last step with fewer gates than the others (the run was
cut off while logging it) is dropped and reported as :class:`TraceDamage`.

Example:
    >>> from archtools.analysis.synth import synth_frames
    >>> g, s = synth_frames(steps=40, height=64, width=64, seed=0)
    >>> t = Trace.from_frames(g, s, resolution=(64, 64))
    >>> t.weights.shape, t.fusion.shape, t.gate, t.n_rows == 40 * (16 * 19 + 4)
    ((40, 16, 19), (40, 4), 'polarized', True)
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from archtools.analysis.runinfo import RunInfo, run_info
from archtools.analysis.tracefile import (
    GATE_LABELS,
    TraceDamage,
    find_file,
    read_gates,
    read_scalars,
)
from archtools.errors import ArchtoolsError
from archtools.flops import SpaceCosts, space_costs
from archtools.space.candidates import NUM_CANDIDATES, NUM_FUSIONS
from archtools.space.macro import NUM_LAYERS

NUM_GATES = NUM_LAYERS * NUM_CANDIDATES + NUM_FUSIONS
"""Gates per step: 16 x 19 candidate gates and the 4 fusion weights (308)."""
SOFTMAX_TOLERANCE = 1e-3
"""Per-layer weights summing to 1 within this at every step mark a softmax (DARTS) trace."""


def _gate_lut() -> np.ndarray:
    lut = np.full((NUM_LAYERS + 1, len(GATE_LABELS)), -1, dtype=np.int16)
    for layer in range(NUM_LAYERS):
        lut[layer, :NUM_CANDIDATES] = layer * NUM_CANDIDATES + np.arange(NUM_CANDIDATES)
    lut[NUM_LAYERS, NUM_CANDIDATES:] = NUM_LAYERS * NUM_CANDIDATES + np.arange(NUM_FUSIONS)
    return lut


_GATE_LUT = _gate_lut()


def gate_columns(df: pd.DataFrame) -> np.ndarray:
    """Dense gate index (0..307) of every row: ``layer * 19 + candidate``, the fusions last."""
    flat = _GATE_LUT.reshape(-1)
    return flat[
        df["layer"].to_numpy().astype(np.intp) * len(GATE_LABELS)
        + df["candidate"].cat.codes.to_numpy()
    ]


@dataclass
class _Dense:
    steps: np.ndarray
    epochs: np.ndarray
    eps: np.ndarray
    weight: np.ndarray  # (n, 308)
    alpha: np.ndarray
    notes: list[str]
    damage: list[TraceDamage]
    held: np.ndarray  # (308,) bool: the gate was logged at least once


def _regular(step: np.ndarray, col: np.ndarray) -> int:
    """Gates per step when every step logs the same gates in the same order (else 0)."""
    if not len(step):
        return 0
    g = int(np.searchsorted(step, step[0], side="right"))
    n, rem = divmod(len(step), g)
    if rem or len(np.unique(col[:g])) != g:
        return 0
    st = step.reshape(n, g)
    if not (np.all(st == st[:, :1]) and np.all(st[1:, 0] > st[:-1, 0])):
        return 0
    return g if bool(np.all(col.reshape(n, g) == col[:g])) else 0


def _densify_regular(df: pd.DataFrame, col: np.ndarray, g: int) -> _Dense:
    """The common case, without scatter: one reshape per column."""
    n = len(df) // g
    pattern = col[:g]
    weight = np.zeros((n, NUM_GATES), dtype=np.float32)
    alpha = np.zeros((n, NUM_GATES), dtype=np.float32)
    weight[:, pattern] = df["weight"].to_numpy().reshape(n, g)
    alpha[:, pattern] = df["alpha"].to_numpy().reshape(n, g)
    notes = []
    if g < NUM_GATES:
        notes.append(f"{NUM_GATES - g} gate(s) never logged: their weight is taken as 0")
    if not np.isfinite(weight).all():
        notes.append("some weights are not finite: carried over from the step before")
        logged = np.zeros(NUM_GATES, bool)
        logged[pattern] = True
        bad = ~np.isfinite(weight)
        weight[bad] = np.nan
        _fill(weight, logged)
    rows = np.arange(n) * g
    held = np.zeros(NUM_GATES, bool)
    held[pattern] = True
    return _Dense(
        df["step"].to_numpy()[rows].astype(np.int64),
        df["epoch"].to_numpy()[rows],
        df["eps"].to_numpy()[rows],
        weight,
        alpha,
        notes,
        [],
        held,
    )


def _densify(df: pd.DataFrame, source: str) -> _Dense:
    step = df["step"].to_numpy()
    col = gate_columns(df)
    g = _regular(step, col)
    if g:
        return _densify_regular(df, col, g)
    if len(step) > 1 and bool(np.all(step[1:] >= step[:-1])):
        starts = np.flatnonzero(step[1:] != step[:-1]) + 1
        inv = np.zeros(len(step), dtype=np.int64)
        inv[starts] = 1
        np.cumsum(inv, out=inv)
        steps = step[np.r_[0, starts]].astype(np.int64)
    else:
        uniq, inv = np.unique(step, return_inverse=True)
        steps = uniq.astype(np.int64)
    n = len(steps)
    cell = inv * NUM_GATES + col
    counts = np.bincount(cell, minlength=n * NUM_GATES).reshape(n, NUM_GATES)
    notes: list[str] = []
    damage: list[TraceDamage] = []
    if (counts > 1).any():
        notes.append(
            f"{int((counts > 1).sum())} (step, gate) pair(s) logged more than once "
            "(a resumed run?): the last row of each kept"
        )
    per_step = (counts > 0).sum(axis=1)
    logged = counts.sum(axis=0) > 0
    full = int(logged.sum())
    keep = n
    if n > 1 and per_step[-1] < full:
        damage.append(
            TraceDamage(
                source,
                int(counts[-1].sum()),
                (int(steps[-1]),),
                None,
                f"incomplete last step: {int(per_step[-1])} of {full} gates",
            )
        )
        keep = n - 1
    weight = np.full((n, NUM_GATES), np.nan, dtype=np.float32)
    alpha = np.full((n, NUM_GATES), np.nan, dtype=np.float32)
    epochs = np.zeros(n, dtype=np.int32)
    eps = np.zeros(n, dtype=np.float32)
    # fancy assignment in row order: where a cell repeats, the later row lands last
    weight.reshape(-1)[cell] = df["weight"].to_numpy()
    alpha.reshape(-1)[cell] = df["alpha"].to_numpy()
    epochs[inv] = df["epoch"].to_numpy()
    eps[inv] = df["eps"].to_numpy()
    weight, alpha, epochs, eps, steps = (
        weight[:keep],
        alpha[:keep],
        epochs[:keep],
        eps[:keep],
        steps[:keep],
    )
    if np.any(~logged):
        notes.append(f"{int((~logged).sum())} gate(s) never logged: their weight is taken as 0")
    if (per_step[:keep] < full).any() or not np.isfinite(weight[:, logged]).all():
        notes.append(
            "some steps miss some gates: those weights are carried over from the step before"
        )
    _fill(weight, logged)
    _fill(alpha, logged)
    return _Dense(steps, epochs, eps, weight, alpha, notes, damage, logged)


def _fill(a: np.ndarray, logged: np.ndarray) -> None:
    """Forward-fill NaN along steps (in place); never-logged gates become 0."""
    a[:, ~logged] = 0.0
    bad = np.isnan(a)
    if not bad.any():
        return
    idx = np.where(~bad, np.arange(a.shape[0])[:, None], 0)
    np.maximum.accumulate(idx, axis=0, out=idx)
    a[:] = a[idx, np.arange(a.shape[1])[None, :]]
    np.nan_to_num(a, copy=False, nan=0.0)


@dataclass
class Trace:
    """A gate trace with dense per-step views and its run info.

    Attributes:
        gates: the tidy long table (SPEC section 8 columns; candidate categorical).
        scalars: the scalar log (None when the run has none).
        info: resolution, K, budget, gate kind and their sources.
        damage: what could not be read, one :class:`TraceDamage` per fault.
        steps: (n,) int64 logged steps, increasing.
        epochs, eps: (n,) per step.
        weights, alphas: (n, 16, 19) float32, candidate weight and raw alpha.
        fusion, fusion_alphas: (n, 4) float32, fusion probability and raw alpha.
        notes: remarks on the data (defaults used, duplicates, gaps).
        held, fusion_held: (16, 19) and (4,) bool, the gates the trace logs (a restricted
            supernet logs only those it holds; the others weigh 0 and are never selected).
    """

    gates: pd.DataFrame
    scalars: pd.DataFrame | None
    info: RunInfo
    damage: list[TraceDamage]
    steps: np.ndarray
    epochs: np.ndarray
    eps: np.ndarray
    weights: np.ndarray
    alphas: np.ndarray
    fusion: np.ndarray
    fusion_alphas: np.ndarray
    notes: list[str] = field(default_factory=list)
    held: np.ndarray = field(default_factory=lambda: np.ones((NUM_LAYERS, NUM_CANDIDATES), bool))
    fusion_held: np.ndarray = field(default_factory=lambda: np.ones(NUM_FUSIONS, bool))

    @classmethod
    def from_frames(
        cls,
        gates: pd.DataFrame,
        scalars: pd.DataFrame | None = None,
        info: RunInfo | None = None,
        damage: list[TraceDamage] | None = None,
        source: str = "<memory>",
        *,
        resolution: tuple[int, int] | None = None,
        keypoints: int | None = None,
        budget_gflops: float | None = None,
    ) -> Trace:
        """Build a trace from tidy frames (e.g. :func:`~archtools.analysis.synth.synth_frames`).

        Without ``info``, the run info is made from ``resolution``, ``keypoints`` and
        ``budget_gflops`` (defaults as for a run directory with no config).
        """
        if info is None:
            info = run_info(
                None,
                resolution=resolution,
                keypoints=keypoints,
                budget_gflops=budget_gflops,
                scalars=scalars,
            )
        d = _densify(gates, source)
        for x in d.damage:
            warnings.warn(x, stacklevel=2)
        k = NUM_LAYERS * NUM_CANDIDATES
        t = cls(
            gates,
            scalars,
            info,
            list(damage or []) + d.damage,
            d.steps,
            d.epochs,
            d.eps,
            d.weight[:, :k].reshape(-1, NUM_LAYERS, NUM_CANDIDATES),
            d.alpha[:, :k].reshape(-1, NUM_LAYERS, NUM_CANDIDATES),
            d.weight[:, k:],
            d.alpha[:, k:],
            list(info.notes) + d.notes,
            d.held[:k].reshape(NUM_LAYERS, NUM_CANDIDATES),
            d.held[k:],
        )
        if info.gate == "unknown":
            info.gate, info.gate_source = detect_gate(t.weights)
        return t

    @property
    def n_steps(self) -> int:
        """Number of logged steps."""
        return len(self.steps)

    @property
    def n_rows(self) -> int:
        """Rows of the long table."""
        return len(self.gates)

    @property
    def gate(self) -> str:
        """Gate kind (polarized, softmax, sigmoid)."""
        return self.info.gate

    @property
    def name(self) -> str:
        """A label: the run's name (its directory's), else ``trace``."""
        return self.info.name

    def costs(self) -> SpaceCosts:
        """The FLOPs/params table at the run's resolution and convention."""
        i = self.info
        return space_costs(i.height, i.width, i.keypoints, i.convention)

    def step_index(self, step: int | None) -> int:
        """Row of a logged step (None: the last); errors name the nearest logged steps."""
        if self.n_steps == 0:
            raise ArchtoolsError("trace has no complete step")
        if step is None:
            return self.n_steps - 1
        j = int(np.searchsorted(self.steps, step))
        if j < self.n_steps and self.steps[j] == step:
            return j
        near = sorted({int(self.steps[max(0, j - 1)]), int(self.steps[min(j, self.n_steps - 1)])})
        raise ArchtoolsError(
            f"step {step} not in the trace (logged {int(self.steps[0])}..{int(self.steps[-1])}; "
            f"nearest: {', '.join(map(str, near))})",
            where="--step",
        )


def detect_gate(weights: np.ndarray) -> tuple[str, str]:
    """(gate kind, how it was found) from the weights alone.

    Weights that sum to 1 per layer at every step are a softmax (DARTS); otherwise the gates
    are independent (polarized or scaled sigmoid, which read alike: both are discretised by a
    threshold).
    """
    if weights.size and bool(np.all(np.abs(weights.sum(axis=2) - 1.0) < SOFTMAX_TOLERANCE)):
        return "softmax", "detected: the weights of every layer sum to 1 at every step"
    return "polarized", "assumed: independent gates (weights do not sum to 1 per layer)"


def read_trace(
    path: str | os.PathLike[str],
    *,
    resolution: tuple[int, int] | None = None,
    keypoints: int | None = None,
    budget_gflops: float | None = None,
    convention: str | None = None,
) -> Trace:
    """Read a run directory (or a ``gates.*`` file) into a :class:`Trace`.

    Args:
        path: the run directory, or its gates file.
        resolution: (height, width) overriding the run's (the CLI's ``--resolution``).
        keypoints: K overriding the run's.
        budget_gflops: a budget overriding the run's.
        convention: the FLOPs convention (default: the config's, else fvcore).

    Returns:
        The trace; damage is in ``trace.damage`` (and issued as warnings), defaults in
        ``trace.notes``.

    Raises:
        ArchtoolsError: no gates file, missing columns, or nothing readable.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():  # a file (read_gates refuses a FIFO or a device)
        gates_path, run_dir = p, p.parent
    elif p.is_dir():
        run_dir = p
        found = find_file(p, "gates")
        if found is None:
            raise ArchtoolsError("not a run directory: no gates.parquet or gates.csv", where=str(p))
        gates_path = found
    else:
        raise ArchtoolsError("run directory not found", where=str(p))
    gates, damage = read_gates(gates_path)
    scalars_path = find_file(run_dir, "scalars")
    scalars = None
    notes = []
    if scalars_path is not None:
        scalars, dmg = read_scalars(scalars_path)
        damage += dmg
    else:
        notes.append(
            "no scalars.csv or scalars.parquet: the logged expected FLOPs and losses are unknown"
        )
    info = run_info(
        run_dir,
        resolution=resolution,
        keypoints=keypoints,
        budget_gflops=budget_gflops,
        scalars=scalars,
        convention=convention,
    )
    info.notes += notes
    return Trace.from_frames(gates, scalars, info, damage, source=str(gates_path))
