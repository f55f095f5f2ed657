"""The layer contract (import-linter, ``[tool.importlinter]`` in pyproject.toml).

The contract itself is checked by ``lint-imports`` in ``make lint`` and CI; these tests run the
real tool on the real package and on a copy with one deliberately upward import, so that a
contract that cannot fail (say, a layer list that names no module) is caught.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")

pytestmark = pytest.mark.skipif(not LINT.exists(), reason="import-linter is not installed")


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    """Run lint-imports on the package under ``root`` (its pyproject.toml holds the contract)."""
    return subprocess.run(
        [str(LINT), "--config", str(root / "pyproject.toml"), "--no-cache"],
        cwd=root,
        env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(root)},
        capture_output=True,
        text=True,
        timeout=300,
    )


def _copy(tmp_path: Path) -> Path:
    dst = tmp_path / "repo"
    shutil.copytree(ROOT / "archtools", dst / "archtools",
                    ignore=shutil.ignore_patterns("__pycache__", "*.so", "*.c", "*.h"))  # fmt: skip
    shutil.copy(ROOT / "pyproject.toml", dst / "pyproject.toml")
    return dst


def test_the_package_keeps_its_layers(tmp_path: Path) -> None:
    """The unmodified package passes both contracts."""
    res = _lint(_copy(tmp_path))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "2 kept, 0 broken" in res.stdout


@pytest.mark.parametrize(
    ("module", "line", "contract"),
    [
        ("space/macro.py", "import archtools.cli.main", "layers import only downward"),
        ("flops/ops.py", "import archtools.budget", "layers import only downward"),
        ("analysis/diff.py", "import torch", "the analytic layers never import torch"),
    ],
)
def test_an_upward_import_breaks_the_contract(
    tmp_path: Path, module: str, line: str, contract: str
) -> None:
    """One upward (or torch) import in a copy of the package makes lint-imports fail."""
    repo = _copy(tmp_path)
    target = repo / "archtools" / module
    target.write_text(target.read_text() + f"\n{line}  # deliberately upward\n")
    res = _lint(repo)
    assert res.returncode != 0
    assert f"{contract} BROKEN" in res.stdout, res.stdout
