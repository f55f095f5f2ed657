"""The native kernels against aten, on real compiled code; the builder; the wrappers' checks.

Every test here is marked ``native``: ``.ci/run`` reruns them with each build
(``ARCHTOOLS_NATIVE_ISA=avx2``: without AVX-512; ``avx512``: compiled, and run where the CPU
has AVX-512F; ``ARCHTOOLS_NATIVE=0``: the refusal tests only, which need no library).
"""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from archtools.errors import ArchtoolsError
from archtools.nn.fused import kernels
from archtools.nn.fused.kernels import build
from archtools.nn.fused.ops import depthwise_conv

pytestmark = pytest.mark.native
needs_lib = pytest.mark.skipif(
    not kernels.available(), reason=f"native kernels not loaded: {kernels.load_error()}"
)

CASES = [  # (channels, size, kernel, stride): tails of the 32-channel block, strides 1 and 2
    (16, 9, 5, 1), (40, 8, 7, 2), (64, 4, 7, 1), (33, 11, 5, 2), (7, 5, 7, 1), (96, 16, 3, 1),
    # rows wide enough for the register-blocked strips (stride 1, K 3/5/7), with their edges,
    # a strip tail and a channel tail
    (40, 20, 7, 1), (48, 24, 5, 1), (20, 13, 3, 1), (8, 30, 7, 1),
]  # fmt: skip


def _aten(g: torch.Tensor, x: torch.Tensor, k: int, s: int) -> torch.Tensor:
    c, p = x.shape[1], k // 2
    mask = [False, True, False]
    w = x.new_empty(c, 1, k, k)
    return torch.ops.aten.convolution_backward(
        g, x, w, None, [s, s], [p, p], [1, 1], False, [0, 0], c, mask
    )[1]


@needs_lib
@pytest.mark.parametrize(("c", "h", "k", "s"), CASES)
def test_weight_grad_matches_aten(c: int, h: int, k: int, s: int) -> None:
    gen = torch.Generator().manual_seed(c * 100 + h)
    x = torch.randn(3, c, h, h + 1, generator=gen).contiguous(memory_format=torch.channels_last)
    ho, wo = (h - 1) // s + 1, h // s + 1
    g = torch.randn(3, c, ho, wo, generator=gen)
    ref = _aten(g, x, k, s)
    got = kernels.dw_weight_grad(g, x, k, s, k // 2)
    assert got.shape == ref.shape
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-4)


@needs_lib
def test_threads_split_rows_alike() -> None:
    x = torch.randn(4, 40, 12, 12)
    g = torch.randn(4, 40, 12, 12)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = kernels.dw_weight_grad(g, x, 5, 1, 2)
        torch.set_num_threads(2)
        two = kernels.dw_weight_grad(g, x, 5, 1, 2)
    finally:
        torch.set_num_threads(before)
    torch.testing.assert_close(one, two, rtol=1e-5, atol=1e-5)


