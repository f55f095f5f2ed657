"""An input of the analysis commands: a run directory or a spec file; the architecture of a run.

One rule for "the architecture of a run" (:func:`run_architecture`), shared by every command
that takes a run directory (``diff``, ``report``, ``graph``, ``plot arch``, ``flops``, ``train``,
``eval``, ``export``, ``latency measure``): the run's ``final_spec.json`` (the trainer's
architecture, fitted to the budget) when it has one; a step of its trace, thresholded and *not*
fitted, when ``step`` or ``threshold`` asks for one, or when the run has no final spec (a run
still going). The description returned says which, for the command to print. A spec file is
read as it is.

Example:
    >>> import tempfile, pathlib
    >>> from archtools.analysis.synth import synth_run
    >>> d = synth_run(pathlib.Path(tempfile.mkdtemp()) / "run", steps=30, height=64, width=64)
    >>> src = load_source(d)
    >>> src.kind, src.spec.input.height, src.trace.n_steps
    ('run', 64, 30)
    >>> print(run_architecture(d, step=10)[1])  # doctest: +ELLIPSIS
    run ...run: trace step 10, weight >= 0.5, not fitted to the budget (asked for with --step)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from archtools.analysis.discrete import DEFAULT_THRESHOLD, discretize
from archtools.analysis.runinfo import FINAL_SPEC_NAME
from archtools.analysis.trace import Trace, read_trace
from archtools.errors import ArchtoolsError
from archtools.flops import DEFAULT_CONVENTION
from archtools.spec import ArchSpec, load_spec


@dataclass
class Source:
    """One input: ``kind`` is ``run`` (with its trace) or ``spec``; ``description`` says which
    architecture of a run it is (:func:`run_architecture`)."""

    path: Path
    kind: str
    spec: ArchSpec
    trace: Trace | None = None
    description: str = ""

    @property
    def convention(self) -> str:
        """The FLOPs convention: the run's (its config's, else fvcore), fvcore for a spec."""
        return self.trace.info.convention if self.trace is not None else DEFAULT_CONVENTION

    @property
    def label(self) -> str:
        """The spec's name (a run's is ``<run>-step<S>``)."""
        return self.spec.name


def is_run(path: Path) -> bool:
    """True for a directory (a run directory holds the trace)."""
    return path.is_dir()


def _run_choice(
    p: Path,
    trace: Trace,
    step: int | None,
    threshold: float | None,
) -> tuple[ArchSpec, str]:
    final = p / FINAL_SPEC_NAME
    if step is None and threshold is None and final.is_file():
        spec = load_spec(final)
        fit = spec.meta.get("fit") or {}
        fitted = (
            f", fitted to the budget {fit['budget_gflops']:g} GFLOPs"
            if fit.get("budget_gflops") is not None
            else ""
        )
        return spec, f"run {p}: {FINAL_SPEC_NAME} (the trainer's architecture{fitted})"
    t = DEFAULT_THRESHOLD if threshold is None else threshold
    spec = discretize(trace, t, step)
    flags = [f for f, v in (("--step", step), ("--threshold", threshold)) if v is not None]
    why = f"asked for with {' and '.join(flags)}" if flags else f"the run has no {FINAL_SPEC_NAME}"
    rule = f"weight >= {t:g}" if spec.meta["mode"] == "threshold" else "argmax per layer"
    return spec, (
        f"run {p}: trace step {spec.meta['step']}, {rule}, not fitted to the budget ({why})"
    )


def run_architecture(
    path: str | os.PathLike[str],
    step: int | None = None,
    threshold: float | None = None,
    *,
    resolution: tuple[int, int] | None = None,
) -> tuple[ArchSpec, str]:
    """The architecture of a run directory (module docstring) or of a spec file, and what it is.

    Args:
        path: a run directory or a spec JSON file.
        step: a logged step of the trace instead of the final spec (unfitted).
        threshold: the keep threshold of a trace step (asking for one; default 0.5).
        resolution: (height, width) for a run that does not say its own.

    Returns:
        (spec, description): the description names the file or the trace step, and says
        whether it is fitted to the budget.

    Raises:
        ArchtoolsError: no such file or directory, an unreadable spec or trace, or ``step``
            or ``threshold`` given for a spec file.
    """
    p = Path(path)
    if not is_run(p) and p.exists() and (step is not None or threshold is not None):
        flag = "--step" if step is not None else "--threshold"
        raise ArchtoolsError(f"{flag} applies to a run directory, not a spec file", where=str(p))
    src = load_source(p, resolution=resolution, threshold=threshold, step=step)
    return src.spec, src.description


def load_source(
    path: str | os.PathLike[str],
    *,
    resolution: tuple[int, int] | None = None,
    threshold: float | None = None,
    step: int | None = None,
) -> Source:
    """Read a run directory (its architecture: :func:`run_architecture`) or a spec file.

    Args:
        path: a run directory or a spec JSON file.
        resolution: (height, width) for a run that does not say its own.
        threshold: a trace step's threshold (asks for the trace instead of the final spec).
        step: a trace step (asks for the trace instead of the final spec).

    ``step`` and ``threshold`` are ignored for a spec file (a report mixes both).
    """
    p = Path(path)
    if is_run(p):
        trace = read_trace(p, resolution=resolution)
        spec, what = _run_choice(p, trace, step, threshold)
        return Source(p, "run", spec, trace, what)
    if not p.exists():
        raise ArchtoolsError("no such run directory or spec file", where=str(p))
    return Source(p, "spec", load_spec(p), description=f"spec {p}")
