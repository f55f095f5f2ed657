"""The fast supernet layer (archtools.nn.fused.layer): same function, gradients, state as naive.

The naive reference is :class:`archtools.nn.MixedLayer` / ``Network(None, K)`` (every
candidate run on its own and summed). Each test builds a naive module, a fast one sharing or
copying its parameters, and compares outputs, gradients (input, every weight, gate weights and
the alphas behind them) and batch-norm running statistics after the step.
"""

from __future__ import annotations

import copy
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.overrides import TorchFunctionMode

from archtools.errors import ArchtoolsError
from archtools.flops import expected_flops, space_costs
from archtools.nn import MixedLayer, Network
from archtools.nn.fused import kernels
from archtools.nn.fused.layer import FastMixedLayer, to_fast, to_naive
from archtools.nn.fused.ops import depthwise_conv, seg_linear
from archtools.nn.gates import GATES, get_gate
from archtools.search.prune import CandidatePruner
from archtools.space import CANDIDATE_NAMES, LAYERS, NUM_LAYERS, get_candidate

RESTRICTED = ["k3_e1_g3", "k5_e3_g5", "k7_e6_g3", "skip"]


def _pair(layer: int, names: list[str], **kw: object) -> tuple[MixedLayer, FastMixedLayer]:
    torch.manual_seed(layer)
    naive = MixedLayer(LAYERS[layer], names).train()
    fast = FastMixedLayer.from_mixed(copy.deepcopy(naive), **kw)  # type: ignore[arg-type]
    return naive, fast


def _step(
    mod: nn.Module, x: Tensor, alpha: Tensor, weights_of: object, seed: int = 0
) -> tuple[Tensor, list[Tensor]]:
    x = x.detach().clone().requires_grad_(True)
    a = alpha.detach().clone().requires_grad_(True)
    y = mod(x, weights_of(a))  # type: ignore[operator]
    g = torch.randn(y.shape, generator=torch.Generator().manual_seed(seed))
    grads = torch.autograd.grad(y, [x, a, *mod.parameters()], g)
    return y.detach(), list(grads)


def _close(a: list[Tensor], b: list[Tensor], rtol: float = 1e-4, atol: float = 1e-5) -> None:
    assert len(a) == len(b)
    for i, (u, v) in enumerate(zip(a, b, strict=True)):
        scale = float(u.detach().abs().max()) if u.numel() else 0.0
        assert torch.allclose(u, v, rtol=rtol, atol=atol * max(scale, 1.0)), (i, u.shape)


def _buffers_close(a: nn.Module, b: nn.Module) -> None:
    for (ka, u), (kb, v) in zip(a.named_buffers(), b.named_buffers(), strict=True):
        assert ka == kb
        assert torch.allclose(u.float(), v.float(), rtol=1e-5, atol=1e-6), ka


@pytest.mark.parametrize("layer", [0, 3])
def test_all_19_candidates_match_naive(layer: int) -> None:
    naive, fast = _pair(layer, list(CANDIDATE_NAMES), checkpoint="none")
    lay = LAYERS[layer]
    x = torch.randn(2, lay.cin, 12, 12)
    alpha = torch.rand(19) + 0.5
    y0, g0 = _step(naive, x, alpha, lambda a: a * a)
    y1, g1 = _step(fast, x, alpha, lambda a: a * a)
    assert torch.allclose(y0, y1, rtol=1e-4, atol=1e-5)
    _close(g0, g1)
    _buffers_close(naive, fast)  # running stats advanced once, identically


@pytest.mark.parametrize("mode", ["none", "lean"])
@pytest.mark.parametrize("gate", sorted(GATES))
@pytest.mark.parametrize("layer", [1, 9])
def test_every_gate_type(gate: str, layer: int, mode: str) -> None:
    naive, fast = _pair(layer, RESTRICTED, checkpoint=mode)
    idx = [get_candidate(n).index for n in naive.names]
    mask = torch.zeros(19, dtype=torch.bool)
    mask[idx] = True
    g = get_gate(gate)

    def weights_of(a: Tensor) -> Tensor:
        return g(a, mask, 0.3)[idx]

    x = torch.randn(2, LAYERS[layer].cin, 10, 10)
    alpha = torch.randn(19)
    y0, g0 = _step(naive, x, alpha, weights_of)
    y1, g1 = _step(fast, x, alpha, weights_of)
    assert torch.allclose(y0, y1, rtol=1e-4, atol=1e-5)
    _close(g0, g1)
    assert float(g1[1].abs().sum()) > 0  # the alphas do get a gradient


