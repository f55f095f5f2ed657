"""`archtools bench search --part allocator`: the allocator setting's children, paired steps."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from archtools.bench import search as bs
from archtools.bench.supernet import RETAIN_FREED_MEMORY
from archtools.search.config import SearchConfig


@pytest.mark.slow
def test_allocator_bench_pairs_each_implementation_with_and_without(tmp_path: Path) -> None:
    extra = {"candidates": ["k3_e1_g3", "skip"], "fusions": ["simple"]}  # seconds, not minutes
    res = bs.run_allocator_bench(sizes=(32,), steps=2, warmup=0, threads=1, batch=2, extra=extra)
    rows = res["rows"]
    assert [(r["impl"], r["retain_memory"]) for r in rows] == [
        ("naive", False), ("naive", True), ("fused", False), ("fused", True)]  # fmt: skip
    for r in rows:
        assert r["error"] is None and len(r["steps_s"]) == 2
        # the child did set it where asked (glibc here), and left it alone otherwise
        assert r["process_settings"]["retain_freed_memory"] == r["retain_memory"]
        assert r["choice"]["impl"] == r["impl"]
    assert RETAIN_FREED_MEMORY is SearchConfig.model_fields["keep_freed_memory"].default
    for v in res["verdicts"]:
        off, on = (next(r for r in rows if (r["impl"], r["retain_memory"]) == (v["impl"], k))
                   for k in (False, True))  # fmt: skip
        ratios = sorted(a / b for a, b in zip(off["steps_s"], on["steps_s"], strict=True))
        assert v["ratio"] == pytest.approx(sum(ratios) / 2)  # the median of two pairs
        peak_on = on["peak_mib"] - on["base_mib"]
        assert v["adopt"] == (v["ratio"] > 1 and peak_on <= bs.NO_WORSE_MEMORY * v["peak_off_mib"])
    out = tmp_path / "bench-allocator.md"
    bs.write_allocator_report(res, out)
    text = out.read_text()
    assert "AVX2" in text and "load average" in text and "| 32x32 | fused | True |" in text
    assert json.loads(out.with_suffix(".json").read_text())["verdicts"] == res["verdicts"]
    assert f"`archtools search` sets it: {RETAIN_FREED_MEMORY}" in text
