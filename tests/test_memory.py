"""The analytic memory model against what torch itself saves, the planner and the CLI.

Ground truth: a ``torch.autograd.graph.saved_tensors_hooks`` pack hook sees every tensor
autograd saves in a training forward pass (and the loss); the unique storages among them,
parameters and buffers left out, are the saved activations. On the meta device nothing is
allocated, so 512x512 at batch 16 (118 GiB in float32) is counted in seconds.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from archtools.errors import ArchtoolsError
from archtools.flops.memory import memory_dict, training_memory
from archtools.flops.memplan import GIB, largest_batch, plan_memory
from archtools.nn.network import Network
from archtools.nn.supernet import Supernet
from archtools.space import Arch
from archtools.space.arch import mask_from_names, names_from_mask
from archtools.space.shapes import propagate

TOL = 0.10
K = 9


@pytest.fixture(autouse=True)
def _meta_nonzero() -> Iterator[None]:
    # the supernet's forward indexes its fusion weights by a mask of held fusions; on the meta
    # device that needs this flag (every fusion is held where the tests use it)
    import torch.fx.experimental._config as fx_config

    with fx_config.patch(meta_nonzero_assume_all_nonzero=True):
        yield


def measured(model: nn.Module, step: Any, amp: torch.dtype | None = None) -> dict[str, int]:
    """Bytes of the unique storages autograd saves in ``step()``, by part of the network."""
    exclude = {t.untyped_storage()._cdata for t in [*model.parameters(), *model.buffers()]}
    seen: dict[int, tuple[int, str]] = {}
    where = ["stem"]
    hooks = []
    for name, mod in model.named_modules():
        parts = name.split(".")
        label = None
        if len(parts) >= 2 and parts[-2] == "layers":
            label = f"layer{parts[-1]}"
        elif parts[-1] in ("fusion", "head"):
            label = parts[-1]
        if label is not None:
            hooks.append(mod.register_forward_pre_hook(
                lambda m, a, label=label: where.__setitem__(0, label)))  # fmt: skip

    def pack(t: torch.Tensor) -> torch.Tensor:
        s = t.untyped_storage()
        if s._cdata not in exclude and s._cdata not in seen:
            seen[s._cdata] = (s.nbytes(), where[0])
        return t

    try:
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            if amp is None:
                out = step()
            else:
                with torch.autocast("cpu", dtype=amp):
                    out = step()
            where[0] = "loss"
            F.mse_loss(out.float(), torch.zeros(out.shape, device=out.device))
    finally:
        for h in hooks:
            h.remove()
    by: dict[str, int] = {}
    for nbytes, label in seen.values():
        by[label] = by.get(label, 0) + nbytes
    return by


def _compare(model_bytes: dict[str, int], torch_bytes: dict[str, int], parts: bool) -> None:
    total_m, total_t = sum(model_bytes.values()), sum(torch_bytes.values())
    assert abs(total_m - total_t) <= TOL * total_t, (total_m, total_t)
    if parts:  # every layer within 10% (the stem also holds the gates' small tensors)
        for name, b in torch_bytes.items():
            if name.startswith("layer"):
                assert abs(model_bytes[name] - b) <= TOL * b, (name, model_bytes[name], b)


def _supernet_step(device: str, h: int, w: int, n: int) -> tuple[nn.Module, Any]:
    sn = Supernet(K, impl="naive").to(device).train()
    x = torch.randn(n, 3, h, w, device=device)
    return sn, lambda: sn(x)


@pytest.mark.parametrize("h, w, n", [(512, 512, 16), (256, 384, 3), (96, 64, 2)])
def test_naive_supernet_on_meta(h: int, w: int, n: int) -> None:
    sn, step = _supernet_step("meta", h, w, n)
    got = measured(sn, step)
    est = training_memory(h, w, n, keypoints=K)
    _compare(est.part_bytes(), got, parts=True)
    assert est.param_count == sum(p.numel() for p in sn.parameters())


def test_naive_supernet_on_cpu_float32_and_bf16() -> None:
    """Real tensors and real autocast; three candidates per layer (bf16 convs are slow here)."""
    keep = ["k3_e1_g3", "k5_e3_g5", "skip"]
    sn = Supernet(K, allowed=keep, impl="naive").train()
    x = torch.randn(2, 3, 32, 32)
    allowed = [mask_from_names(keep)] * 16
    for amp, dtype in (("off", None), ("bf16", torch.bfloat16)):
        got = measured(sn, lambda: sn(x), dtype)
        est = training_memory(32, 32, 2, amp=amp, allowed=allowed)
        _compare(est.part_bytes(), got, parts=True)


def test_restricted_supernet_on_meta() -> None:
    """Held candidates and fusions restricted: the Network with the supernet's weights."""
    keep = ["k3_e1_g3", "k5_e6_g5", "k7_e3_g3", "skip"]
    names = [keep] * 16
    net = Network(None, K, names).to("meta").train()
    from archtools.nn.fusion import FusionChoice

    net.fusion = FusionChoice(["dilated", "attention"]).to("meta")
    x = torch.randn(4, 3, 128, 160, device="meta")
    lw = [torch.full((len(keep),), 0.25, device="meta", requires_grad=True) for _ in names]
    fw = torch.full((2,), 0.5, device="meta", requires_grad=True)
    got = measured(net, lambda: net(x, lw, fw))
    est = training_memory(
        128, 160, 4, allowed=[mask_from_names(keep)] * 16, fusions=[1, 3], keypoints=K
    )
    _compare(est.part_bytes(), got, parts=True)
    assert est.param_count == sum(p.numel() for p in net.parameters()) + 16 * 19 + 4