def test_eval_mode_and_no_weights() -> None:
    naive, fast = _pair(5, RESTRICTED)
    naive.eval()
    fast.eval()
    x = torch.randn(2, 80, 6, 6)
    with torch.no_grad():
        assert torch.allclose(naive(x), fast(x), rtol=1e-4, atol=1e-5)
        w = torch.rand(len(RESTRICTED))
        assert torch.allclose(naive(x, w), fast(x, w), rtol=1e-4, atol=1e-5)


def test_checkpointing_gives_the_same_result() -> None:
    _, plain = _pair(0, RESTRICTED, checkpoint="none")
    _, ckpt = _pair(0, RESTRICTED, checkpoint="all")
    x = torch.randn(2, 32, 12, 12)
    alpha = torch.rand(len(RESTRICTED)) + 0.5
    y0, g0 = _step(plain, x, alpha, lambda a: a)
    y1, g1 = _step(ckpt, x, alpha, lambda a: a)
    assert torch.equal(y0, y1)
    _close(g0, g1, rtol=1e-6, atol=1e-7)
    _buffers_close(plain, ckpt)  # the recomputation did not update the statistics again


@pytest.mark.parametrize("layer", [0, 1, 9, 13])
def test_lean_backward_float64_equals_naive(layer: int) -> None:
    """All 19 candidates (both Ghost kernels, strides 1 and 2): the hand-written backward."""
    naive, lean = _pair(layer, list(CANDIDATE_NAMES), checkpoint="lean")
    naive.double()
    lean.double()
    x = torch.randn(3, LAYERS[layer].cin, 9, 8, dtype=torch.float64)
    alpha = torch.rand(19, dtype=torch.float64) + 0.5
    y0, g0 = _step(naive, x, alpha, lambda a: a * a)
    y1, g1 = _step(lean, x, alpha, lambda a: a * a)
    _close([y0, *g0], [y1, *g1], rtol=1e-10, atol=1e-11)
    _buffers_close(naive, lean)  # running statistics advanced once, identically
    tracked = {int(b) for k, b in lean.named_buffers() if k.endswith("num_batches_tracked")}
    assert tracked == {1}


@pytest.mark.parametrize(("layer", "dtype"), [(1, torch.float64), (9, torch.float64),
                                              (13, torch.float64), (9, torch.float32)])
def test_merged_chunk_equals_naive(layer: int, dtype: torch.dtype) -> None:
    """Small inputs: all candidates as one chunk, depthwise kernels 3 and 5 padded to 7."""
    naive, lean = _pair(layer, list(CANDIDATE_NAMES), checkpoint="lean")
    naive.to(dtype)
    lean.to(dtype)
    x = torch.randn(3, LAYERS[layer].cin, 5, 6, dtype=dtype)
    assert len(lean.chunks()) == 3 and lean.merge_px >= 30
    assert len(lean._chunks_for(x)) == 1  # merged: 30 pixels
    (merged,) = lean._chunks_for(x)
    assert {b.dw.kernel_size[0] for b in merged.blocks} == {3, 5, 7}
    alpha = torch.rand(19, dtype=dtype) + 0.5
    y0, g0 = _step(naive, x, alpha, lambda a: a * a)
    y1, g1 = _step(lean, x, alpha, lambda a: a * a)
    if dtype == torch.float64:
        _close([y0, *g0], [y1, *g1], rtol=1e-10, atol=1e-11)
    else:  # the native ranged weight gradients of the padded kernels
        _close([y0, *g0], [y1, *g1], rtol=1e-3, atol=1e-4)
    _buffers_close(naive, lean)
    lean.merge_px = 0  # never merged: the three chunks of the same step
    assert len(lean._chunks_for(x)) == 3
    y2, g2 = _step(lean, x, alpha, lambda a: a * a)
    _close([y1, *g1], [y2, *g2], rtol=1e-4, atol=1e-5)


