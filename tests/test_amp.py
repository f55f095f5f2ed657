"""AMP: bf16 autocast on the CPU around every implementation and ``activations`` mode.

Tolerances, bf16 against float32 (bf16 keeps 8 bits of mantissa, a relative rounding of
2**-8 ~ 0.4% per op): the loss within ``LOSS_RTOL`` = 5% relative, and every gradient
(input, weights, gate weights, concatenated into one vector) within ``GRAD_RTOL`` = 15%
in relative L2 norm with a cosine similarity of at least ``GRAD_COS`` = 0.99; all finite.
The references are the naive modules in float32 (the fused ones equal them within float32
rounding, ``tests/test_fast_supernet.py``).

The whole supernet at 64x64, batch 2, is held to the loss tolerance and to looser gradient
ones, ``NET_GRAD_RTOL`` = 1.0 and ``NET_GRAD_COS`` = 0.5: its deepest batch norms normalise
over 2 x 2 x 2 values, which amplifies bf16 rounding; measured for the naive supernet itself,
bf16 against float32: loss 0.4772 against 0.4743 (0.6%), gradients 0.55 apart in relative
norm, cosine 0.85.
"""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from archtools.nn import MixedLayer
from archtools.nn.backend import choose_impl
from archtools.nn.fused.layer import CHECKPOINT_MODES, FastMixedLayer
from archtools.nn.supernet import Supernet
from archtools.space import LAYERS

LOSS_RTOL = 0.05
GRAD_RTOL = 0.15
GRAD_COS = 0.99
NET_GRAD_RTOL = 1.0
NET_GRAD_COS = 0.5
NAMES = ["k3_e1_g3", "k5_e3_g5", "skip"]
RESTRICTED = ["k3_e1_g3", "k5_e3_g5", "k7_e6_g3", "skip"]


def _layer_step(mod: nn.Module, x: Tensor, w: Tensor, amp: bool) -> tuple[Tensor, Tensor]:
    """Loss and the concatenated gradient of (x, w, parameters) of one step."""
    x = x.clone().requires_grad_(True)
    w = w.clone().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
        y = mod(x, w)
        loss = (y.float() * torch.linspace(-1, 1, y.numel()).view_as(y)).sum() / y.numel()
    grads = torch.autograd.grad(loss, [x, w, *mod.parameters()], allow_unused=True)
    flat = [g.float().flatten() for g in grads if g is not None]
    return loss.detach().float(), torch.cat(flat)


def _assert_close(
    loss: Tensor,
    grad: Tensor,
    ref_loss: Tensor,
    ref_grad: Tensor,
    rtol: float = GRAD_RTOL,
    min_cos: float = GRAD_COS,
) -> None:
    assert bool(torch.isfinite(loss)) and bool(torch.isfinite(grad).all())
    assert float((loss - ref_loss).abs()) <= LOSS_RTOL * float(ref_loss.abs()) + 1e-6
    assert grad.shape == ref_grad.shape
    rel = float((grad - ref_grad).norm() / ref_grad.norm())
    cos = float(F.cosine_similarity(grad, ref_grad, dim=0))
    assert rel <= rtol and cos >= min_cos, (rel, cos)


def test_fused_layer_under_autocast_reproduces_and_runs() -> None:
    """The case of issue 16: the fused layer's autograd path (``all``) under bf16 autocast.

    Before the fix ``_SegLinear.backward`` multiplied a bf16 gradient by float32 weights:
    ``RuntimeError: self and mat2 must have the same dtype``.
    """
    torch.manual_seed(0)
    fast = FastMixedLayer.from_mixed(MixedLayer(LAYERS[2], NAMES), checkpoint="all").train()
    x = torch.randn(2, 24, 16, 16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = fast(x, torch.tensor([0.2, 0.5, 0.3]))
    y.float().square().mean().backward()
    grads = [p.grad for p in fast.parameters() if p.grad is not None]
    assert grads and all(bool(torch.isfinite(g).all()) for g in grads)


@pytest.mark.parametrize("mode", CHECKPOINT_MODES)
def test_layer_bf16_close_to_float32(mode: str) -> None:
    torch.manual_seed(1)
    naive = MixedLayer(LAYERS[2], NAMES).train()
    fused = FastMixedLayer.from_mixed(copy.deepcopy(naive), checkpoint=mode)  # type: ignore[arg-type]
    x = torch.randn(2, 24, 16, 16)
    w = torch.tensor([0.2, 0.5, 0.3])
    ref = _layer_step(copy.deepcopy(naive), x, w, amp=False)
    _assert_close(*_layer_step(copy.deepcopy(naive), x, w, amp=True), *ref)
    _assert_close(*_layer_step(fused, x, w, amp=True), *ref)


def _net_step(sn: Supernet, x: Tensor, target: Tensor, amp: bool) -> tuple[Tensor, Tensor]:
    sn.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
        out = sn(x, fusion_weights=torch.full((4,), 0.25))
        loss = F.mse_loss(out.float(), target)
    loss.backward()
    grads = [p.grad for p in sn.parameters() if p.grad is not None]
    return loss.detach(), torch.cat([g.float().flatten() for g in grads])


@pytest.mark.slow
def test_supernet_bf16_close_to_float32() -> None:
    """Every implementation and ``activations`` mode, the whole supernet at 64x64, batch 2."""
    x = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    target = torch.rand(2, 9, 16, 16, generator=torch.Generator().manual_seed(1))

    def build(impl: str, mode: str = "lean") -> Supernet:
        torch.manual_seed(0)
        choice = choose_impl("cpu", requested=impl, activations=mode)
        return Supernet(9, allowed=RESTRICTED, impl=choice, activations=mode).train()

    ref = _net_step(build("naive"), x, target, amp=False)
    tol = (NET_GRAD_RTOL, NET_GRAD_COS)
    _assert_close(*_net_step(build("naive"), x, target, amp=True), *ref, *tol)
    for mode in CHECKPOINT_MODES:
        _assert_close(*_net_step(build("fused", mode), x, target, amp=True), *ref, *tol)