ARCHS = [
    Arch((0b1,) * 16, 0),  # k3_e1_g3 everywhere, simple
    Arch(tuple((1 << (i % 19)) | (1 << 18) for i in range(16)), 2),  # two per layer, se
    Arch(tuple(0b1010101010101 << (i % 6) for i in range(16)), 3),
]


@pytest.mark.parametrize("arch", ARCHS, ids=["single", "pairs", "many"])
@pytest.mark.parametrize("h, w, n", [(512, 512, 8), (64, 96, 2)])
def test_discrete_network_on_meta(arch: Arch, h: int, w: int, n: int) -> None:
    net = Network(arch, K).to("meta").train()
    x = torch.randn(n, 3, h, w, device="meta")
    got = measured(net, lambda: net(x))
    est = training_memory(h, w, n, keypoints=K, arch=arch)
    _compare(est.part_bytes(), got, parts=True)
    assert est.param_count == sum(p.numel() for p in net.parameters())


def test_discrete_network_on_cpu_bf16() -> None:
    arch = ARCHS[1]
    net = Network(arch, K).train()
    x = torch.randn(2, 3, 32, 48)
    for amp, dtype in (("off", None), ("bf16", torch.bfloat16)):
        got = measured(net, lambda: net(x), dtype)
        _compare(training_memory(32, 48, 2, arch=arch, amp=amp).part_bytes(), got, parts=False)


def test_half_precision_halves_activations_but_not_state() -> None:
    f32 = training_memory(512, 512, 16)
    f16 = training_memory(512, 512, 16, amp="fp16")
    assert f16.state_bytes == f32.state_bytes
    weights_copy = 2 * sum(p.conv_params for p in f32.parts)
    loss = f32.part_bytes()["loss"]
    halves = (f32.saved_activation_bytes - loss) / 2 + loss + weights_copy
    assert f16.saved_activation_bytes == pytest.approx(halves, rel=1e-3)


def test_the_plan_recomputes_nothing_where_memory_allows() -> None:
    m = training_memory(512, 512, 16)
    need = m.state_bytes + m.saved_activation_bytes
    p = plan_memory(512, 512, 16, device_bytes=int(need / 0.9) + 1)
    assert p.recompute == () and p.fits and p.total_bytes == need


def test_the_plan_recomputes_the_largest_layers_first() -> None:
    p = plan_memory(512, 512, 16, device_bytes=80 * 10**9)
    sizes = p.memory.part_bytes()
    assert p.fits and p.total_bytes <= 0.9 * 80 * 10**9
    assert list(p.recompute) == sorted(p.recompute, key=lambda n: -sizes[n])
    others = [n for n in sizes if n.startswith("layer") and n not in p.recompute]
    assert all(sizes[n] <= min(sizes[r] for r in p.recompute) for n in others)
    assert p.total_bytes < p.memory.state_bytes + p.memory.saved_activation_bytes
    d = p.as_dict()
    assert d["recompute"] == list(p.recompute) and d["planned_total_bytes"] == p.total_bytes


def test_a_batch_that_cannot_fit_is_refused_with_the_estimate() -> None:
    p = plan_memory(512, 512, 64, device_bytes=80 * 10**9)
    assert not p.fits
    with pytest.raises(ArchtoolsError, match=r"batch 64 at 512x512 .* needs about [\d.]+ GiB"):
        p.check_fits()
    best = largest_batch(p.memory, 80 * 10**9)
    assert plan_memory(512, 512, best, device_bytes=80 * 10**9).fits
    assert not plan_memory(512, 512, best + 1, device_bytes=80 * 10**9).fits


def test_fused_is_refused_not_guessed() -> None:
    with pytest.raises(ArchtoolsError, match="naive implementation only"):
        plan_memory(64, 64, 2, impl="fused")


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "archtools", "memory", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def test_cli_json_supernet() -> None:
    proc = _cli("--supernet", "--resolution", "512x512", "--batch-size", "16", "-f", "json")
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    ref = memory_dict(training_memory(512, 512, 16))
    for key in ("saved_activation_bytes", "param_bytes", "optimizer_bytes", "total_bytes"):
        assert d[key] == ref[key]
    assert d["layers"] == ref["layers"] and len(d["layers"]) == 20
    assert d["total_bytes"] == sum(
        d[k]
        for k in (
            "param_bytes",
            "grad_bytes",
            "optimizer_bytes",
            "buffer_bytes",
            "saved_activation_bytes",
        )
    )


def test_cli_spec_and_refusal(tmp_path: Path) -> None:
    from archtools.spec import ArchSpec, save_spec

    spec = ArchSpec.from_arch(ARCHS[0], name="t", height=256, width=256, keypoints=K)
    path = tmp_path / "s.json"
    save_spec(spec, path)
    proc = _cli(str(path), "-f", "json", "--batch-size", "4", "--amp", "bf16")
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["network"] == "discrete" and (d["height"], d["width"]) == (256, 256)
    assert d["layers"]["layer0"] > 0
    proc = _cli("--supernet", "--batch-size", "64", "--device-memory", "80")
    assert proc.returncode == 2 and "needs about" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert _cli("--supernet", str(path)).returncode == 2


def test_names_roundtrip_of_the_test_archs() -> None:
    """The archs above are valid (every layer non-empty), and the shapes propagate."""
    assert all(all(names_from_mask(m) for m in a.masks) for a in ARCHS)
    assert propagate(64, 96).head_hw == (16, 24)
    assert GIB == 2**30