def _saved_bytes(mod: nn.Module, x: Tensor, w: Tensor) -> int:
    """Bytes the autograd graph of ``mod(x, w)`` keeps for its backward pass."""
    total = [0]

    def pack(t: Tensor) -> Tensor:
        total[0] += t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        mod(x, w)
    return total[0]


def test_lean_recompute_equals_naive_and_keeps_less() -> None:
    """Chunks above ``checkpoint_mb`` keep only z1 and recompute their depthwise convs."""
    names = ["k3_e1_g3", "k3_e3_g5", "k3_e6_g3", "k7_e3_g5", "k7_e1_g3", "skip"]
    naive, lean = _pair(1, names, checkpoint="lean", checkpoint_mb=0.0)
    _, part = _pair(1, names, checkpoint="lean", checkpoint_mb=0.0)
    _, keep = _pair(1, names, checkpoint="lean")
    assert lean.keep_largest == 0  # the default: every large chunk recomputes
    part.keep_largest = 1  # the K=7 chunk keeps its conv outputs
    for m in (naive, lean, part, keep):
        m.double()
    x = torch.randn(2, 16, 10, 10, dtype=torch.float64)
    alpha = torch.rand(len(names), dtype=torch.float64) + 0.5
    y0, g0 = _step(naive, x, alpha, lambda a: a)
    for m in (lean, part):
        y1, g1 = _step(m, x, alpha, lambda a: a)
        _close([y0, *g0], [y1, *g1], rtol=1e-10, atol=1e-11)
    _buffers_close(naive, lean)  # statistics advanced once: the recompute leaves them alone
    w = alpha.detach()
    saved = [_saved_bytes(m, x, w) for m in (lean, part, keep)]
    assert saved[0] < 0.75 * saved[2]
    assert saved[0] < saved[1] < saved[2]  # the K=3 chunk recomputes, the K=7 one keeps


@pytest.mark.native
def test_lean_fused_projection_equals_aten_path() -> None:
    """float32: SE + projection in the native kernels against the same step through aten."""
    if not kernels.available():
        pytest.skip(f"native kernels not available: {kernels.load_error()}")
    names = ["k3_e1_g3", "k3_e3_g5", "k3_e6_g3", "k5_e6_g5", "k7_e3_g3", "k7_e6_g5"]
    _, fused = _pair(0, names, checkpoint="lean")
    unfused = copy.deepcopy(fused)
    unfused.options = replace(fused.options, native_proj_max_q=0)  # the aten path
    x = torch.randn(2, 32, 16, 16)
    alpha = torch.rand(len(names)) + 0.5
    assert fused.chunks()[0].blocks[0].g2.width <= fused.options.native_proj_max_q  # fused
    y0, g0 = _step(fused, x, alpha, lambda a: a)
    y1, g1 = _step(unfused, x, alpha, lambda a: a)
    _close([y0, *g0], [y1, *g1], rtol=1e-4, atol=1e-5)  # float32 summation orders differ
    _buffers_close(fused, unfused)


@pytest.mark.native
@pytest.mark.parametrize(("layer", "recompute"), [(0, False), (0, True), (1, True)])
def test_lean_native_depthwise_equals_onednn_path(layer: int, recompute: bool) -> None:
    """float32 on a 16x16 plane: the depthwise convs in ``kernels.dw_act`` (the activation
    applied on the fly, statistics summed as written, the stride-1 input gradient) against
    the same step through oneDNN convs, and against naive."""
    if not kernels.available():
        pytest.skip(f"native kernels not available: {kernels.load_error()}")
    names = ["k3_e1_g3", "k3_e3_g5", "k5_e6_g5", "k7_e3_g3", "k7_e6_g5", "skip"]
    naive, native = _pair(layer, names, checkpoint="lean", checkpoint_mb=0.0 if recompute else 1e3)
    onednn = copy.deepcopy(native)
    onednn.options = replace(native.options, native_conv_min_px=10**9)  # oneDNN convs
    x = torch.randn(2, LAYERS[layer].cin, 16, 16)
    alpha = torch.rand(len(names)) + 0.5
    assert native.options.native_conv_min_px <= 16 * 16  # the native path runs here
    y0, g0 = _step(native, x, alpha, lambda a: a)
    y1, g1 = _step(onednn, x, alpha, lambda a: a)
    _close([y0, *g0], [y1, *g1], rtol=1e-4, atol=1e-5)  # float32 summation orders differ
    _buffers_close(native, onednn)
    y2, g2 = _step(naive, x, alpha, lambda a: a)
    assert torch.allclose(y0, y2, rtol=1e-4, atol=1e-5)
    _close(g0, g2, rtol=1e-3, atol=1e-4)


