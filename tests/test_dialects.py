"""Every FLOPs dialect equals its real tool, to the integer, on this project's own network.

For each dialect the tool (:data:`archtools.verify.TOOL_OF`) is run, batch 1, on:

* every candidate of two layers (a stride-2 and an identity-residual one), every fusion, the
  stem and the head, each on the input it gets inside the network, at two sizes;
* the whole network of four sampled architectures, one per fusion;
* (slow) the network holding every candidate on every layer and every fusion, at once;

in eval mode and, for the tools that have a training mode (fvcore, DeepSpeed's FlopsProfiler,
torchinfo, FlopCounterMode's backward) or that force eval mode whatever the module's mode
(thop, ptflops, calflops), in training mode too. Tools missing from the environment (the
``counters`` extra) are skipped. thop 0.1.1 is checked against recorded counts in
``tests/test_dialects_recorded.py``.
"""

from __future__ import annotations

import importlib.util
import sys

import pytest
import torch

from archtools.nn.network import Network
from archtools.space import Arch
from archtools.verify import (
    PROOF_EVAL_SIZES,
    PROOF_LAYERS,
    PROOF_TRAIN_SIZES,
    TOOL_OF,
    tool_count,
    verify_dialect,
    verify_dialect_arch,
    verify_dialect_supernet,
    whole_network_archs,
)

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
TRAINING = ["fvcore", "deepspeed", "torchinfo", "torch-train", "thop", "ptflops-pytorch"]
N_PARTS = 19 * len(PROOF_LAYERS) + 6  # + 4 fusions, stem, head


def _installed(package: str) -> bool:
    # a package the runner loaded without its __init__ (calflops) has no __spec__
    return package in sys.modules or importlib.util.find_spec(package) is not None


def _need(dialect: str) -> None:
    if not _installed(PACKAGE[dialect]):
        pytest.skip(f"{PACKAGE[dialect]} not installed (pip install archtools[counters])")


def _assert_ok(rep) -> None:  # type: ignore[no-untyped-def]
    assert rep.ok, "\n".join(map(str, rep.mismatches[:10]))
    assert len(rep.checks) == N_PARTS


def test_every_measured_dialect_has_a_tool() -> None:
    assert set(MEASURED) == set(TOOL_OF) - {"fma2"}


# The networks counted are built once per test process (tests/conftest.py); every tool run
# leaves them as built.


@pytest.mark.parametrize("dialect", MEASURED)
def test_parts_eval_small(dialect: str, all_candidates_network: Network) -> None:
    _need(dialect)
    net = all_candidates_network
    _assert_ok(verify_dialect(dialect, *PROOF_EVAL_SIZES[1], layers=PROOF_LAYERS, network=net))


@pytest.mark.slow
@pytest.mark.parametrize("dialect", MEASURED)
def test_parts_eval_large(dialect: str, all_candidates_network: Network) -> None:
    _need(dialect)
    net = all_candidates_network
    _assert_ok(verify_dialect(dialect, *PROOF_EVAL_SIZES[0], layers=PROOF_LAYERS, network=net))


@pytest.mark.slow
@pytest.mark.parametrize("dialect", TRAINING)
def test_parts_training(dialect: str, all_candidates_network: Network) -> None:
    # at the first training size; the whole networks run training mode at the second
    _need(dialect)
    rep = verify_dialect(dialect, *PROOF_TRAIN_SIZES[0], training=True, layers=PROOF_LAYERS,
                         network=all_candidates_network)  # fmt: skip
    _assert_ok(rep)


@pytest.mark.parametrize("dialect", MEASURED)
def test_whole_networks_one_per_fusion(
    dialect: str, proof_networks: list[tuple[Arch, Network]]
) -> None:
    _need(dialect)
    assert [a for a, _ in proof_networks] == whole_network_archs()
    for arch, net in proof_networks:
        check = verify_dialect_arch(dialect, arch, *PROOF_EVAL_SIZES[1], network=net)
        assert check.ok, check
        if dialect in TRAINING:
            check = verify_dialect_arch(
                dialect, arch, *PROOF_TRAIN_SIZES[1], training=True, network=net
            )
            assert check.ok, check


@pytest.mark.slow
@pytest.mark.parametrize("dialect", MEASURED)
def test_every_candidate_on_every_layer_at_once(
    dialect: str, all_candidates_network: Network
) -> None:
    _need(dialect)
    check = verify_dialect_supernet(dialect, *PROOF_EVAL_SIZES[1], network=all_candidates_network)
    assert check.ok, check


def test_counting_leaves_a_network_as_built(all_candidates_network: Network) -> None:
    # what lets one network serve every proof: no tool leaves a gradient, a hook, a buffer or
    # a changed weight behind (the stem: its input is the image)
    stem = all_candidates_network.stem
    weights = {k: p.detach().clone() for k, p in stem.named_parameters()}
    keys = list(stem.state_dict())
    for dialect in MEASURED:
        if not _installed(PACKAGE[dialect]):
            continue
        for training in (False, True):
            tool_count(TOOL_OF[dialect], stem, torch.zeros(1, 3, 40, 48), training)
            assert list(stem.state_dict()) == keys, dialect
            for m in stem.modules():
                assert not (m._forward_hooks or m._forward_pre_hooks), (dialect, m)
            for k, p in stem.named_parameters():
                assert p.grad is None and torch.equal(p, weights[k]), (dialect, k)


class _SplitGroups(torch.nn.Module):
    """A grouped conv computed as ``groups`` separate convs on channel slices (same result)."""

    def __init__(self, conv: torch.nn.Conv2d) -> None:
        super().__init__()
        g = conv.groups
        cin, cout = conv.in_channels // g, conv.out_channels // g
        self.parts = torch.nn.ModuleList(
            torch.nn.Conv2d(cin, cout, conv.kernel_size, conv.stride, conv.padding, bias=False)
            for _ in range(g)
        )
        self.cin = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Each group's slice through its own conv, concatenated."""
        c = self.cin
        return torch.cat([p(x[:, i * c : (i + 1) * c]) for i, p in enumerate(self.parts)], 1)


@pytest.mark.parametrize("stride", [1, 2])
def test_torch_train_corrected_is_the_tool_on_split_groups(stride: int) -> None:
    # FlopCounterMode counts a grouped conv's weight gradient `groups` times; the same
    # computation as separate single-group convs is counted without the overcount, and that
    # count is the corrected dialect's figure for the grouped op.
    from archtools.flops import get_convention
    from archtools.flops.ops import conv2d
    from archtools.verify import tool_count

    conv = torch.nn.Conv2d(24, 24, 5, stride, 2, groups=24, bias=False)
    x = torch.zeros(1, 24, 12, 10, requires_grad=True)
    out_hw = tuple(conv(x).shape[-2:])
    op = conv2d("dw", 24, 24, 5, out_hw, groups=24)  # type: ignore[arg-type]
    assert tool_count("torch-train", conv, x, True) == get_convention("torch-train").flops(op)
    split = tool_count("torch-train", _SplitGroups(conv), x, True)
    assert split == get_convention("torch-train-corrected").flops(op)
