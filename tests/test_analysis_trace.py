"""Reading gate traces: CSV and Parquet, dtypes, dense views, damaged files, run info."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from archtools.analysis.runinfo import run_info
from archtools.analysis.synth import synth_frames, synth_run, write_table
from archtools.analysis.trace import NUM_GATES, Trace, read_trace
from archtools.analysis.tracefile import GATE_LABELS, TraceDamage, read_gates, read_scalars
from archtools.errors import ArchtoolsError
from archtools.space.candidates import CANDIDATE_NAMES, FUSION_NAMES

RES = 64
STEPS = 40


@pytest.fixture(scope="module")
def frames() -> tuple[pd.DataFrame, pd.DataFrame]:
    return synth_frames(steps=STEPS, height=RES, width=RES, seed=0)


def _run(d: Path, frames: tuple[pd.DataFrame, pd.DataFrame], fmt: str) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    write_table(frames[0], d / f"gates.{fmt}")
    write_table(frames[1], d / f"scalars.{fmt}")
    return d


def _quiet_read(path: Path) -> tuple[pd.DataFrame, list[TraceDamage]]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TraceDamage)
        return read_gates(path)


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_read_gives_tidy_compact_frame(tmp_path: Path, frames: tuple, fmt: str) -> None:
    d = _run(tmp_path, frames, fmt)
    df, damage = read_gates(d / f"gates.{fmt}")
    assert damage == []
    assert list(df.columns) == ["step", "epoch", "layer", "candidate", "alpha", "weight", "eps"]
    assert df["candidate"].dtype.name == "category"
    assert tuple(df["candidate"].cat.categories) == GATE_LABELS
    assert (df["step"].dtype, df["layer"].dtype, df["weight"].dtype) == (
        np.int32,
        np.int8,
        np.float32,
    )
    src = frames[0]
    assert len(df) == len(src)
    np.testing.assert_array_equal(df["weight"].to_numpy(), src["weight"].to_numpy())
    assert (df["candidate"].astype(str).to_numpy() == src["candidate"].astype(str).to_numpy()).all()


def test_csv_and_parquet_agree(tmp_path: Path, frames: tuple) -> None:
    a = read_trace(_run(tmp_path / "c", frames, "csv"))
    b = read_trace(_run(tmp_path / "p", frames, "parquet"))
    np.testing.assert_allclose(a.weights, b.weights, rtol=1e-6)
    np.testing.assert_array_equal(a.steps, b.steps)
    assert a.scalars is not None and b.scalars is not None
    np.testing.assert_allclose(a.scalars["flops_expected"], b.scalars["flops_expected"], rtol=1e-9)


def test_dense_arrays_match_long_rows(tmp_path: Path, frames: tuple) -> None:
    t = read_trace(_run(tmp_path, frames, "parquet"))
    assert t.weights.shape == (STEPS, 16, 19) and t.fusion.shape == (STEPS, 4)
    rng = np.random.default_rng(0)
    g = t.gates
    for r in g.iloc[rng.integers(0, len(g), 200)].itertuples():
        i = int(np.searchsorted(t.steps, r.step))
        name = str(r.candidate)
        if r.layer == 16:
            assert t.fusion[i, FUSION_NAMES.index(name)] == r.weight
        else:
            assert t.weights[i, r.layer, CANDIDATE_NAMES.index(name)] == r.weight
            assert t.alphas[i, r.layer, CANDIDATE_NAMES.index(name)] == r.alpha


def _cut(path: Path, fraction: float, at_newline: bool) -> None:
    data = path.read_bytes()
    n = int(len(data) * fraction)
    nl = data.rfind(b"\n", 0, n)
    path.write_bytes(data[: nl + 1] if at_newline else data[: nl + 12])


def test_csv_cut_mid_line_reads_to_last_good_row(tmp_path: Path, frames: tuple) -> None:
    d = _run(tmp_path, frames, "csv")
    p = d / "gates.csv"
    _cut(p, 0.6, at_newline=False)
    good_lines = p.read_bytes().count(b"\n") - 1  # complete data lines
    with pytest.warns(TraceDamage) as rec:
        df, damage = read_gates(p)
    assert len(df) == good_lines
    assert len(damage) == 1 and damage[0].rows == 1
    cut_step = int(frames[0]["step"].iloc[good_lines])
    assert damage[0].steps == (cut_step,)
    assert damage[0].line == good_lines + 2
    assert "cut off" in str(rec[0].message) or "fields" in str(rec[0].message)
    np.testing.assert_array_equal(
        df["weight"].to_numpy(), frames[0]["weight"].to_numpy()[:good_lines]
    )
    # the trace drops the now incomplete last step and says so
    with pytest.warns(TraceDamage):
        t = read_trace(d)
    assert int(t.steps[-1]) == cut_step - 1
    assert any("incomplete last step" in x.reason for x in t.damage)


def test_csv_cut_at_newline_drops_the_incomplete_step(tmp_path: Path, frames: tuple) -> None:
    d = _run(tmp_path, frames, "csv")
    _cut(d / "gates.csv", 0.5, at_newline=True)
    df, damage = read_gates(d / "gates.csv")
    assert damage == []
    with pytest.warns(TraceDamage):
        t = read_trace(d)
    last = int(df["step"].iloc[-1])
    assert t.damage[-1].steps == (last,)
    assert t.damage[-1].rows == int((df["step"] == last).sum()) < NUM_GATES
    assert int(t.steps[-1]) == last - 1


@pytest.mark.parametrize(
    ("bad", "why"),
    [
        (b"\x00\xff\xfe garbage\n", "NUL bytes"),
        (b"7,0,3,k3_e1_g3,1.0\n", "wrong number of fields"),
        (b"7,0,3,k3_e1_g3,1.0,abc,0.1\n", "does not parse"),
        (b"7,0,3,k9_e1_g3,1.0,0.5,0.1\n", "unknown candidate"),
        (b"7,0,99,k3_e1_g3,1.0,0.5,0.1\n", "layer out of range"),
        (b"7,0,300,k3_e1_g3,1.0,0.5,0.1\n", "layer out of range"),
        (b"99999999999,0,3,k3_e1_g3,1.0,0.5,0.1\n", "step or epoch"),
        (b"-5,0,3,k3_e1_g3,1.0,0.5,0.1\n", "step or epoch"),
        (b"7,0,16,k3_e1_g3,1.0,0.5,0.1\n", "does not belong"),
        (b"7,0,3,k3_e1_g3,1.0,-7.5,0.1\n", "weight outside [0, 1]"),
        (b"7,0,3,k3_e1_g3,1.0,inf,0.1\n", "weight outside [0, 1]"),
        (b"7,0,3,k3_e1_g3,1.0,nan,0.1\n", "weight outside [0, 1]"),
        (b"7,0,3,k3_e\x001_g3,1.0,0.5,0.1\n", "NUL bytes"),
    ],
)
def test_csv_corrupt_middle_keeps_every_other_row(
    tmp_path: Path, frames: tuple, bad: bytes, why: str
) -> None:
    d = _run(tmp_path, frames, "csv")
    p = d / "gates.csv"
    lines = p.read_bytes().splitlines(keepends=True)
    k = 1000  # a data line (1-based line k + 1)
    p.write_bytes(b"".join([*lines[:k], bad, *lines[k + 1 :]]))
    with pytest.warns(TraceDamage):
        df, damage = read_gates(p)
    src = frames[0].drop(index=k - 1).reset_index(drop=True)
    assert len(df) == len(src) == len(lines) - 2  # all but the header and the bad line
    np.testing.assert_array_equal(df["weight"].to_numpy(), src["weight"].to_numpy())
    np.testing.assert_array_equal(df["step"].to_numpy(), src["step"].to_numpy())
    assert (damage[0].rows, damage[0].line) == (1, k + 1)
    assert list(damage[0].causes.values()) == [1] and why in next(iter(damage[0].causes))
    assert why in damage[0].message() and f"line {k + 1}" in damage[0].message()


def test_missing_columns_are_named(tmp_path: Path, frames: tuple) -> None:
    g = frames[0].drop(columns=["alpha", "eps"])
    write_table(g, tmp_path / "gates.csv")
    write_table(g, tmp_path / "gates.parquet")
    for p in (tmp_path / "gates.csv", tmp_path / "gates.parquet"):
        with pytest.raises(ArchtoolsError, match=r"missing column\(s\) alpha, eps") as e:
            read_gates(p)
        assert str(p) in str(e.value)
    write_table(frames[1].drop(columns=["lambda"]), tmp_path / "scalars.csv")
    with pytest.raises(ArchtoolsError, match="lambda"):
        read_scalars(tmp_path / "scalars.csv")


def test_truncated_parquet_is_a_clear_error(tmp_path: Path, frames: tuple) -> None:
    d = _run(tmp_path, frames, "parquet")
    p = d / "gates.parquet"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(ArchtoolsError, match="footer"):
        read_gates(p)


def test_parquet_bad_row_group_is_skipped(tmp_path: Path, frames: tuple) -> None:
    p = tmp_path / "gates.parquet"
    group = NUM_GATES * 5
    write_table(frames[0], p, row_group_size=group)
    meta = pq.ParquetFile(p).metadata
    bad = 3
    data = bytearray(p.read_bytes())
    for c in range(meta.num_columns):  # garble every page header of row group 3
        off = meta.row_group(bad).column(c).data_page_offset
        data[off : off + 16] = b"\xff" * 16
    p.write_bytes(bytes(data))
    with pytest.warns(TraceDamage):
        df, damage = read_gates(p)
    assert len(df) == len(frames[0]) - group  # the groups before and after it are kept
    assert damage[0].rows == group
    assert damage[0].steps == (bad * 5, bad * 5 + 4)
    assert "row group 3" in damage[0].reason
    assert damage[0].causes == {"unreadable Parquet row group": group}


def test_nothing_readable_is_an_error(tmp_path: Path) -> None:
    p = tmp_path / "gates.csv"
    p.write_text("step,epoch,layer,candidate,alpha,weight,eps\nx,y,z,w,1,2,3\n")
    with pytest.raises(ArchtoolsError, match="no readable gate rows"), warnings.catch_warnings():
        warnings.simplefilter("ignore", TraceDamage)
        read_gates(p)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ArchtoolsError, match="not a run directory"):
        read_trace(tmp_path / "empty")
    with pytest.raises(ArchtoolsError, match="not found"):
        read_trace(tmp_path / "missing")


def test_only_gates_file_is_enough(tmp_path: Path, frames: tuple) -> None:
    write_table(frames[0], tmp_path / "gates.parquet")
    t = read_trace(tmp_path, resolution=(RES, RES))
    assert t.scalars is None and t.n_steps == STEPS
    assert any("no scalars" in n for n in t.notes)
    assert t.info.budget_gflops is None and any("budget unknown" in n for n in t.notes)


def test_resumed_run_duplicates_keep_the_last(frames: tuple) -> None:
    g = frames[0]
    redo = g[g["step"] >= STEPS - 5].copy()
    redo["weight"] = np.float32(0.123)
    t = Trace.from_frames(pd.concat([g, redo], ignore_index=True), resolution=(RES, RES))
    assert t.n_steps == STEPS
    assert np.all(t.weights[-5:] == np.float32(0.123))
    assert np.all(t.weights[:-5] != np.float32(0.123))
    assert any("more than once" in n for n in t.notes)


def test_gates_never_logged_weigh_zero(frames: tuple) -> None:
    g = frames[0]
    held = g[~((g["layer"] == 2) & (g["candidate"] == "skip"))]
    t = Trace.from_frames(held.reset_index(drop=True), resolution=(RES, RES))
    assert np.all(t.weights[:, 2, 18] == 0)
    assert any("never logged" in n for n in t.notes)


def test_run_info_from_config_yaml(tmp_path: Path, frames: tuple) -> None:
    d = _run(tmp_path, frames, "csv")
    (d / "config.yaml").write_text(
        "search:\n  gate: DARTS\n  budget_gflops: 0.2\ndata:\n  height: 64\n  width: 96\n"
        "  keypoints: 11\n"
    )
    info = read_trace(d).info
    assert (info.height, info.width, info.keypoints) == (64, 96, 11)
    assert info.budget_gflops == 0.2 and info.budget_source.startswith("config")
    assert (info.gate, info.gate_source) == ("softmax", "config (config.yaml)")
    assert info.notes == []


def test_run_info_defaults_are_said(tmp_path: Path, frames: tuple) -> None:
    d = _run(tmp_path, frames, "csv")
    t = read_trace(d)
    assert (t.info.height, t.info.width, t.info.keypoints) == (512, 512, 9)
    assert any("resolution not given" in n for n in t.notes)
    # the budget is inferred from loss_flops = lambda * ReLU(flops_expected - budget)
    cfg = json.loads(
        (synth_run(tmp_path / "s", steps=STEPS, height=RES, width=RES) / "config.json").read_text()
    )
    assert t.info.budget_gflops == pytest.approx(cfg["budget_gflops"], rel=1e-6)
    assert "inferred" in t.info.budget_source


def test_final_spec_gives_the_resolution(tmp_path: Path, frames: tuple) -> None:
    from archtools.spec import save_spec, spec_from_id

    d = _run(tmp_path, frames, "csv")
    save_spec(
        spec_from_id("fpgnas-v1:0:" + ".".join(["00001"] * 16), height=64, width=80, keypoints=5),
        d / "final_spec.json",
    )
    info = run_info(d)
    assert (info.height, info.width, info.keypoints) == (64, 80, 5)
    assert info.resolution_source == "final_spec.json"


def test_reads_the_trainers_trace_writer(tmp_path: Path) -> None:
    """The trainer's own writer (archtools.search.trace), a restricted supernet, cut mid-write."""
    from archtools.search.trace import WRITTEN_SCALARS as TRAINER_SCALARS
    from archtools.search.trace import TraceWriter

    rng = np.random.default_rng(0)
    mask = rng.uniform(size=(16, 19)) < 0.7
    mask[:, 18] = True
    mask[3, 0] = False
    fmask = np.array([True, False, True, True])
    w = TraceWriter(tmp_path, mask, fmask)
    weights = rng.uniform(size=(12, 16, 19)).astype(np.float32)
    weights[:, 3] = 0  # every gate of layer 3 shut: its fallback must be a held candidate
    probs = rng.dirichlet(np.ones(4), 12).astype(np.float32)
    for s in range(12):
        scal = {c: float(s) for c in TRAINER_SCALARS if c not in ("step", "epoch", "eps")}
        w.write_step(
            s + 1,
            s // 4,
            alpha=weights[s],
            weights=weights[s],
            fusion_alpha=probs[s],
            fusion_probs=probs[s] * fmask,
            eps=0.1,
            scalars=scal,
        )
    w.close()
    t = read_trace(tmp_path, resolution=(RES, RES))
    assert list(t.steps) == list(range(1, 13)) and t.damage == []
    np.testing.assert_allclose(t.weights, np.where(mask, weights, 0), rtol=1e-6)
    assert np.all(t.fusion[:, 1] == 0) and any("never logged" in n for n in t.notes)
    from archtools.analysis.discrete import discretize

    for thr in (0.5, 0.999):  # at 0.999 most layers are empty and keep their largest *held*
        spec = discretize(t, thr)
        assert all(
            mask[i, CANDIDATE_NAMES.index(n)] for i, lay in enumerate(spec.layers) for n in lay
        )
    assert discretize(t, mode="argmax").fusion != "dilated"
    p = tmp_path / "gates.csv"
    p.write_bytes(p.read_bytes()[:-100])  # interrupted while writing step 12
    with pytest.warns(TraceDamage):
        t = read_trace(tmp_path, resolution=(RES, RES))
    assert int(t.steps[-1]) == 11
    assert {d.steps for d in t.damage} == {(12,)}