@pytest.mark.native
@pytest.mark.parametrize(
    ("layer", "names", "size"),
    [
        (0, RESTRICTED, 16),  # one candidate per chunk
        (1, ["k5_e1_g3", "k5_e3_g5", "k5_e6_g3", "k5_e6_g5"], 12),  # cheap kernels 3 and 5
    ],
)
def test_lean_float32_with_native_kernel(layer: int, names: list[str], size: int) -> None:
    """float32, where the native depthwise gradient runs (when a compiler is here)."""
    naive, lean = _pair(layer, names, checkpoint="lean")
    x = torch.randn(2, LAYERS[layer].cin, size, size)
    alpha = torch.rand(len(names)) + 0.5
    y0, g0 = _step(naive, x, alpha, lambda a: a)
    y1, g1 = _step(lean, x, alpha, lambda a: a)
    assert torch.allclose(y0, y1, rtol=1e-4, atol=1e-5)
    _close(g0, g1, rtol=1e-3, atol=1e-4)
    _buffers_close(naive, lean)
    if layer == 1:  # the split weight gradient of the padded cheap conv
        (chunk,) = lean.chunks()
        assert {b.g1.kernel for b in chunk.blocks} == {3, 5}


def test_finer_recomputation_in_pieces_gives_the_same_result() -> None:
    names = ["k3_e1_g3", "k3_e3_g5", "k3_e6_g3", "k5_e3_g3", "skip"]  # a K=3 chunk of 3
    naive, whole = _pair(0, names, checkpoint="all", split_mb=None)
    _, pieces = _pair(0, names, checkpoint="all", split_mb=0.13)
    for m in (naive, whole, pieces):  # float64: the three sums agree to rounding
        m.double()
    x = torch.randn(2, 32, 8, 8, dtype=torch.float64)
    cut = [len(pieces._pieces(ch, x)) for ch in pieces.chunks()]
    assert max(cut) > 1 and sum(cut) > len(pieces.chunks())  # the split really happened
    alpha = torch.rand(len(names), dtype=torch.float64) + 0.5
    y0, g0 = _step(naive, x, alpha, lambda a: a)
    y1, g1 = _step(whole, x, alpha, lambda a: a)
    y2, g2 = _step(pieces, x, alpha, lambda a: a)
    _close([y0, *g0], [y2, *g2], rtol=1e-10, atol=1e-11)
    _close([y1, *g1], [y2, *g2], rtol=1e-10, atol=1e-11)
    _buffers_close(naive, pieces)  # statistics advanced once, as in the naive layer


def test_whole_network_float64_is_exact() -> None:
    torch.manual_seed(0)
    names = [["k7_e1_g5", "skip"]] * NUM_LAYERS  # the strip weight gradient (K > 3) and skip
    naive = Network(None, 9, names).double().train()
    fast = to_fast(copy.deepcopy(naive), checkpoint="all")
    x = torch.randn(2, 3, 32, 32, dtype=torch.float64)
    target = torch.rand(2, 9, 8, 8, dtype=torch.float64)
    res = []
    for net in (naive, fast):
        alpha = [torch.ones(2, dtype=torch.float64, requires_grad=True) for _ in range(16)]
        fw = torch.full((4,), 0.25, dtype=torch.float64, requires_grad=True)
        out = net(x, [a * a / (a * a + 0.1) for a in alpha], fw)
        F.mse_loss(out, target).backward()
        res.append([out.detach(), *[a.grad for a in alpha], *[p.grad for p in net.parameters()]])
    scale = max(float(u.abs().max()) for u in res[0])
    for u, v in zip(*res, strict=True):
        assert float((u - v).abs().max()) <= 1e-7 * scale  # float32 rounding: ~1e-3 here


