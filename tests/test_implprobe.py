"""``impl: auto`` by measurement: the probe at a search's start, its cache, its broadcast.

The probe's steps are real (a tiny supernet, 32x32); the clock is the test's own, so the
timings the choice follows are the ones the test sets. Every test here has its own cache
directory (``ARCHTOOLS_CACHE_DIR``), never the user's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch

from archtools.nn.backend import PROBE_STEPS, PROBE_WARMUP, machine_fingerprint, read_cached
from archtools.search.config import build_search_config
from archtools.search.implprobe import (
    CLEARLY_SLOWER,
    PROBE_MIN_STEPS,
    decide_impl,
    probe,
    run_shape,
)
from archtools.search.runtime import Runtime
from archtools.search.trainer import Search

TINY: dict[str, Any] = {
    "height": 32, "width": 32, "batch_size": 2, "train_size": 4, "val_size": 2,
    "steps": PROBE_MIN_STEPS, "progress": False, "num_threads": 1,
    "candidates": ["k3_e1_g3", "skip"], "fusions": ["simple"],
}  # fmt: skip


@pytest.fixture(autouse=True)
def _own_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("ARCHTOOLS_CACHE_DIR", str(tmp_path / "cache"))
    torch.set_num_threads(TINY["num_threads"])  # as a search sets it (conftest puts it back)
    return tmp_path / "cache"


def paced(naive_s: float, fused_s: float) -> Callable[[], float]:
    """A clock under which each naive step takes ``naive_s`` and each fused one ``fused_s``.

    The probe reads the clock at the start and the end of each step, warm-up steps included,
    fused's steps first.
    """
    per_step = [fused_s] * (PROBE_WARMUP + PROBE_STEPS) + [naive_s] * (PROBE_WARMUP + PROBE_STEPS)
    now = [0.0]
    calls = [0]

    def clock() -> float:
        i = calls[0]
        calls[0] += 1
        if i % 2:
            now[0] += per_step[i // 2]
        return now[0]

    return clock


def _batches(cfg: Any) -> Callable[[], Any]:
    from archtools.search.data import config_splits

    train, val = config_splits(cfg)
    cpu = torch.device("cpu")
    return lambda: (train.batch([0, 1], cpu), val.batch([0, 1], cpu))


def _refuse() -> Any:
    raise AssertionError("the cached verdict was there: nothing should be timed")


@pytest.mark.parametrize(
    ("naive_s", "fused_s", "impl"), [(2.0, 1.0, "fused"), (1.25, 1.0, "fused"), (1.0, 3.0, "naive")]
)
def test_the_choice_follows_the_timings(naive_s: float, fused_s: float, impl: str) -> None:
    cfg = build_search_config(TINY).resolved()
    rt = Runtime.create("cpu", "off")
    choice = decide_impl(cfg, rt, _batches(cfg), total=PROBE_MIN_STEPS,
                         clock=paced(naive_s, fused_s))  # fmt: skip
    assert choice.impl == impl and choice.requested == "auto"
    assert choice.probe is not None
    # fused is timed first; naive, clearly slower after one step, gets no second
    clearly = naive_s > CLEARLY_SLOWER * fused_s
    assert choice.probe["fused_s"] == [fused_s] * PROBE_STEPS
    assert choice.probe["naive_s"] == [naive_s] * (1 if clearly else PROBE_STEPS)
    assert choice.probe["fused_warmup_s"] == [fused_s] * PROBE_WARMUP
    assert choice.probe["cached"] is False and choice.probe["probe_s"] > 0
    # the verdict is cached for this machine and shape: the next run reads it, times nothing
    again = decide_impl(cfg, rt, _refuse, total=PROBE_MIN_STEPS, clock=_refuse)
    assert again.impl == impl and again.probe is not None and again.probe["cached"] is True
    assert again.probe["cache_file"] == choice.probe["cache_file"]
    assert Path(again.probe["cache_file"]).is_file()
    # so does a run too short to time both
    short = decide_impl(cfg, rt, _refuse, total=3, clock=_refuse)
    assert short.impl == impl and short.probe is not None and short.probe["cached"]


def test_requested_short_and_other_shapes_time_nothing(_own_cache: Path) -> None:
    rt = Runtime.create("cpu", "off")
    for impl in ("naive", "fused"):
        cfg = build_search_config({**TINY, "impl": impl}).resolved()
        c = decide_impl(cfg, rt, _refuse, total=PROBE_MIN_STEPS, clock=_refuse)
        assert (c.impl, c.reason, c.probe) == (impl, "requested", None)
    cfg = build_search_config(TINY).resolved()
    short = decide_impl(cfg, rt, _refuse, total=PROBE_MIN_STEPS - 1, clock=_refuse)
    assert short.impl == "naive" and "too short" in short.reason and short.probe is None
    assert not _own_cache.exists()  # nothing timed, nothing written


def test_the_probe_times_real_steps_at_the_runs_shape() -> None:
    cfg = build_search_config(TINY).resolved()
    rt = Runtime.create("cpu", "off")
    got = probe(cfg, rt, _batches(cfg))
    assert len(got.fused_s) == PROBE_STEPS and 1 <= len(got.naive_s) <= PROBE_STEPS
    assert len(got.naive_warmup_s) == len(got.fused_warmup_s) == PROBE_WARMUP and not got.errors
    assert all(t > 0 for t in (*got.naive_s, *got.fused_s))
    assert got.probe_s >= sum(got.naive_s) + sum(got.fused_s)
    shape = run_shape(cfg, "off", 1)
    assert (shape["height"], shape["batch_size"], shape["fusions"]) == (32, 2, [0])
    assert run_shape(build_search_config({**TINY, "batch_size": 4}).resolved(), "off", 1) != shape


def test_a_search_records_the_probe_and_its_seed_is_untouched(tmp_path: Path) -> None:
    first = Search(build_search_config(TINY), tmp_path / "a")  # times both, caches
    try:
        rec = first.summary("running", None)["impl"]  # what run.json records
        assert rec["requested"] == "auto" and rec["impl"] in ("naive", "fused")
        assert rec["probe"]["cached"] is False and len(rec["probe"]["fused_s"]) == PROBE_STEPS
        weights = {k: v.clone() for k, v in first.supernet.state_dict().items()}
    finally:
        first.lock.release()
    machine = machine_fingerprint()
    shape = run_shape(first.cfg, first.rt.amp, 1)
    assert read_cached(machine, shape) is not None
    second = Search(build_search_config(TINY), tmp_path / "b")  # reads the verdict
    asked = Search(build_search_config({**TINY, "impl": rec["impl"]}), tmp_path / "c")
    try:
        assert second.impl.probe is not None and second.impl.probe["cached"] is True
        assert second.impl.impl == rec["impl"] and asked.impl.probe is None
        for other in (second, asked):  # the probe drew nothing from the run's generator
            state = other.supernet.state_dict()
            assert all(torch.equal(weights[k], state[k]) for k in weights)
    finally:
        second.lock.release()
        asked.lock.release()


DDP_SCRIPT = textwrap.dedent("""
    import json, os, sys
    rank = int(os.environ["RANK"])
    os.environ["ARCHTOOLS_CACHE_DIR"] = os.path.join(sys.argv[1], f"rank{rank}")
    sys.path.insert(0, sys.argv[2])
    from test_implprobe import TINY, _batches, _refuse, paced
    from archtools.search.config import build_search_config
    from archtools.search.implprobe import decide_impl
    from archtools.search.runtime import Runtime
    rt = Runtime.create("cpu", "off")
    cfg = build_search_config(TINY).resolved()
    # rank 0 times fused faster; rank 1 would time it slower, but must not time at all
    if rank == 0:
        c = decide_impl(cfg, rt, _batches(cfg), total=TINY["steps"], clock=paced(2.0, 1.0))
    else:
        c = decide_impl(cfg, rt, _refuse, total=TINY["steps"], clock=_refuse)
    print(json.dumps({"rank": rank, "impl": c.impl, "probe": c.probe}))
    rt.close()
