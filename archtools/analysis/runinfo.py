"""What a run directory says about its run, and the defaults used where it says nothing.

**An archtools run** (``run.json`` of format :data:`RUN_FORMAT`, written by ``archtools search``)
is read as the trainer writes it: the resolved ``config.yaml`` beside it gives ``height``,
``width``, ``keypoints``, ``budget_gflops``, ``gate`` and ``convention`` under exactly these
top-level keys; nothing is guessed or inferred (a missing or malformed file is an error naming
it).

**A foreign run directory** needs only the trace (SPEC section 8). When it also holds a config
(``config.json``, ``config.yaml`` or ``config.yml``) and ``final_spec.json``, they are used;
nothing else is required. A directory holding neither an archtools run nor a trace is refused.
Every value records where it came from, and a note says so whenever a default stood in:

* resolution and keypoints: the config, else ``final_spec.json``, else the given default (the
  CLI's ``--resolution``; a note says when the run overrules it), else the ``linemod`` preset
  (512 x 512, K = 9);
* FLOPs budget (GFLOPs): an explicit argument, else the config, else inferred from the scalar
  log (``loss_flops = lambda * ReLU(flops_expected - budget)``, paper eq. 3), else none;
* gate type (``polarized``, ``softmax`` (DARTS), ``sigmoid`` (DNAL)): the config, else detected
  from the weights by the caller (:mod:`archtools.analysis.trace`).

A foreign config's keys are looked up by name at any depth, the shallowest first:
``height``/``width`` (or ``input_height``/``input_width``, or ``resolution`` as ``"HxW"`` or
``[h, w]``),
``keypoints``/``num_keypoints``, ``budget_gflops``/``flops_budget_gflops``,
``gate``/``gate_type``, ``convention``/``flops_convention``.

Example:
    >>> find_key({"search": {"gate": "polarized"}, "data": {"input": {"height": 64}}}, ("height",))
    64
    >>> gate_kind("DARTS"), gate_kind("polarised")
    ('softmax', 'polarized')
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import pandas as pd

from archtools.errors import ArchtoolsError
from archtools.flops import DEFAULT_CONVENTION, get_convention
from archtools.io import read_text_file
from archtools.space.macro import DEFAULT_PRESET, check_resolution, get_preset, parse_resolution
from archtools.space.selection import gate_kind

CONFIG_NAMES: Final = ("config.json", "config.yaml", "config.yml")
FINAL_SPEC_NAME: Final = "final_spec.json"
RUN_NAME: Final = "run.json"
RUN_FORMAT: Final = "archtools.run/1"
"""The ``format`` of the ``run.json`` that ``archtools search`` and ``train`` write."""
OWN_CONFIG_NAME: Final = "config.yaml"
TRACE_NAMES: Final = ("gates.csv", "gates.parquet", "scalars.csv", "scalars.parquet")


def _walk(obj: Any, depth: int = 0) -> Iterator[tuple[int, str, Any]]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield depth, str(k), v
            yield from _walk(v, depth + 1)
    elif isinstance(obj, list):
        for v in obj:
            yield from _walk(v, depth + 1)


def find_key(config: dict[str, Any], names: tuple[str, ...]) -> Any:
    """The value of the shallowest key named one of ``names`` (None when absent)."""
    hits = [
        (d, names.index(k), v)
        for d, k, v in _walk(config)
        if k in names and v is not None and not isinstance(v, dict)
    ]
    return min(hits, key=lambda h: (h[0], h[1]))[2] if hits else None


@dataclass
class RunInfo:
    """Facts about a run and their sources.

    Attributes:
        run_dir: the directory (None for an in-memory trace).
        height, width, keypoints: input resolution and K; ``resolution_source`` and
            ``keypoints_source`` say whence.
        budget_gflops: the FLOPs budget in GFLOPs (None when unknown); ``budget_source``.
        gate: gate kind (polarized, softmax, sigmoid, unknown); ``gate_source``.
        convention: the FLOPs convention analysis uses.
        config: the raw config (empty when absent); ``config_path``.
        final_spec_path: the trainer's final spec, when present.
        notes: one line per default that stood in, or other remark.
        run_name: a label overriding the directory's name.
        summary: an archtools run's ``run.json`` (empty for a foreign trace).
    """

    run_dir: Path | None
    height: int
    width: int
    keypoints: int
    resolution_source: str
    keypoints_source: str = "argument"
    budget_gflops: float | None = None
    budget_source: str = "none"
    gate: str = "unknown"
    gate_source: str = "none"
    convention: str = DEFAULT_CONVENTION
    config: dict[str, Any] = field(default_factory=dict)
    config_path: Path | None = None
    final_spec_path: Path | None = None
    notes: list[str] = field(default_factory=list)
    run_name: str | None = None
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        """A label: ``run_name``, else the run directory's name, else ``trace``."""
        return self.run_name or (self.run_dir.name if self.run_dir else "trace")

    def as_dict(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return {
            "run_dir": str(self.run_dir) if self.run_dir else None,
            "input": {"height": self.height, "width": self.width},
            "keypoints": self.keypoints,
            "resolution_source": self.resolution_source,
            "keypoints_source": self.keypoints_source,
            "budget_gflops": self.budget_gflops,
            "budget_source": self.budget_source,
            "gate": self.gate,
            "gate_source": self.gate_source,
            "convention": self.convention,
            "config": str(self.config_path) if self.config_path else None,
            "final_spec": str(self.final_spec_path) if self.final_spec_path else None,
            "notes": list(self.notes),
        }


def load_config(path: Path) -> dict[str, Any]:
    """Read a JSON or YAML config into a dict (errors name the file)."""
    try:
        text = read_text_file(path, "config")
        if path.suffix == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ArchtoolsError(f"cannot read config: {exc}", where=str(path)) from None
    except Exception as exc:  # yaml.YAMLError, without importing yaml at module level
        raise ArchtoolsError(
            f"cannot parse config: {str(exc).splitlines()[0]}", where=str(path)
        ) from None
    if not isinstance(data, dict):
        raise ArchtoolsError("config must be a mapping at the top level", where=str(path))
    return data


def _config_resolution(cfg: dict[str, Any], where: str) -> tuple[int, int] | None:
    res = find_key(cfg, ("resolution", "input_size", "image_size"))
    h = find_key(cfg, ("height", "input_height"))
    w = find_key(cfg, ("width", "input_width"))
    if h is not None and w is not None:
        return check_resolution(h, w, where=where)
    if isinstance(res, str):
        return parse_resolution(res)
    if isinstance(res, list) and len(res) == 2:
        return check_resolution(res[0], res[1], where=where)
    if isinstance(res, int):
        return check_resolution(res, res, where=where)
    return None


def budget_from_scalars(scalars: pd.DataFrame | None) -> float | None:
    """Infer the budget (GFLOPs) from ``loss_flops = lambda * ReLU(flops_expected - budget)``.

    Both ``loss_flops`` with and without the ``lambda`` factor are tried over the steps where
    the hinge is active; the reading whose implied budget varies least wins. None when the
    hinge is never active (the budget then never bound, and cannot be seen).

    Example:
        >>> s = pd.DataFrame({"flops_expected": [12.0, 11.0, 9.0], "lambda": [0.5, 1.0, 1.0],
        ...                   "loss_flops": [1.0, 1.0, 0.0]})
        >>> budget_from_scalars(s)
        10.0
    """
    if scalars is None or not {"loss_flops", "flops_expected", "lambda"} <= set(scalars):
        return None
    act = scalars[(scalars["loss_flops"] > 0) & (scalars["lambda"] > 0)]
    if act.empty:
        return None
    fe, lf, lam = (act[c].to_numpy(np.float64) for c in ("flops_expected", "loss_flops", "lambda"))
    readings = [fe - lf / lam, fe - lf]
    best = min(readings, key=lambda b: float(np.std(b)))
    return float(round(float(np.median(best)), 6))


def _own_run(run_dir: Path) -> dict[str, Any] | None:
    """``run.json`` when it is an archtools run's (None for a foreign directory)."""
    p = run_dir / RUN_NAME
    if not p.exists():
        return None
    try:
        summary = json.loads(read_text_file(p, "run summary"))
    except ValueError as exc:
        raise ArchtoolsError(f"not a JSON run summary: {exc}", where=str(p)) from None
    if not isinstance(summary, dict) or summary.get("format") != RUN_FORMAT:
        return None
    return summary


def _own_info(
    run_dir: Path,
    summary: dict[str, Any],
    resolution: tuple[int, int] | None,
    budget_gflops: float | None,
    convention: str | None,
) -> RunInfo:
    """The run info of an archtools run: its ``config.yaml`` read key by key."""
    cfg_path = run_dir / OWN_CONFIG_NAME
    if not cfg_path.exists():
        raise ArchtoolsError(
            f"an archtools run ({RUN_NAME}) without its {OWN_CONFIG_NAME}", where=str(run_dir)
        )
    cfg = load_config(cfg_path)
    src = f"config ({OWN_CONFIG_NAME})"

    def need(key: str, kind: type | tuple[type, ...]) -> Any:
        v = cfg.get(key)
        if not isinstance(v, kind) or isinstance(v, bool):
            want = "a number" if isinstance(kind, tuple) else f"a {kind.__name__}"
            raise ArchtoolsError(f"key {key!r} missing or not {want}", where=str(cfg_path))
        return v

    hw = check_resolution(need("height", int), need("width", int), where=str(cfg_path))
    notes: list[str] = []
    if resolution is not None and tuple(resolution) != hw:
        notes.append(
            f"--resolution {resolution[0]}x{resolution[1]} not used: the run's {src} "
            f"says {hw[0]}x{hw[1]}"
        )
    gate, g_src = "unknown", "none"
    budget, b_src = budget_gflops, "argument" if budget_gflops is not None else "none"
    if summary.get("kind") == "search":
        gate, g_src = gate_kind(need("gate", str)), src
        if budget is None:
            budget, b_src = float(need("budget_gflops", (int, float))), src
    elif budget is None:
        notes.append(f"a {summary.get('kind')} run: it has no FLOPs budget")
    spec_path = run_dir / FINAL_SPEC_NAME
    conv = get_convention(convention or str(need("convention", str))).name
    return RunInfo(
        run_dir,
        hw[0],
        hw[1],
        int(need("keypoints", int)),
        src,
        src,
        budget,
        b_src,
        gate,
        g_src,
        conv,
        cfg,
        cfg_path,
        spec_path if spec_path.is_file() else None,
        notes,
        summary=summary,
    )


def run_info(
    run_dir: Path | None,
    *,
    resolution: tuple[int, int] | None = None,
    keypoints: int | None = None,
    budget_gflops: float | None = None,
    scalars: pd.DataFrame | None = None,
    convention: str | None = None,
) -> RunInfo:
    """Gather what the run directory says, filling the gaps with named defaults.

    Args:
        run_dir: the run directory (None for an in-memory trace).
        resolution: (height, width) for a run that does not say its own (``--resolution``).
        keypoints: K for a run that does not say its own.
        budget_gflops: a budget that overrides everything.
        scalars: the scalar log, to infer the budget from when nothing else gives it.
        convention: the FLOPs convention (default: the config's, else fvcore).

    Returns:
        The run info, with a note for every default used.

    Raises:
        ArchtoolsError: a directory holding neither an archtools run nor a trace; an archtools
            run whose ``run.json`` or ``config.yaml`` is missing or malformed.
    """
    if run_dir is not None:
        summary = _own_run(run_dir)
        if summary is not None:
            return _own_info(run_dir, summary, resolution, budget_gflops, convention)
        known = (*CONFIG_NAMES, FINAL_SPEC_NAME, *TRACE_NAMES)
        if not any((run_dir / n).exists() for n in known):
            raise ArchtoolsError(
                f"not a run directory: it holds neither an archtools run ({RUN_NAME} and "
                f"{OWN_CONFIG_NAME}) nor a gate trace (gates.csv or gates.parquet)",
                where=str(run_dir),
            )
    notes: list[str] = []
    cfg: dict[str, Any] = {}
    cfg_path = (
        next((run_dir / n for n in CONFIG_NAMES if (run_dir / n).exists()), None)
        if run_dir
        else None
    )
    if cfg_path is not None:
        cfg = load_config(cfg_path)
    spec_path = (
        run_dir / FINAL_SPEC_NAME if run_dir and (run_dir / FINAL_SPEC_NAME).is_file() else None
    )

    preset = get_preset(DEFAULT_PRESET)
    src = f"default ({preset.name} preset {preset.height}x{preset.width})"
    hw: tuple[int, int] = (preset.height, preset.width)
    k, k_src = preset.keypoints, f"default ({preset.name} preset K={preset.keypoints})"
    cfg_hw = _config_resolution(cfg, str(cfg_path)) if cfg else None
    cfg_k = find_key(cfg, ("keypoints", "num_keypoints", "n_keypoints")) if cfg else None
    spec = None
    if spec_path is not None:
        from archtools.spec import load_spec

        spec = load_spec(spec_path)
    if cfg_hw is not None:
        hw, src = cfg_hw, f"config ({cfg_path.name})"  # type: ignore[union-attr]
    elif spec is not None:
        hw, src = (spec.input.height, spec.input.width), FINAL_SPEC_NAME
    elif resolution is not None:
        hw, src = check_resolution(*resolution, where="resolution"), "--resolution"
    if resolution is not None and tuple(resolution) != hw:
        notes.append(
            f"--resolution {resolution[0]}x{resolution[1]} not used: the run's {src} "
            f"says {hw[0]}x{hw[1]}"
        )
    if isinstance(cfg_k, int) and not isinstance(cfg_k, bool) and cfg_k >= 1:
        k, k_src = cfg_k, f"config ({cfg_path.name})"  # type: ignore[union-attr]
    elif spec is not None:
        k, k_src = spec.keypoints, FINAL_SPEC_NAME
    elif keypoints is not None:
        k, k_src = int(keypoints), "argument"
    if src.startswith("default"):
        notes.append(f"resolution not given by the run: using the {src} (pass --resolution HxW)")
    if k_src.startswith("default"):
        notes.append(f"keypoints not given by the run: using the {k_src}")

    budget, b_src = budget_gflops, "argument" if budget_gflops is not None else "none"
    if budget is None:
        b = find_key(cfg, ("budget_gflops", "flops_budget_gflops")) if cfg else None
        if isinstance(b, int | float) and not isinstance(b, bool):
            budget, b_src = float(b), f"config ({cfg_path.name})"  # type: ignore[union-attr]
    if budget is None:
        budget = budget_from_scalars(scalars)
        if budget is not None:
            b_src = "inferred from scalars (loss_flops, lambda, flops_expected)"
            notes.append(
                f"budget not in a config: inferred from the scalar log as {budget:.4g} GFLOPs"
            )
        else:
            notes.append("budget unknown: no config gives it and the FLOPs hinge is never active")

    gate, g_src = "unknown", "none"
    g = find_key(cfg, ("gate", "gate_type", "gate_kind")) if cfg else None
    if isinstance(g, str):
        gate, g_src = gate_kind(g), f"config ({cfg_path.name})"  # type: ignore[union-attr]
    conv_name = (
        convention or find_key(cfg, ("convention", "flops_convention")) or DEFAULT_CONVENTION
    )
    conv = get_convention(str(conv_name)).name
    return RunInfo(
        run_dir,
        hw[0],
        hw[1],
        k,
        src,
        k_src,
        budget,
        b_src,
        gate,
        g_src,
        conv,
        cfg,
        cfg_path,
        spec_path,
        notes,
    )
