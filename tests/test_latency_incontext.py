"""In-context latency-table entries: parts timed inside whole networks (ONNX Runtime profiler)."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

pytest.importorskip("onnxruntime")

from archtools.deploy.compose import PartModels, add_name, candidate_prefix
from archtools.deploy.incontext import (
    _profiled_runs,
    node_part,
    parse_profile,
    refine_in_context,
)
from archtools.deploy.latency import Protocol
from archtools.flops.latency_table import OVERHEAD_KEY, LatencyTable, candidate_key
from archtools.space import SearchSpace

SIZE = 32
FEW = ["k3_e1_g3", "k3_e3_g5", "skip"]  # a few parts to export, so the tests take seconds
TINY = Protocol(warmup=1, min_runs=2, max_runs=3, max_seconds=0.05)


def test_parse_profile_splits_runs_and_gives_inserted_nodes_to_the_part_before() -> None:
    def node(name: str, ts: int, dur: int) -> dict[str, object]:
        return {"cat": "Node", "name": f"{name}_kernel_time", "ts": ts, "dur": dur}

    ev = [
        {"cat": "Session", "name": "model_run", "ts": 100, "dur": 50},
        {"cat": "Session", "name": "model_run", "ts": 200, "dur": 50},
        node("stem//Conv", 90, 7),  # before any run: not counted
        node("stem//Conv", 101, 10), node("ReorderOutput_token_3", 112, 2),
        node("l2/k3_e1_g3//Conv", 115, 20), node("l2/sum0", 136, 1), node("head//Conv", 140, 5),
        {"cat": "Node", "name": "head//Conv_fence_before", "ts": 139, "dur": 1},  # not a kernel
        node("l2/skip//Conv", 201, 30), node("Reorder_token_9", 232, 4),
    ]  # fmt: skip
    got = parse_profile(ev)
    ms = [{p: round(v * 1000) for p, v in run.items()} for run in got]  # back to microseconds
    assert ms == [
        {("stem", None, None): 12, ("candidate", 2, "k3_e1_g3"): 20, ("add", 2, None): 1,
         ("head", None, None): 5},
        {("candidate", 2, "skip"): 34},
    ]  # fmt: skip
    assert node_part("l2/not_a_candidate/Conv") is None
    # the names the wiring gives (compose) are the names parsed here
    assert node_part(add_name(12, 3)) == ("add", 12, None)
    got = node_part(candidate_prefix(3, "k5_e3_g3") + "ghost1/Conv")
    assert got == ("candidate", 3, "k5_e3_g3")


@pytest.fixture(scope="module")
def models() -> PartModels:
    return PartModels(SIZE, SIZE, 9)


def test_a_real_profile_names_every_part_of_the_network(models: PartModels) -> None:
    import numpy as np

    arch = SearchSpace.restricted(FEW).sample(1, rng=3)[0]
    model = models.network(arch).SerializeToString()
    feed = {"image": np.zeros((1, 3, SIZE, SIZE), dtype=np.float32)}
    runs = _profiled_runs(model, feed, threads=1, runs=2, warmup=1)
    assert len(runs) == 2
    want = {("stem", None, None), ("fusion", None, None), ("head", None, None)}
    for i in range(16):
        names = arch.layer_names(i)
        want |= {("candidate", i, n) for n in names if n != "skip" or i in (0, 1, 2, 4, 6, 9, 12)}
        if len(names) > 1:  # its Add nodes, named by the wiring
            want.add(("add", i, None))
    for run in runs:
        # every part of the network shows (an identity skip runs no kernel) and nothing else
        assert want <= set(run) and all(p[0] != "candidate" or p[2] in arch.layer_names(p[1])
                                         for p in run)  # fmt: skip
        assert all(v > 0 for v in run.values())


def test_refine_in_context_replaces_seen_entries_and_scales_the_rest(models: PartModels) -> None:
    base = replace(LatencyTable.synthetic(SIZE, SIZE, 9), backend="onnxruntime")
    space = SearchSpace.restricted(FEW)
    t = refine_in_context(base, models, n=2, runs=2, protocol=TINY, space=space)
    info = t.extra["in_context"]
    assert info["networks"] == 2 and len(info["per_network"]) == 2 and info["scale"] > 0
    for net in info["per_network"]:
        assert net["measured_ms"] > 0 and net["kernel_ms"] > 0
    s = t.shapes
    seen = {candidate_key(ls, n) for a in space.sample(2, rng=1) for ls in s.layers
            for n in a.layer_names(ls.layer.index)}  # fmt: skip
    seen.discard(candidate_key(s.layers[3], "skip"))  # identity skips run no kernel
    assert 0 < info["keys_seen"] < info["keys"]
    unseen = candidate_key(s.layers[5], "k7_e6_g5")  # never drawn from FEW
    f = info["unseen_factor"] * info["scale"]
    assert t.entries[unseen].median_ms == pytest.approx(base.entries[unseen].median_ms * f,
                                                        rel=1e-3)  # fmt: skip
    assert t.entries[OVERHEAD_KEY] == base.entries[OVERHEAD_KEY]
    from archtools.deploy.correlate import _context_line  # what the correlate report says

    assert "`--in-context 2`" in _context_line(t) and "timed alone" in _context_line(base)
    changed = [k for k in seen if k in t.entries and t.entries[k].count > 1]
    assert changed  # keys of layers of equal shapes, or both networks, pool their samples
    with pytest.raises(Exception, match="onnxruntime"):
        refine_in_context(LatencyTable.synthetic(SIZE, SIZE, 9), models, n=1)


def test_cli_table_in_context_and_its_errors(tmp_path: Path) -> None:
    env = {**os.environ, "ARCHTOOLS_DEBUG": ""}
    bad = subprocess.run(
        [sys.executable, "-m", "archtools", "latency", "table", "-r", "32x32", "--backend",
         "torch", "--in-context", "1", "-o", str(tmp_path / "t.json")],
        capture_output=True, text=True, timeout=300, env=env, check=False,
    )  # fmt: skip
    assert bad.returncode == 2 and "--in-context" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "t.json").exists()
    neg = subprocess.run(
        [sys.executable, "-m", "archtools", "latency", "table", "-r", "32x32", "--in-context",
         "-1", "-o", str(tmp_path / "t.json")],
        capture_output=True, text=True, timeout=300, env=env, check=False,
    )  # fmt: skip
    assert neg.returncode == 2 and "--in-context" in neg.stderr


def test_correlate_measures_in_passes_and_states_their_agreement(
    models: PartModels, tmp_path: Path
) -> None:
    import json
    import warnings

    from archtools.deploy.correlate import correlate, measure_in_passes, write_report
    from archtools.flops.latency_table import ForeignTableWarning

    space = SearchSpace.restricted(FEW)
    archs = [("uniform" if i % 2 else "budget", a) for i, a in enumerate(space.sample(4, rng=2))]
    table = LatencyTable.synthetic(SIZE, SIZE, 9)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ForeignTableWarning)  # a synthetic table, on purpose
        res, _ = correlate(4, SIZE, SIZE, 9, table=table, protocol=TINY, passes=3, archs=archs)
    assert [r["compact_id"] for r in res.rows] == [a.compact_id() for _, a in archs]
    for r, (_, a) in zip(res.rows, archs, strict=True):
        assert len(r["pass_ms"]) == 3 and all(v > 0 for v in r["pass_ms"])
        assert r["measured_ms"] == sorted(r["pass_ms"])[1]  # the median of the passes
        assert r["table_ms"] == pytest.approx(table.predict_ms(a))
    rep = res.repeatability()
    assert rep is not None and rep["passes"] == 3
    d = [(r["pass_ms"][1] - r["pass_ms"][0]) / r["pass_ms"][0] for r in res.rows]
    assert rep["within_10pct"] == sum(abs(v) <= 0.1 for v in d)
    files = write_report(res, table, str(tmp_path / "latency.md"))
    text = (tmp_path / "latency.md").read_text()
    assert "measured in 3 passes" in text and f"**{rep['within_10pct']} of 4**" in text
    assert json.loads(Path(files[2]).read_text())["repeatability"]["passes"] == 3
    assert res.checks == [] and res.drift() is None  # a table of parts alone: nothing to check
    assert "drift since the table was built: not checked" in text
    with pytest.raises(Exception, match="--passes"):
        measure_in_passes(2, lambda i: None, passes=0)  # type: ignore[arg-type,return-value]


def test_correlate_checks_the_drift_on_the_tables_own_networks(models: PartModels) -> None:
    from archtools.deploy.correlate import correlate

    space = SearchSpace.restricted(FEW)
    base = replace(LatencyTable.synthetic(SIZE, SIZE, 9), backend="onnxruntime")
    table = refine_in_context(base, models, n=2, runs=2, protocol=TINY, space=space)
    archs = [("uniform", a) for a in space.sample(4, rng=5)]
    with pytest.warns(Warning):  # the synthetic table's machine line is not this machine's
        res, _ = correlate(4, SIZE, SIZE, 9, table=table, protocol=TINY, passes=2, archs=archs)
    assert len(res.checks) == 3 and all(f > 0 for f in res.checks)  # before, between, after
    mean = ((res.checks[0] + res.checks[1]) / 2 + (res.checks[1] + res.checks[2]) / 2) / 2
    for r in res.rows:
        assert r["drift"] == pytest.approx(mean)
        assert r["table_ms_drift"] == pytest.approx(r["table_ms"] * mean)
    d = res.drift()
    assert d is not None and d["checks"] == res.checks
    e = [(r["table_ms_drift"] - r["measured_ms"]) / r["measured_ms"] for r in res.rows]
    assert d["within_10pct"] == sum(abs(v) <= 0.1 for v in e)
    with pytest.warns(Warning):
        off, _ = correlate(4, SIZE, SIZE, 9, table=table, protocol=TINY, passes=1, archs=archs,
                           drift=False)  # fmt: skip
    assert off.checks == [] and "drift" not in off.rows[0]


def test_in_context_entries_add_up_to_their_own_networks(models: PartModels) -> None:
    """With the entries' means, a table's networks are predicted as overhead + scale x their
    kernel time: every part counted once, a layer's adds as one add entry per extra candidate
    (no identity skip here: a skip runs no kernel, so its key is never seen)."""
    from archtools.flops.latency_table import add_key, fusion_key, head_key, stem_key

    space = SearchSpace.restricted(["k3_e1_g3", "k3_e3_g5", "k5_e1_g3"])
    base = replace(LatencyTable.synthetic(SIZE, SIZE, 9), backend="onnxruntime")
    t = refine_in_context(base, models, n=3, runs=2, protocol=TINY, space=space)
    info, s, e = t.extra["in_context"], t.shapes, t.entries
    archs = space.sample(3, rng=info["seed"])
    assert [a.compact_id() for a in archs] == [r["compact_id"] for r in info["per_network"]]
    predicted = 0.0
    for a in archs:
        predicted += e[stem_key(s)].mean_ms + e[fusion_key(a.fusion, s)].mean_ms
        predicted += e[head_key(s, 9)].mean_ms
        for ls in s.layers:
            names = a.layer_names(ls.layer.index)
            predicted += sum(e[candidate_key(ls, n)].mean_ms for n in names)
            predicted += (len(names) - 1) * e[add_key(ls)].mean_ms
    kernels = sum(r["kernel_ms"] for r in info["per_network"])
    assert predicted == pytest.approx(info["scale"] * kernels, rel=2e-3)