@needs_lib
def test_depthwise_conv_uses_it_and_matches_autograd() -> None:
    x = torch.randn(2, 24, 10, 10, requires_grad=True)
    w = torch.randn(24, 1, 7, 7, requires_grad=True)
    gx, gw = torch.autograd.grad(depthwise_conv(x, w, 2).square().sum(), [x, w])
    ref = torch.nn.functional.conv2d(x, w, None, 2, 3, 1, 24)
    rx, rw = torch.autograd.grad(ref.square().sum(), [x, w])
    torch.testing.assert_close(gw, rw, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(gx, rx, rtol=1e-4, atol=1e-4)


def test_switched_off_by_environment() -> None:
    code = "from archtools.nn.fused import kernels; print(kernels.available())"
    env = {"ARCHTOOLS_NATIVE": "0", "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


@needs_lib
@pytest.mark.parametrize("size", [9, 20])  # 20: the register-blocked strips run too
def test_channel_range_in_place(size: int) -> None:
    """A channel range of a wider channels-last tensor, and a narrower kernel inside it."""
    x = torch.randn(2, 40, size, size).contiguous(memory_format=torch.channels_last)
    g = torch.randn(2, 40, size, size).contiguous(memory_format=torch.channels_last)
    full = kernels.dw_weight_grad(g, x, 5, 1, 2)
    part = kernels.dw_weight_grad(g, x, 5, 1, 2, (8, 29))
    torch.testing.assert_close(part, full[8:29], rtol=1e-4, atol=1e-4)
    centre = kernels.dw_weight_grad(g, x, 3, 1, 1, (0, 8))  # the 3x3 taps of a padded 5x5
    torch.testing.assert_close(centre, full[:8, :, 1:4, 1:4], rtol=1e-4, atol=1e-4)


@needs_lib
@pytest.mark.parametrize(("rows", "cols"), [(37, 13), (4096, 96)])  # serial; split in threads
def test_batch_norm_silu_kernels_match_autograd(rows: int, cols: int) -> None:
    gen = torch.Generator().manual_seed(rows)
    z = torch.randn(rows, cols, generator=gen) * 2 + 0.5
    gamma, beta = torch.rand(cols, generator=gen) + 0.5, torch.randn(cols, generator=gen)
    ga = torch.randn(rows, cols, generator=gen)
    mean, var = kernels.bn_stats(z)
    torch.testing.assert_close(mean, z.mean(0), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(var, z.var(0, unbiased=False), rtol=1e-5, atol=1e-6)
    invstd = torch.rsqrt(var + 1e-5)
    zz, gg, bb = (t.double().requires_grad_() for t in (z, gamma, beta))
    ref = torch.nn.functional.silu(torch.nn.functional.batch_norm(zz, None, None, gg, bb, True))
    scale = gamma * invstd
    act = kernels.silu_affine(z, scale, beta - mean * scale)
    torch.testing.assert_close(act.double(), ref.detach(), rtol=1e-5, atol=1e-5)
    got = kernels.bn_silu_backward(ga, z, gamma, beta, mean, invstd)
    want = torch.autograd.grad(ref, [zz, gg, bb], ga.double(), retain_graph=True)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g.double(), w, rtol=1e-4, atol=1e-4)
    # two gradients of the activation (it feeds two convs), summed inside the kernel; the
    # result is written into the second one's memory
    ga2 = torch.randn(rows, cols, generator=gen)
    second = ga2.clone()
    got2 = kernels.bn_silu_backward(ga, z, gamma, beta, mean, invstd, ga2=second)
    assert got2[0].data_ptr() == second.data_ptr()
    want2 = torch.autograd.grad(ref, [zz, gg, bb], (ga + ga2).double())
    for g, w in zip(got2, want2, strict=True):
        torch.testing.assert_close(g.double(), w, rtol=1e-4, atol=1e-4)


@needs_lib
@pytest.mark.parametrize(("n", "hw"), [(3, 7), (4, 1024)])  # serial; split in threads
@pytest.mark.parametrize("q", [8, 12, 20, 6])  # 8-20: register-blocked forward rows; 6: loop
def test_fused_projection_kernels_match_autograd(n: int, hw: int, q: int) -> None:
    """SE-scaled narrow projection, its backward and the fused BN + SiLU backward."""
    gen = torch.Generator().manual_seed(hw)
    widths = [16, 48, 5, 40]  # a candidate narrower than the 16-wide dot blocks
    c, rows = sum(widths), n * hw
    ends = torch.tensor(widths).cumsum(0)
    segs = list(zip([0, *ends[:-1].tolist()], ends.tolist(), strict=True))
    z = torch.randn(rows, c, generator=gen) * 2 + 1.0
    gamma, beta = torch.rand(c, generator=gen) + 0.5, torch.randn(c, generator=gen)
    mult, weight = torch.rand(n, c, generator=gen), torch.randn(q, c, generator=gen)
    gz2, gpool = torch.randn(rows, len(widths) * q, generator=gen), torch.randn(n, c, generator=gen)
    mean, var = kernels.bn_stats(z)
    invstd = torch.rsqrt(var + 1e-5)
    scale = gamma * invstd
    shift = beta - mean * scale
    # the reference in float64 autograd: a = silu(BN(z)), z2 per segment, pooled mean
    zz, gg, bb = (t.double().requires_grad_() for t in (z, gamma, beta))
    a = torch.nn.functional.silu(torch.nn.functional.batch_norm(zz, None, None, gg, bb, True))
    excited = a * mult.double().repeat_interleave(hw, 0)
    z2 = torch.cat([excited[:, lo:hi] @ weight.double()[:, lo:hi].t() for lo, hi in segs], 1)
    pooled = a.view(n, hw, c).mean(1)
    torch.testing.assert_close(
        kernels.silu_pool(z, scale, shift, n).double(), pooled.detach(), rtol=1e-5, atol=1e-5
    )
    got = kernels.proj_forward(z, scale, shift, mult, weight, ends)
    torch.testing.assert_close(got.double(), z2.detach(), rtol=1e-4, atol=1e-4)
    twice = kernels.proj_forward(z, scale, shift, mult, weight, ends, out=got.clone())
    torch.testing.assert_close(twice, 2 * got, rtol=1e-6, atol=1e-6)
    prods = kernels.proj_backward(z, scale, shift, gz2, ends, n)  # (n, q, c)
    for i, (lo, hi) in enumerate(segs):
        g = gz2.double()[:, i * q : (i + 1) * q].view(n, hw, q)
        want = torch.einsum("nro,nrc->noc", g, a.detach()[:, lo:hi].reshape(n, hw, hi - lo))
        torch.testing.assert_close(prods[:, :, lo:hi].double(), want, rtol=1e-4, atol=1e-3)
    loss = (z2 * gz2.double()).sum() + (pooled * gpool.double()).sum()
    want_z, want_g, want_b = torch.autograd.grad(loss, [zz, gg, bb])
    proj = (gz2, weight, ends, mult, gpool / hw)
    gz, g_gamma, g_beta = kernels.bn_silu_backward(None, z, gamma, beta, mean, invstd, proj)
    torch.testing.assert_close(gz.double(), want_z, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(g_gamma.double(), want_g, rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(g_beta.double(), want_b, rtol=1e-4, atol=1e-3)


DW_ACT_CASES = [  # (n, channels, h, w, [(kernel, stride)]): channel tails, odd sizes, pairs
    (2, 20, 5, 6, [(3, 2)]), (3, 37, 9, 7, [(5, 1), (7, 2)]), (2, 64, 8, 8, [(7, 1), (3, 1)]),
    (1, 16, 1, 3, [(7, 1)]), (2, 33, 7, 7, [(1, 1), (5, 2)]), (2, 48, 13, 10, [(5, 1), (7, 1)]),
    (2, 640, 29, 29, [(3, 1), (7, 2)]),  # a 4 MiB+ output (streaming stores), and a small one
    (1, 1600, 40, 40, [(7, 1)]),  # two channel groups per sample
    (2, 632, 29, 29, [(3, 1)]),  # 4 MiB+, but C % 16 != 0: pixels not aligned, plain stores
]  # fmt: skip


@needs_lib
@pytest.mark.parametrize(("n", "c", "h", "w", "convs"), DW_ACT_CASES)
@pytest.mark.parametrize("act", [True, False])
def test_dw_act_matches_conv_of_the_activation(
    n: int, c: int, h: int, w: int, convs: list[tuple[int, int]], act: bool
) -> None:
    """Depthwise convs of silu(z * scale + shift) (or of z) and their batch statistics."""
    gen = torch.Generator().manual_seed(n * 1000 + c + h)
    z = torch.randn(n * h * w, c, generator=gen)
    sc, sh = torch.rand(c, generator=gen) + 0.5, torch.randn(c, generator=gen)
    weights = [(torch.randn(c, 1, k, k, generator=gen), s) for k, s in convs]
    a = torch.nn.functional.silu(z * sc + sh) if act else z
    a4 = a.view(n, h, w, c).permute(0, 3, 1, 2)
    got = kernels.dw_act(z, (n, h, w), sc if act else None, sh if act else None, weights)
    assert len(got) == len(weights)
    for (out, mean, var), (wt, s) in zip(got, weights, strict=True):
        ref = torch.nn.functional.conv2d(a4, wt, None, s, wt.shape[-1] // 2, 1, c)
        ref_rows = ref.permute(0, 2, 3, 1).reshape(-1, c)
        assert out.shape == ref_rows.shape
        torch.testing.assert_close(out, ref_rows, rtol=1e-4, atol=1e-4)
        assert mean is not None and var is not None
        torch.testing.assert_close(mean, ref_rows.mean(0), rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(var, ref_rows.var(0, unbiased=False), rtol=1e-4, atol=1e-5)
    [(out, mean, var)] = kernels.dw_act(z, (n, h, w), sc, sh, weights[:1], stats=False)
    assert mean is None and var is None and out.shape[1] == c


@needs_lib
def test_dw_act_threads_alike() -> None:
    """The work items (sample, channel group) are each written by one thread: same bits."""
    z = torch.randn(4 * 20 * 20, 96)
    sc, sh, wt = torch.rand(96), torch.randn(96), torch.randn(96, 1, 7, 7)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        [(o1, m1, v1)] = kernels.dw_act(z, (4, 20, 20), sc, sh, [(wt, 1)])
        torch.set_num_threads(2)
        [(o2, m2, v2)] = kernels.dw_act(z, (4, 20, 20), sc, sh, [(wt, 1)])
    finally:
        torch.set_num_threads(before)
    assert torch.equal(o1, o2) and m1 is not None and m2 is not None and v1 is not None
    assert torch.equal(m1, m2) and v2 is not None and torch.equal(v1, v2)


@pytest.mark.parametrize("k", [4, 17])
def test_dw_act_refuses_even_or_too_wide_kernels(k: int) -> None:
    z, sc, sh = torch.randn(16, 8), torch.rand(8), torch.randn(8)
    with pytest.raises(ValueError, match="odd and at most 15"):
        kernels.dw_act(z, (1, 4, 4), sc, sh, [(torch.randn(8, 1, k, k), 1)])


def test_dw_act_refuses_other_strides() -> None:
    z, sc, sh = torch.randn(36, 8), torch.rand(8), torch.randn(8)
    with pytest.raises(ValueError, match="strides must be 1 or 2"):
        kernels.dw_act(z, (1, 6, 6), sc, sh, [(torch.randn(8, 1, 3, 3), 3)])


def test_return_codes_match_the_header() -> None:
    """Every non-zero ``ak_status`` of the C header has its meaning in Python, and back."""
    header = (build.source_dir() / "archtools_kernels.h").read_text()
    codes = {int(v) for v in __import__("re").findall(r"AK_[A-Z_]+ = (\d+)", header)}
    assert codes - {0} == set(kernels.STATUS)


@pytest.mark.skipif(kernels.disabled(), reason="ARCHTOOLS_NATIVE=0: nothing is compiled")
def test_the_selected_build_compiles() -> None:
    """The build ``ARCHTOOLS_NATIVE_ISA`` selects compiles (CI: auto, avx2, avx512); it runs
    where this CPU has its instruction set, and :func:`kernels.available` says why not."""
    b = build.compile_library()
    assert b.path.exists() and b.isa == build.isa_setting()
    if b.isa == "avx2":
        assert "-mno-avx512f" in b.command and b.resolved != "avx512"
    if b.isa == "avx512":
        assert b.resolved == "avx512"
    why = build.runnable(b)
    assert kernels.available() == (why == "")
    if why:
        assert "AVX-512" in kernels.load_error()


def _bad(t: torch.Tensor, what: str) -> torch.Tensor:
    if what == "transposed":
        return t.t().contiguous().t()  # the same values, column-major
    if what == "float64":
        return t.double()
    if what == "meta":
        return t.to("meta")
    return t[:, :-1]  # wrong shape (and a strided view)


@pytest.mark.parametrize("what", ["transposed", "float64", "meta"])
def test_bn_stats_refuses_what_it_cannot_read(what: str) -> None:
    """Without the check a transposed matrix gave a wrong mean, float64 gave inf."""
    z = torch.randn(40, 6)
    with pytest.raises(ArchtoolsError, match=r"bn_stats: rows (is not contiguous|is torch"
                                             r"\.float64|is on device meta)"):  # fmt: skip
        kernels.bn_stats(_bad(z, what))


@pytest.mark.parametrize("what", ["transposed", "float64", "meta", "shape"])
def test_wrappers_name_the_bad_argument(what: str) -> None:
    gen = torch.Generator().manual_seed(0)
    r, c, n, q = 32, 12, 2, 4
    z = torch.randn(r, c, generator=gen)
    sc, sh = torch.rand(c, generator=gen), torch.randn(c, generator=gen)
    ends = torch.tensor([5, 12])
    mult, wt = torch.rand(n, c, generator=gen), torch.randn(q, c, generator=gen)
    gz2 = torch.randn(r, 2 * q, generator=gen)
    mean, inv = z.mean(0), torch.ones(c)
    dw_w = torch.randn(c, 1, 3, 3, generator=gen)
    calls = {
        "silu_affine": lambda b: kernels.silu_affine(b(z), sc, sh),
        "silu_pool": lambda b: kernels.silu_pool(b(z), sc, sh, n),
        "proj_forward": lambda b: kernels.proj_forward(b(z), sc, sh, mult, wt, ends),
        "proj_backward": lambda b: kernels.proj_backward(z, sc, sh, b(gz2), ends, n),
        "bn_silu_backward": lambda b: kernels.bn_silu_backward(
            b(gz2[:, :c]), z, sc, sh, mean, inv
        ),
        "dw_act": lambda b: kernels.dw_act(b(z), (2, 4, 4), sc, sh, [(dw_w, 1)]),
    }
    names = {"proj_backward": "gz2", "bn_silu_backward": "ga"}
    for fn, call in calls.items():
        arg = names.get(fn, "rows")
        with pytest.raises(ArchtoolsError, match=f"{fn}: {arg} "):
            call(lambda t: _bad(t, what))


def test_dw_weight_grad_checks_shapes_and_device() -> None:
    x, g = torch.randn(2, 8, 6, 6), torch.randn(2, 8, 6, 6)
    with pytest.raises(ArchtoolsError, match="dw_weight_grad: g has shape"):
        kernels.dw_weight_grad(g[:, :, :5], x, 5, 1, 2)
    with pytest.raises(ArchtoolsError, match=r"dw_weight_grad: x is torch\.float64"):
        kernels.dw_weight_grad(g.double(), x.double(), 5, 1, 2)
    with pytest.raises(ArchtoolsError, match="dw_weight_grad: x is on device meta"):
        kernels.dw_weight_grad(g.to("meta"), x.to("meta"), 5, 1, 2)
    with pytest.raises(ArchtoolsError, match="channels must be"):
        kernels.dw_weight_grad(g, x, 5, 1, 2, (4, 9))


@needs_lib
def test_dw_weight_grad_takes_any_layout() -> None:
    """Layouts it copies itself give the channels-last result."""
    x = torch.randn(2, 8, 7, 7).contiguous(memory_format=torch.channels_last)
    g = torch.randn(2, 8, 7, 7).contiguous(memory_format=torch.channels_last)
    ref = kernels.dw_weight_grad(g, x, 5, 1, 2)
    torch.testing.assert_close(kernels.dw_weight_grad(g.contiguous(), x.contiguous(), 5, 1, 2),
                               ref)  # fmt: skip
