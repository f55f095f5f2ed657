"""`archtools bench export` at 32x32: every part exported for real and compared with PyTorch."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("onnxruntime")

from archtools.bench.export import markdown, run_export_bench
from archtools.deploy.export import ATOL, RTOL
from archtools.deploy.parts import space_parts


def test_export_bench_checks_the_parts(tmp_path: Path) -> None:
    # the mechanics on a few parts of each kind (every part is exported by tests/test_deploy.py)
    report = tmp_path / "export-equality.md"
    parts = space_parts(32, 32, 9)
    kinds = ("stem", "ghost_ib", "skip", "add", "fusion", "head")
    pick = [next(q.key for q in parts if q.key.startswith(k)) for k in kinds]
    pick += [q.key for q in parts if q.key.startswith("fusion")]
    d = run_export_bench(report=str(report), progress=False, sizes={"tiny": (32, 32, 9)},
                         keys=set(pick))  # fmt: skip
    p = d["presets"]["tiny"]
    keys = [r["key"] for r in p["rows"]]
    assert keys == [q.key for q in parts if q.key in set(pick)]  # the space's order
    assert p["parts"] == len(keys) == len(set(pick))
    for r in p["rows"]:
        assert r["ok"] == (r["max_abs_err"] <= ATOL + RTOL * r["output_scale"])
    assert p["equal"] == p["parts"] and p["failed"] == []
    assert p["worst"]["rel_err"] == max(r["rel_err"] for r in p["rows"])
    assert report.read_text() == markdown(d)
    assert (
        json.loads(report.with_suffix(".json").read_text())["presets"]["tiny"]["equal"]
        == p["equal"]
    )


def test_bench_export_unknown_preset(tmp_path: Path) -> None:
    out = tmp_path / "r.md"
    proc = subprocess.run([sys.executable, "-m", "archtools", "bench", "export", "--presets",
                           "linemood", "-o", str(out)], capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert proc.returncode == 2 and "linemod" in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()