def test_bad_rows_among_good_ones_change_no_metric(tmp_path: Path) -> None:
    """Issue 20's case: 12 steps, bad lines inserted mid-file, every good row still counts."""
    from archtools.analysis.metrics import compute_metrics

    clean = read_trace(synth_run(tmp_path / "clean", steps=12, height=RES, width=RES, seed=3))
    d = synth_run(tmp_path / "bad", steps=12, height=RES, width=RES, seed=3)
    p = d / "gates.csv"
    lines = p.read_bytes().splitlines(keepends=True)
    bad = {
        "wrong number of fields": b"5,2,3,k3_e1_g3\n",
        "a value that does not parse": b"5,2,3,k3_e1_g3,1.0,abc,0.1\n",
        "step or epoch not a non-negative integer": b"-5,2,3,k3_e1_g3,1.0,0.5,0.1\n",
        "weight outside [0, 1] or not finite": b"5,2,3,k3_e1_g3,1.0,-7.5,0.1\n",
        "layer out of range 0..16": b"5,2,17,k3_e1_g3,1.0,0.5,0.1\n",
        "unknown candidate name": b"5,2,3,k3_e9_g3,1.0,0.5,0.1\n",
        "NUL bytes": b"\x00\x00\x00\x00\n",
    }
    inf_row = b"6,3,4,skip,1.0,inf,0.1\n"
    at = len(lines) // 3  # in step 4 of 12: before the fix, steps 4..11 were lost
    p.write_bytes(b"".join([*lines[:at], *bad.values(), inf_row, *lines[at:]]))
    with pytest.warns(TraceDamage):
        t = read_trace(d)
    assert t.n_steps == clean.n_steps == 12
    np.testing.assert_array_equal(t.weights, clean.weights)
    np.testing.assert_array_equal(t.fusion, clean.fusion)
    m, m0 = compute_metrics(t), compute_metrics(clean)
    assert m.summary["flips_total"] == m0.summary["flips_total"]
    (damage,) = t.damage
    expected = dict.fromkeys(bad, 1)
    expected["weight outside [0, 1] or not finite"] += 1
    assert damage.causes == expected
    assert damage.rows == len(bad) + 1 and damage.line == at + 1
    for cause in bad:
        assert cause in damage.message()
