"""Every FLOPs dialect equals its real tool, to the integer, on this project's own network.

For each dialect the tool (:data:`archtools.verify.TOOL_OF`) is run on every candidate of four
layers, every fusion, the stem and the head (each with the input it gets in the network, batch
1) at two sizes, and on the whole network of four sampled architectures (one per fusion); in
eval mode and, for the tools with a training mode or that force eval, in training mode. The
slow test runs every candidate on every layer. Tools missing from the environment (the
``counters`` extra) are skipped. thop 0.1.1 is checked against recorded counts in
``tests/test_dialects_recorded.py``.
"""

from __future__ import annotations

import importlib.util

import pytest

from archtools.verify import (
    PROOF_EVAL_SIZES,
    PROOF_LAYERS,
    PROOF_TRAIN_SIZES,
    TOOL_OF,
    proof_archs,
    verify_dialect,
    verify_dialect_arch,
)

NET_SIZE = (64, 64)

PACKAGE = {
    "fvcore": "fvcore",
    "torch": "torch",
    "torch-train": "torch",
    "thop": "thop",
    "ptflops-pytorch": "ptflops",
    "ptflops-pytorch-nofunc": "ptflops",
    "ptflops-aten": "ptflops",
    "deepspeed": "deepspeed",
    "calflops": "calflops",
    "torchinfo": "torchinfo",
    "macs": "deepspeed",
}
MEASURED = list(PACKAGE)
# tools with a training mode (fvcore, deepspeed's FlopsProfiler, torchinfo's mode="train",
# FlopCounterMode's backward) and tools that force eval mode whatever the module's mode
TRAINING = [
    "fvcore",
    "deepspeed",
    "torchinfo",
    "torch-train",
    "thop",
    "ptflops-pytorch",
    "calflops",
]


def _need(dialect: str) -> None:
    if importlib.util.find_spec(PACKAGE[dialect]) is None:
        pytest.skip(f"{PACKAGE[dialect]} not installed (pip install archtools[counters])")


def _assert_ok(rep, n: int) -> None:  # type: ignore[no-untyped-def]
    assert rep.ok, "\n".join(map(str, rep.mismatches[:10]))
    assert len(rep.checks) == n


def test_every_measured_dialect_has_a_tool() -> None:
    assert set(MEASURED) == set(TOOL_OF) - {"fma2"}


@pytest.mark.parametrize("hw", PROOF_EVAL_SIZES)
@pytest.mark.parametrize("dialect", MEASURED)
def test_parts_eval(dialect: str, hw: tuple[int, int]) -> None:
    _need(dialect)
    _assert_ok(verify_dialect(dialect, *hw, layers=PROOF_LAYERS), 19 * len(PROOF_LAYERS) + 6)


@pytest.mark.parametrize("hw", PROOF_TRAIN_SIZES)
@pytest.mark.parametrize("dialect", TRAINING)
def test_parts_training(dialect: str, hw: tuple[int, int]) -> None:
    _need(dialect)
    rep = verify_dialect(dialect, *hw, training=True, layers=PROOF_LAYERS)
    _assert_ok(rep, 19 * len(PROOF_LAYERS) + 6)


@pytest.mark.parametrize("dialect", MEASURED)
def test_whole_networks_one_per_fusion(dialect: str) -> None:
    _need(dialect)
    for arch in proof_archs():
        check = verify_dialect_arch(dialect, arch, *NET_SIZE)
        assert check.ok, check
        if dialect in TRAINING:
            check = verify_dialect_arch(dialect, arch, *NET_SIZE, training=True)
            assert check.ok, check


@pytest.mark.slow
@pytest.mark.parametrize("dialect", MEASURED)
def test_every_candidate_on_every_layer(dialect: str) -> None:
    _need(dialect)
    _assert_ok(verify_dialect(dialect, 64, 96), 16 * 19 + 6)
