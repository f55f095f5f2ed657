"""`archtools bench supernet` end to end at a small size: real children, real report."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from archtools.bench import supernet as sb


@pytest.mark.slow
def test_bench_supernet_small(tmp_path: Path) -> None:
    out = tmp_path / "bench-supernet.md"
    cmd = [
        sys.executable, "-m", "archtools", "bench", "supernet", "--resolution", "64x64",
        "--batch-size", "2", "--steps", "2", "--warmup", "0", "--threads", "1",
        "--format", "json", "--out", str(out),
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["same_result"] is True
    assert res["cpu"] == sb.cpu_info() and res["process_settings"]["same_as_search"] is True
    assert res["speedup"] == pytest.approx(res["naive_step_s"] / res["fast_step_s"])
    kinds = {r["kind"]: r for r in res["rows"]}
    assert len(kinds["naive"]["steps_s"]) == 2 and len(kinds["fast"]["steps_s"]) == 2
    naive, fast = kinds["naive"]["steps_s"], kinds["fast"]["steps_s"]
    ratios = [a / b for a, b in zip(naive, fast, strict=True)]
    assert res["speedup_pairs"] == pytest.approx(sum(ratios) / 2)  # the median of two
    # the two children took their steps in turn: naive, fast, naive, fast, ...
    starts = sorted([(t, "naive") for t in kinds["naive"]["starts"]]
                    + [(t, "fast") for t in kinds["fast"]["starts"]])  # fmt: skip
    assert [k for _, k in starts] == ["naive", "fast"] * 2
    after = ("pruned", "survivors", "survivors-naive")  # these three in turn too
    starts = sorted((t, k) for k in after for t in kinds[k]["starts"])
    assert [k for _, k in starts] == list(after) * 2
    assert set(kinds) == {"naive", "fast", "pruned", "survivors", "survivors-naive"}
    for kind in ("naive", "fast"):  # the untimed profile step of each
        parts = kinds[kind]["breakdown"]
        assert parts["conv_gemm"] > 0 and parts["wall"] > 0
        assert kinds[kind]["live_peak_mib"] > 0
    # the lean fast step holds fewer bytes in tensors than the naive one
    assert kinds["fast"]["live_peak_mib"] < kinds["naive"]["live_peak_mib"]
    text = out.read_text()
    assert "speedup" in text and "live-tensor peak" in text and "| naive |" in text
    assert "AVX-512" in text and "caches of cpu0" in text


def test_bench_supernet_bad_steps(tmp_path: Path) -> None:
    out = tmp_path / "r.md"
    cmd = [sys.executable, "-m", "archtools", "bench", "supernet", "--steps", "0", "-o", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "--steps" in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_a_crashed_child_is_named_with_its_signal(monkeypatch: pytest.MonkeyPatch) -> None:
    """A child killed by a signal (a crash in native code) leaves no stderr: the signal."""
    crash = "import os, signal; os.kill(os.getpid(), signal.SIGSEGV)"
    cmd = [sys.executable, "-c", crash]
    monkeypatch.setattr(sb, "_child_cmd", lambda a: (cmd, dict(os.environ)))
    with pytest.raises(RuntimeError, match="bench child pruned failed: killed by SIGSEGV"):
        sb._run_paced([{"kind": "pruned", "warmup": 0, "steps": 1}])


def test_a_failed_search_bench_child_is_named_by_its_impl() -> None:
    """The search and GPU benches' children have an ``impl``, no ``kind``: still named."""
    fail = "import sys; sys.stderr.write('no such config key'); sys.exit(3)"
    cmd = [sys.executable, "-c", fail]
    with pytest.raises(RuntimeError, match="bench child fused failed: no such config key"):
        sb._run_paced([{"impl": "fused", "warmup": 0, "steps": 1}],
                      lambda a: (cmd, dict(os.environ)))  # fmt: skip
