"""`archtools bench search`: the search-step comparison's children take steps in turn."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from archtools.bench import search as bs
from archtools.bench import supernet as sb
from archtools.cli.main import main


@pytest.mark.slow
def test_step_bench_children_in_turn(tmp_path: Path) -> None:
    variants = (("naive", "off"), ("fused", "off"))
    extra = {"candidates": ["k3_e1_g3", "skip"]}  # a small space: seconds, not minutes
    res = bs.run_step_bench(
        sizes=(32,),
        steps=2,
        warmup=0,
        threads=1,
        variants=variants,
        batch=2,
        extra=extra,
        repeat=2,
    )
    rows = res["rows"]
    assert [(r["run"], r["impl"], r["amp"]) for r in rows] == [
        (run, i, a) for run in (1, 2) for i, a in variants
    ]
    for r in rows:
        assert r["error"] is None and len(r["steps_s"]) == 2 and r["step_s"] > 0
        assert r["process_settings"] == {"retain_freed_memory": sb.RETAIN_FREED_MEMORY}
        assert r["choice"]["impl"] == r["impl"] and r["choice"]["requested"] == r["impl"]
    for run in (1, 2):  # within a run, the children's steps alternate
        mine = [r for r in rows if r["run"] == run]
        starts = sorted((t, r["kind"]) for r in mine for t in r["starts"])
        assert [k for _, k in starts] == [r["kind"] for r in mine] * 2
    assert set(res["speedups"]) == {"32-off"}
    got = res["speedups"]["32-off"]
    ratios = []
    for run in (1, 2):
        off = {r["impl"]: r for r in rows if r["amp"] == "off" and r["run"] == run}
        ratio = off["naive"]["step_s"] / off["fused"]["step_s"]
        assert got["runs"][run - 1]["speedup"] == pytest.approx(ratio)
        ratios += [ratio, got["runs"][run - 1]["speedup_pairs"]]
    assert got["lowest"] == pytest.approx(min(ratios))
    out = tmp_path / "r.md"
    bs.write_search_report(None, out, res)
    text = out.read_text()
    assert "| 2 | 32x32 | fused |" in text and "AVX2" in text
    assert f"**{got['lowest']:.2f}**" in text
    figures = json.loads(out.with_suffix(".json").read_text())
    assert figures["impl"]["speedups"]["32-off"]["lowest"] == pytest.approx(got["lowest"])


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [("--sizes", "64,x", "--sizes: 'x'"), ("--sizes", "8", "--sizes: '8'"),
     ("--amp", "fp8", "--amp: 'fp8'"), ("--repeat", "0", "--repeat")],
)  # fmt: skip
def test_bench_search_bad_options(
    tmp_path: Path, flag: str, value: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    # in-process through the CLI's entry point (test_bench_search_bad_part runs a real one)
    with pytest.raises(SystemExit) as exit_info:
        main(["bench", "search", "--part", "impl", flag, value, "-o", str(tmp_path / "r.md")])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and message in err, err
    assert len(err.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())  # nothing written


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
