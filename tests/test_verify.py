"""Analytic FLOPs and params equal fvcore (and fma2 equals FlopCounterMode) as integers.

One fvcore trace of a network holding every candidate on every layer and all four fusions
gives every per-candidate figure at once; the analytic table must match each exactly.
"""

from __future__ import annotations

import pytest

from archtools.nn.network import Network
from archtools.space import SearchSpace
from archtools.verify import verify_arch, verify_fma2, verify_space

FAST_SIZE = (64, 64)
SLOW_SIZES = [(200, 328), (33, 45), (96, 160)]  # non-square, not multiples of 32, the minimum


def _assert_ok(report) -> None:  # type: ignore[no-untyped-def]
    assert report.ok, "\n".join(map(str, report.mismatches[:20]))
    # every candidate on every layer (flops + params), 4 fusions, stem, head, totals
    assert len(report.checks) == 16 * 19 * 2 + 4 * 2 + 2 * 2 + 2


def test_every_candidate_every_layer_every_fusion_fast_size(
    all_candidates_network: Network,
) -> None:
    _assert_ok(verify_space(*FAST_SIZE, network=all_candidates_network))


@pytest.mark.slow
@pytest.mark.parametrize("hw", SLOW_SIZES)
def test_every_candidate_at_more_sizes(hw: tuple[int, int]) -> None:
    _assert_ok(verify_space(*hw, keypoints=11))


def test_fma2_matches_flop_counter_mode(all_candidates_network: Network) -> None:
    rep = verify_fma2(48, 80, network=all_candidates_network)
    assert rep.ok, rep.mismatches[:10]
    assert len(rep.checks) == 16 * 19 + 4 + 1


@pytest.mark.parametrize("seed", [0, 1])
def test_discrete_architectures(seed: int) -> None:
    arch = SearchSpace.full().sample(1, rng=seed)[0]
    rep = verify_arch(arch, 72, 104)
    assert rep.ok, rep.mismatches


def test_a_mismatch_is_reported() -> None:
    # a different keypoint count on the analytic side must show up as a head mismatch
    from archtools.flops import arch_cost
    from archtools.nn import build_network
    from archtools.verify import fvcore_by_module

    arch = SearchSpace.full().sample(1, rng=2)[0]
    measured = fvcore_by_module(build_network(arch, keypoints=9), 64, 64)
    assert arch_cost(arch, 64, 64, keypoints=11).total_flops != measured[""]
    assert arch_cost(arch, 64, 64, keypoints=9).total_flops == measured[""]
