"""Discretisation: the threshold rule, empty layers, DARTS argmax, steps, provenance, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from archtools.analysis.discrete import discretize, select
from archtools.analysis.synth import frames_from_arrays, synth_run, synth_trace
from archtools.analysis.trace import Trace, read_trace
from archtools.cli.main import app
from archtools.errors import ArchtoolsError
from archtools.space.candidates import CANDIDATE_NAMES
from archtools.spec import load_spec, loads_spec

RES = 64


def _trace(w: np.ndarray, f: np.ndarray) -> Trace:
    return Trace.from_frames(frames_from_arrays(w[None], f[None]), resolution=(RES, RES))


def test_threshold_rule_and_empty_layer() -> None:
    rng = np.random.default_rng(0)
    w = rng.uniform(0, 1, (16, 19))
    w[4] = rng.uniform(0, 0.4, 19)  # nothing reaches the threshold here
    f = np.array([0.1, 0.2, 0.6, 0.1])
    spec = discretize(_trace(w, f), 0.5)
    for i in range(16):
        want = [CANDIDATE_NAMES[j] for j in range(19) if w[i, j] >= np.float32(0.5)]
        assert spec.layers[i] == (want or [CANDIDATE_NAMES[int(np.argmax(w[i]))]])
    assert spec.meta["empty_layers_kept_largest"] == [4]
    assert spec.fusion == "se"
    assert spec.meta["mode"] == "threshold" and spec.meta["threshold"] == 0.5


def test_select_never_leaves_a_layer_empty() -> None:
    w = np.zeros((3, 16, 19))
    sel = select(w, 0.5)
    assert sel.sum(axis=2).min() == 1


def test_softmax_detected_from_weights_and_argmax_kept() -> None:
    t = synth_trace(steps=60, height=RES, width=RES, gate="softmax")
    t.info.gate, t.info.gate_source = "unknown", "none"
    from archtools.analysis.trace import detect_gate

    assert detect_gate(t.weights)[0] == "softmax"
    t2 = Trace.from_frames(t.gates, t.scalars, resolution=(RES, RES))
    assert t2.gate == "softmax" and "sum to 1" in t2.info.gate_source
    spec = discretize(t2)
    assert spec.meta["mode"] == "argmax" and spec.meta["threshold"] is None
    for i in range(16):
        assert spec.layers[i] == [CANDIDATE_NAMES[int(np.argmax(t2.weights[-1, i]))]]


def test_config_gate_is_preferred(tmp_path: Path) -> None:
    run = synth_run(tmp_path / "r", steps=40, height=RES, width=RES, gate="softmax")
    cfg = json.loads((run / "config.json").read_text())
    cfg["gate"] = "polarized"
    (run / "config.json").write_text(json.dumps(cfg))
    t = read_trace(run)
    assert t.gate == "polarized" and t.info.gate_source == "config (config.json)"
    assert discretize(t).meta["mode"] == "threshold"
    assert discretize(t, mode="argmax").meta["mode"] == "argmax"
    assert discretize(t, gate="softmax").meta["mode"] == "argmax"


def test_step_selection_and_errors() -> None:
    t = synth_trace(steps=50, height=RES, width=RES)
    s = discretize(t, 0.5, step=10)
    assert s.meta["step"] == 10 and s.name == "synthetic-step10"
    sel = select(t.weights[10], 0.5)
    assert sum(len(x) for x in s.layers) == int(sel.sum())
    with pytest.raises(ArchtoolsError, match=r"step 99 not in the trace .*nearest: 49"):
        discretize(t, 0.5, step=99)
    with pytest.raises(ArchtoolsError, match="threshold"):
        discretize(t, 1.5)
    with pytest.raises(ArchtoolsError, match="mode"):
        discretize(t, mode="majority")


def test_cli_discretize_writes_the_spec(tmp_path: Path) -> None:
    run = synth_run(tmp_path / "r", steps=40, height=RES, width=RES, fmt="parquet")
    out = tmp_path / "s.json"
    r = CliRunner().invoke(
        app, ["discretize", str(run), "-t", "0.6", "--step", "20", "-o", str(out)]
    )
    assert r.exit_code == 0, r.output
    spec = load_spec(out)
    lib = discretize(read_trace(run), 0.6, 20)
    assert spec.compact_id() == lib.compact_id() and spec.meta["step"] == 20
    assert spec.meta["run"] == str(run) and spec.meta["threshold"] == 0.6
    r = CliRunner().invoke(app, ["discretize", str(run), "--format", "json"])
    assert r.exit_code == 0
    printed = loads_spec(r.stdout)
    assert printed.compact_id() == discretize(read_trace(run)).compact_id()


def test_cli_discretize_to_stdout_prints_the_spec_alone(tmp_path: Path) -> None:
    """``-o -``: stdout is the spec and nothing else, so it can be piped."""
    run = synth_run(tmp_path / "r", steps=20, height=RES, width=RES)
    r = CliRunner().invoke(app, ["discretize", str(run), "-t", "0.6", "-o", "-"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "s.json"
    to_file = CliRunner().invoke(app, ["discretize", str(run), "-t", "0.6", "-o", str(out)])
    assert to_file.exit_code == 0, to_file.output
    assert loads_spec(r.stdout).compact_id() == load_spec(out).compact_id()
