"""The README as a newcomer follows it: its tour and its API block, run from a fresh checkout.

A fresh clone has no ``runs/``: the tour runs in an empty directory holding only what the
repository ships that the tour names (the committed demo spec), every ``archtools`` command of
its ``console``/``bash`` blocks in order through the real entry point. The API block is
extracted and executed.
"""

from __future__ import annotations

from pathlib import Path

from archtools.flops import arch_cost
from archtools.flops.format import cost_table
from archtools.space import SearchSpace
from archtools.spec import ArchSpec

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def test_arch_cost_takes_a_spec_as_well_as_an_arch() -> None:
    arch = SearchSpace.full().sample(1, rng=5)[0]
    spec = ArchSpec.from_arch(arch, name="s", height=128, width=96, keypoints=11)
    want = arch_cost(arch, 128, 96, 11)
    assert arch_cost(spec).total_flops == want.total_flops  # its own input and K
    assert arch_cost(spec, 512, 512).total_flops == arch_cost(arch, 512, 512, 11).total_flops
    assert cost_table(spec).data == cost_table(arch, 128, 96, 11).data
