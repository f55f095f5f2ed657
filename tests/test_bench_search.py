"""`archtools bench search`: the search-step comparison's children take steps in turn."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from archtools.bench import search as bs
from archtools.bench import supernet as sb


@pytest.mark.slow
def test_step_bench_children_in_turn(tmp_path: Path) -> None:
    variants = (("naive", "off"), ("fused", "off"), ("fused", "bf16"))
    extra = {"candidates": ["k3_e1_g3", "skip"]}  # a small space: seconds, not minutes
    res = bs.run_step_bench(
        sizes=(32,), steps=2, warmup=0, threads=1, variants=variants, batch=2, extra=extra
    )
    rows = res["rows"]
    assert [(r["impl"], r["amp"]) for r in rows] == list(variants)
    for r in rows:
        assert r["error"] is None and len(r["steps_s"]) == 2 and r["step_s"] > 0
        assert r["process_settings"] == {"retain_freed_memory": sb.RETAIN_FREED_MEMORY}
    starts = sorted((t, r["kind"]) for r in rows for t in r["starts"])
    assert [k for _, k in starts] == [r["kind"] for r in rows] * 2
    assert set(res["speedups"]) == {"32-off"}
    off = {r["impl"]: r for r in rows if r["amp"] == "off"}
    assert res["speedups"]["32-off"]["speedup"] == pytest.approx(
        off["naive"]["step_s"] / off["fused"]["step_s"]
    )
    out = tmp_path / "r.md"
    bs.write_search_report(None, out, res)
    text = out.read_text()
    assert "| 32x32 | fused | bf16 |" in text and "AVX2" in text


def test_bench_search_bad_part(tmp_path: Path) -> None:
    cmd = [
        sys.executable,
        "-m",
        "archtools",
        "bench",
        "search",
        "--part",
        "x",
        "-o",
        str(tmp_path / "r.md"),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--part" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_cpu_info_and_process_settings() -> None:
    info = sb.cpu_info()
    assert isinstance(info["avx512f"], bool) and isinstance(info["avx2"], bool)
    assert info["avx512f"] == bool(info["avx512_features"]) or not info["avx512_features"]
    line = sb.cpu_line(info)
    assert "AVX-512" in line and "AVX2" in line and "FMA" in line
    assert sb.apply_process_settings(False) == {"retain_freed_memory": False}