def test_state_dict_loads_both_ways() -> None:
    naive = Network(None, 9, [RESTRICTED] * NUM_LAYERS)
    fast = to_fast(Network(None, 9, [RESTRICTED] * NUM_LAYERS))
    assert list(fast.state_dict()) == list(naive.state_dict())
    fast.load_state_dict(naive.state_dict())
    naive.load_state_dict(fast.state_dict())
    assert type(to_naive(fast).layers[0]) is MixedLayer


def test_fused_ops_against_torch() -> None:
    x = torch.randn(2, 6, 11, 9, requires_grad=True)
    for k in (3, 5, 7):
        for s in (1, 2):
            w = torch.randn(6, 1, k, k, requires_grad=True)
            ref = F.conv2d(x, w, None, s, k // 2, 1, 6)
            out = depthwise_conv(x, w, s)
            assert torch.allclose(out, ref, atol=1e-5)
            g = torch.randn(ref.shape)
            _close(
                list(torch.autograd.grad(ref, [x, w], g)), list(torch.autograd.grad(out, [x, w], g))
            )
    rows = torch.randn(5, 7, requires_grad=True)
    ws = [torch.randn(2, 3, requires_grad=True), torch.randn(4, 4, requires_grad=True)]
    ref = torch.block_diag(*ws)
    _close([rows @ ref.t()], [seg_linear(rows, [3, 4], ws)])


def test_pruning_leaves_the_computation_and_the_flops() -> None:
    naive, fast = _pair(2, list(CANDIDATE_NAMES), checkpoint="none")
    held = torch.zeros(NUM_LAYERS, 19, dtype=torch.bool)
    held[2] = True
    pruner = CandidatePruner(held, threshold=0.05, patience=3)
    keep = ["k3_e3_g5", "k7_e1_g3", "skip"]
    w = torch.full((NUM_LAYERS, 19), 0.01)
    for n in keep:
        w[2, get_candidate(n).index] = 0.6
    assert [pruner.update(w) for _ in range(3)] == [False, False, True]
    assert int(pruner.live.sum()) == 3
    layers = nn.ModuleList([nn.Identity(), nn.Identity(), fast])
    pruner.apply(layers)
    assert [n for n, a in zip(fast.names, fast.active, strict=True) if a] == keep
    # the pruned layer computes the survivors' sum, and only their parameters get gradients
    x = torch.randn(2, 24, 12, 12)
    lw = w[2, [get_candidate(n).index for n in fast.names]]
    y = fast(x, lw)
    y.sum().backward()
    for name, blk in fast.blocks.items():
        has_grad = any(p.grad is not None for p in blk.parameters())
        assert has_grad == (name in keep), name
    small = MixedLayer(LAYERS[2], keep)
    small.load_state_dict({k: v for k, v in naive.state_dict().items() if k.split(".")[1] in keep})
    ref = small.train()(x, torch.tensor([0.6, 0.6, 0.6]))
    assert torch.allclose(y.detach(), ref.detach(), rtol=1e-4, atol=1e-5)
    # the expected-FLOPs term with the live mask drops the pruned candidates
    costs = space_costs(32, 32)
    p = torch.tensor([1.0, 0, 0, 0])
    live = expected_flops(costs, w * pruner.live, p) - costs.fixed_flops - costs.fusion_flops[0]
    assert float(live) == pytest.approx(0.6 * sum(
        float(costs.candidate_flops[2, get_candidate(n).index]) for n in keep
    ), rel=1e-6)  # fmt: skip
    # the state goes into checkpoints
    again = CandidatePruner(held)
    again.load_state_dict(pruner.state_dict())
    assert torch.equal(again.live, pruner.live) and again.patience == 3


def test_pruner_keeps_one_per_layer_and_bad_input() -> None:
    held = torch.ones(NUM_LAYERS, 19, dtype=torch.bool)
    pruner = CandidatePruner(held, threshold=0.5, patience=1)
    w = torch.rand(NUM_LAYERS, 19) * 0.1
    assert pruner.update(w)
    assert pruner.live.sum(dim=1).tolist() == [1] * NUM_LAYERS
    assert pruner.live[0, int(w[0].argmax())]
    with pytest.raises(ArchtoolsError, match="patience"):
        CandidatePruner(held, patience=0)
    with pytest.raises(ArchtoolsError, match="expected weights"):
        pruner.update(torch.zeros(3))
    _, fast = _pair(0, RESTRICTED)
    with pytest.raises(ArchtoolsError, match="at least one"):
        fast.set_active([False] * len(RESTRICTED))
    with pytest.raises(ArchtoolsError, match="checkpoint must be"):
        FastMixedLayer(LAYERS[0], RESTRICTED, checkpoint="sometimes")  # type: ignore[arg-type]


@pytest.mark.parametrize("gate", sorted(GATES))
def test_supernet_impl_switch_per_gate(gate: str) -> None:
    from archtools.nn.supernet import Supernet

    x = torch.randn(2, 3, 32, 32)
    res = []
    for impl in ("naive", "fast"):
        torch.manual_seed(0)
        # eval-mode BN: at 32x32 the deepest maps are 1x1, and batch statistics over two
        # values would amplify float32 rounding; train-mode BN is compared layer by layer above
        sn = Supernet(9, allowed=RESTRICTED, gate=gate, impl=impl).eval()
        with torch.no_grad():
            sn.alpha.copy_(torch.linspace(-1.0, 1.5, sn.alpha.numel()).view_as(sn.alpha))
        out = sn(x, fusion_weights=torch.full((4,), 0.25))
        out.square().mean().backward()
        assert sn.alpha.grad is not None
        res.append((out.detach(), sn.alpha.grad, next(iter(sn.weight_parameters())).grad))
    (o0, a0, w0), (o1, a1, w1) = res
    assert type(sn.net.layers[0]).__name__ == "FastMixedLayer"
    for u, v in ((o0, o1), (a0, a1), (w0, w1)):
        assert v is not None and u is not None
        assert float((u - v).norm()) <= 1e-4 * float(u.norm())
    with pytest.raises(ArchtoolsError, match="impl must be"):
        Supernet(9, allowed=RESTRICTED, impl="quick")


def test_activations_option_reaches_the_layers() -> None:
    from archtools.nn.supernet import Supernet
    from archtools.search.config import build_search_config

    sn = Supernet(9, allowed=RESTRICTED, impl="fused", activations="all")
    assert {layer.checkpoint for layer in sn.net.layers} == {"all"}
    default = Supernet(9, allowed=RESTRICTED, impl="fused").net.layers
    assert {layer.checkpoint for layer in default} == {"lean"}
    with pytest.raises(ArchtoolsError, match="activations must be one of"):
        Supernet(9, allowed=RESTRICTED, activations="sometimes")
    assert build_search_config({}, {"activations": "none"}).activations == "none"
    with pytest.raises(ArchtoolsError, match="activations"):
        build_search_config({}, {"activations": "sometimes"})



class _HostData(TorchFunctionMode):
    """Records what, on a GPU, would copy host data to the device (a blocking copy): indexing
    by a Python list or a bool mask, and tensors built from Python data (``torch.tensor``)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        if func is torch.Tensor.__getitem__:
            idx = args[1] if isinstance(args[1], tuple) else (args[1],)
            for i in idx:
                if isinstance(i, list) or (isinstance(i, Tensor) and i.dtype == torch.bool):
                    self.calls.append(f"indexing by {type(i).__name__}")
        elif func in (torch.tensor, torch.as_tensor):
            self.calls.append(func.__name__)
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("impl", ["naive", "fused"])
def test_supernet_forward_on_meta_has_no_host_sync(impl: str) -> None:
    """The whole forward and backward run on the meta device (a data-dependent op such as
    ``nonzero``, boolean-mask indexing or ``.item()`` fails there), and nothing in them
    indexes by a Python list or mask or builds a tensor from Python data (on a GPU, each is a
    blocking host-to-device copy)."""
    from archtools.nn.supernet import Supernet

    sn = Supernet(9, allowed=RESTRICTED, fusions=["simple", "se"], impl=impl).train()
    sn.set_live(sn.mask.clone())
    sn = sn.to("meta")
    x = torch.randn(2, 3, 32, 32, device="meta")
    with _HostData() as mode:
        out = sn(x)
        out.sum().backward()
    assert out.shape == (2, 9, 8, 8) and out.device.type == "meta"
    assert mode.calls == []
    assert sn.alpha.grad is not None and sn.alpha.grad.device.type == "meta"