""")


@pytest.mark.slow
def test_under_ddp_every_rank_takes_rank_0s_verdict(tmp_path: Path) -> None:
    script = tmp_path / "ddp_probe.py"
    script.write_text(DDP_SCRIPT)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
           "2", str(script), str(tmp_path), str(Path(__file__).parent)]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    got = sorted((json.loads(line) for line in res.stdout.splitlines() if line.startswith("{")),
                 key=lambda d: d["rank"])  # fmt: skip
    assert [d["impl"] for d in got] == ["fused", "fused"]
    assert got[0]["probe"] == got[1]["probe"] and got[0]["probe"]["fused_s"] == [1.0, 1.0]
    assert (tmp_path / "rank0" / "impl").is_dir() and not (tmp_path / "rank1" / "impl").exists()


@pytest.mark.slow
def test_the_step_bench_writes_the_verdict_a_search_reads(tmp_path: Path) -> None:
    from archtools.bench.search import run_step_bench

    extra = {"candidates": TINY["candidates"], "fusions": TINY["fusions"]}
    res = run_step_bench(sizes=(32,), steps=1, warmup=0, threads=1,
                         variants=(("naive", "off"), ("fused", "off")), batch=2, extra=extra)
    assert len(res["cached"]) == 1 and Path(res["cached"][0]).is_file()
    steps = {r["impl"]: r["steps_s"] for r in res["rows"]}
    search = Search(build_search_config(TINY), tmp_path / "run")  # same shape, same machine
    try:
        got = search.impl.probe
        assert got is not None and got["cached"] is True and got["source"] == "bench"
        assert got["cache_file"] == res["cached"][0]
        assert (got["naive_s"], got["fused_s"]) == (steps["naive"], steps["fused"])
        faster = "fused" if min(steps["fused"]) < min(steps["naive"]) else "naive"
        assert search.impl.impl == faster
    finally:
        search.lock.release()
