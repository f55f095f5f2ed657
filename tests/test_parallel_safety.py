"""What running the suite in parallel relies on (``make test``: pytest-xdist, two processes).

* Two processes that need the same native build at once compile it once: the second waits on
  the builder's file lock and then loads the first one's library (real compiler, real
  processes; a wrapper around the compiler counts its calls).
* The tests run with their own cache directory (``tests/conftest.py``), never the user's.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from archtools.nn.fused.kernels import build

CHILD = """
import ctypes, sys
from archtools.nn.fused.kernels import build
b = build.compile_library("avx2")
ctypes.CDLL(str(b.path))  # a complete library: it loads
print(b.path)
"""


@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no cc")
def test_concurrent_builds_compile_once(tmp_path: Path) -> None:
    real = shutil.which("cc") or shutil.which("gcc")
    calls = tmp_path / "calls"
    cc = tmp_path / "cc"  # a compiler of its own name: a build of its own (the hash holds $CC)
    cc.write_text(f'#!/bin/sh\necho "$PPID" >> "{calls}"\nexec "{real}" "$@"\n')
    cc.chmod(0o755)
    env = {**os.environ, "ARCHTOOLS_CACHE_DIR": str(tmp_path / "cache"), "CC": str(cc)}
    procs = [
        subprocess.Popen([sys.executable, "-c", CHILD], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]  # fmt: skip
    outs = [p.communicate(timeout=1800) for p in procs]  # a loaded machine: minutes
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err
    paths = {out.strip() for out, _ in outs}
    assert len(paths) == 1  # the same file for both
    compilers = calls.read_text().split()
    # one process ran the compiler (once, or twice where -mprefer-vector-width was refused)
    assert len(set(compilers)) == 1 and 1 <= len(compilers) <= 2, compilers
    lib = Path(paths.pop())
    assert lib.parent == tmp_path / "cache" / "kernels" and lib.exists()
    assert not [p for p in lib.parent.iterdir() if p.is_dir()]  # no temporary left behind


def test_the_tests_never_use_the_users_cache() -> None:
    cache = os.environ.get("ARCHTOOLS_CACHE_DIR", "")
    assert cache and Path(cache).is_dir()
    assert build.cache_dir() == Path(cache) / "kernels"
    real = Path(os.path.expanduser("~")) / ".cache" / "archtools"
    assert Path(cache).resolve() != real.resolve()
