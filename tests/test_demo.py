"""The README's main command, `archtools demo`, on its fast path (no fvcore, no search)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from archtools.space import SearchSpace


def test_demo_writes_space_report_and_tables(tmp_path: Path) -> None:
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "archtools",
            "demo",
            "--no-verify",
            "--no-search",
            "--reports",
            str(tmp_path / "reports"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    assert str(SearchSpace.full().size()) in res.stdout
    report = (tmp_path / "reports" / "fpgnas-v1.md").read_text()
    assert "## Preset `linemod`" in report and "## Preset `speedplus`" in report
    from archtools.budget import count_under_budget

    five = count_under_budget(SearchSpace.full(), 5e9, 512, 512)  # the budget section
    assert f"{float(five.count_lower):.6e}" in report
    tables = sorted(p.name for p in (tmp_path / "reports" / "tables").iterdir())
    assert tables == [
        "linemod-candidates-fvcore.csv",
        "linemod-fusions-fvcore.csv",
        "speedplus-candidates-fvcore.csv",
        "speedplus-fusions-fvcore.csv",
    ]
    rows = (tmp_path / "reports" / "tables" / "linemod-candidates-fvcore.csv").read_text()
    assert len(rows.strip().splitlines()) == 1 + 16 * 19
