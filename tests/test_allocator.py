"""The allocator setting of ``archtools search`` (config key ``keep_freed_memory``).

Each case runs in a fresh interpreter: the setting is process-wide and cannot be taken back,
so a test worker that has run a search in-process already has it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from archtools.search.config import SearchConfig

CHILD = r"""
import json, sys, tempfile
from pathlib import Path
from archtools.search.config import build_search_config
from archtools.search.trainer import Search

def new_mappings(nbytes):
    # mappings other than the heap that appear when ``nbytes`` are malloc'ed: an mmap'ed
    # block shows as one; a block from the heap (brk) only moves the [heap] line's end
    before = set(open("/proc/self/maps").read().splitlines())
    block = bytearray(nbytes)
    after = set(open("/proc/self/maps").read().splitlines())
    del block
    return len([m for m in after - before if not m.endswith("[heap]")])

def allocator(**over):
    cfg = {"height": 32, "width": 32, "batch_size": 2, "train_size": 4, "val_size": 2,
           "steps": 2, "progress": False, "num_threads": 1, "impl": "naive",
           "candidates": ["k3_e1_g3", "skip"], "fusions": ["simple"], **over}
    with tempfile.TemporaryDirectory() as tmp:
        s = Search(build_search_config(cfg), Path(tmp) / "run")
        try:
            return s.summary("running", None)["allocator"]
        finally:
            s.lock.release()

out = {"mmap_first": new_mappings(64 << 20)}
out["told_not_to"] = allocator(keep_freed_memory=False)
out["mmap_told_not_to"] = new_mappings(64 << 20)
out["default"] = allocator()
out["mmap_default"] = new_mappings(64 << 20)
print(json.dumps(out))
"""


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc (Linux)")
def test_a_search_sets_the_allocator_unless_told_not_to() -> None:
    assert SearchConfig.model_fields["keep_freed_memory"].default is True  # bench-allocator.md
    done = subprocess.run(
        [sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=300, check=False
    )
    assert done.returncode == 0, done.stderr[-2000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    # glibc serves a 64 MiB block with a fresh mmap (one new mapping) until the setting is made
    assert got["mmap_first"] == 1
    assert got["told_not_to"] == {"keep_freed_memory": False, "in_effect": False}
    assert got["mmap_told_not_to"] == 1
    # the default sets it: the block now comes from the heap, no new mapping
    assert got["default"] == {"keep_freed_memory": True, "in_effect": True}
    assert got["mmap_default"] == 0
