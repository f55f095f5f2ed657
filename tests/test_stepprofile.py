"""The step profile's op self times: the profiler's own figures, read from its raw events."""

from __future__ import annotations

import pytest
import torch
from torch.profiler import ProfilerActivity, profile

from archtools.bench.stepprofile import op_breakdown, self_times


def test_self_times_are_the_profilers_key_averages() -> None:
    torch.manual_seed(0)
    model = torch.nn.Sequential(
        torch.nn.Conv2d(3, 8, 3), torch.nn.BatchNorm2d(8), torch.nn.SiLU(),
        torch.nn.Conv2d(8, 8, 3, groups=8), torch.nn.Flatten(), torch.nn.Linear(8 * 12 * 12, 4),
    )  # fmt: skip
    x = torch.randn(2, 3, 16, 16)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(2):
            model(x).square().mean().backward()
    want = {e.key: e.self_cpu_time_total for e in prof.key_averages()}
    got = self_times(prof)
    assert set(got) == set(want) and len(want) > 20
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-9, abs=1e-6), k
    # nesting: a convolution's self time is less than its total (its children run inside it)
    total = {e.key: e.cpu_time_total for e in prof.key_averages()}
    assert got["aten::conv2d"] < total["aten::conv2d"]


def test_op_breakdown_adds_up_to_the_wall_time() -> None:
    lin = torch.nn.Linear(16, 16)
    x = torch.randn(8, 16)
    parts = op_breakdown(lambda: lin(x).relu().sum().backward())
    ops = sum(v for k, v in parts.items() if k not in ("other", "wall"))
    assert parts["conv_gemm"] > 0 and parts["elementwise"] > 0
    assert 0 < ops <= parts["wall"]  # self times of ops on this thread, inside the step
    assert parts["other"] == pytest.approx(parts["wall"] - ops)
