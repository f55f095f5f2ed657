"""Native CPU kernels of the fast supernet, compiled on first use (plain C, ``ctypes``).

The slowest single piece of a fast supernet step on CPU is the weight gradient of the
depthwise convolutions with kernels wider than 3: oneDNN serves ``K <= 3`` with a blocked
depthwise kernel but falls back to a generic path for 5x5 and 7x7 (at a 4x4 input, a 7x7
weight gradient takes ~120 ms where the 3x3 one takes 0.4 ms). This module holds a small C
kernel for that gradient on channels-last tensors and compiles it with the system C compiler
into a cache directory the first time it is needed (about a second; no torch headers, no
ninja). Where no compiler is found, or ``ARCHTOOLS_NATIVE=0`` is set, :func:`available`
returns False and :mod:`archtools.nn.fast_ops` keeps its pure-torch path (column strips).

The kernel: for every output row ``(n, oh)`` and every tap ``(i, j)``, it accumulates
``g[n, oh, ow, c] * x[n, oh*s + i - p, ow*s + j - p, c]`` over ``ow`` in registers, in
blocks of 32, 16 and 8 channels (the channel loop is contiguous in channels-last memory and
vectorises).
Rows are split between ``torch.get_num_threads()`` Python threads (``ctypes`` releases the
GIL), each into its own accumulator; the accumulators are summed at the end. The sum runs in
float32 in another order than oneDNN's, so results agree with it to float rounding.

The cache directory is ``$ARCHTOOLS_CACHE_DIR/kernels`` (default ``~/.cache/archtools``);
the library's file name holds a hash of the source, the compiler command and the CPU's
feature flags (it is compiled with ``-march=native``).

Example:
    >>> import torch
    >>> x = torch.randn(2, 16, 9, 9).contiguous(memory_format=torch.channels_last)
    >>> g = torch.randn(2, 16, 9, 9).contiguous(memory_format=torch.channels_last)
    >>> ref = torch.ops.aten.convolution_backward(
    ...     g, x, x.new_empty(16, 1, 5, 5), None, [1, 1], [2, 2], [1, 1], False, [0, 0], 16,
    ...     [False, True, False])[1]
    >>> ok = not available() or torch.allclose(dw_weight_grad(g, x, 5, 1, 2), ref, atol=1e-4)
    >>> ok
    True
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch
from torch import Tensor

_SOURCE = r"""
#include <stddef.h>

/* acc[c] += sum over ow of g[ow, c] * x[ow*S + j - P, c] for a block of CB channels,
   the partial sums kept in registers (CB is a constant: the loop vectorises). */
#define BLOCK(CB)                                                                  \
    for (; c0 + CB <= C; c0 += CB) {                                               \
        float t[CB];                                                               \
        for (int c = 0; c < CB; ++c) t[c] = 0.0f;                                  \
        for (long ow = ow0; ow < ow1; ++ow) {                                      \
            const float *gp = grow + (size_t)ow * L + c0;                          \
            const float *xp = xrow + (size_t)(ow * S + j - P) * L + c0;            \
            for (int c = 0; c < CB; ++c) t[c] += gp[c] * xp[c];                    \
        }                                                                          \
        for (int c = 0; c < CB; ++c) a[c0 + c] += t[c];                            \
    }

/* Depthwise-conv weight gradient, channels-last, rows [r0, r1) of the N*Ho output rows, for
   C channels of pixels L floats apart (L >= C: a channel range of a wider tensor).
   x: (N, H, W, L); g: (N, Ho, Wo, L); acc: (K*K, C), accumulated into. */
void dw_wgrad_rows(const float *restrict x, const float *restrict g, float *restrict acc,
                   long N, long H, long W, long C, long L, long Ho, long Wo,
                   long K, long S, long P, long r0, long r1)
{
    (void)N;
    for (long r = r0; r < r1; ++r) {
        long n = r / Ho, oh = r % Ho;
        const float *grow = g + (size_t)(n * Ho + oh) * Wo * L;
        for (long i = 0; i < K; ++i) {
            long ih = oh * S + i - P;
            if (ih < 0 || ih >= H) continue;
            const float *xrow = x + (size_t)(n * H + ih) * W * L;
            for (long j = 0; j < K; ++j) {
                long lo = P - j, hi = W - 1 + P - j;   /* need lo <= ow*S <= hi */
                long ow0 = lo <= 0 ? 0 : (lo + S - 1) / S;
                long ow1 = hi < 0 ? 0 : hi / S + 1;
                if (ow1 > Wo) ow1 = Wo;
                if (ow0 >= ow1) continue;
                float *a = acc + (size_t)(i * K + j) * C;
                long c0 = 0;
                BLOCK(32)
                BLOCK(16)
                BLOCK(8)
                for (; c0 < C; ++c0) {
                    float t = 0.0f;
                    for (long ow = ow0; ow < ow1; ++ow)
                        t += grow[(size_t)ow * L + c0] * xrow[(size_t)(ow * S + j - P) * L + c0];
                    a[c0] += t;
                }
            }
        }
    }
}
"""

_FLAGS = ["-O3", "-march=native", "-fPIC", "-shared", "-std=c99", "-fno-math-errno"]
_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_tried = False
_error = ""
_pool: ThreadPoolExecutor | None = None
_seconds = [0.0]


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    return sys.platform


def _cache_dir() -> Path:
    base = os.environ.get("ARCHTOOLS_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "archtools"
    )
    return Path(base) / "kernels"


def _compile() -> ctypes.CDLL:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise RuntimeError("no C compiler found (set CC)")
    key = hashlib.sha256("\n".join([_SOURCE, cc, *_FLAGS, _cpu_flags()]).encode()).hexdigest()
    out = _cache_dir() / f"archtools_dw_{key[:16]}.so"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
            src, lib = Path(tmp) / "k.c", Path(tmp) / "k.so"
            src.write_text(_SOURCE)
            proc = subprocess.run(
                [cc, *_FLAGS, str(src), "-o", str(lib)], capture_output=True, text=True
            )
            if proc.returncode != 0:
                raise RuntimeError(f"{cc} failed: {proc.stderr.strip()[:500]}")
            os.replace(lib, out)  # atomic: a concurrent build leaves one complete file
    lib_ = ctypes.CDLL(str(out))
    fn = lib_.dw_wgrad_rows
    fn.restype = None
    fn.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_long] * 12
    return lib_


def available() -> bool:
    """Whether the native kernel can be used (compiled now if needed; False on any failure).

    ``ARCHTOOLS_NATIVE=0`` turns it off. :func:`load_error` says why it is not available.
    """
    global _lib, _tried, _error
    if os.environ.get("ARCHTOOLS_NATIVE", "1") == "0":
        return False
    with _lock:
        if not _tried:
            _tried = True
            try:
                _lib = _compile()
            except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
                _error = str(exc)
                _lib = None
    return _lib is not None


def load_error() -> str:
    """Why the native kernel is not available ('' when it is, or was never tried)."""
    return _error


def native_seconds() -> float:
    """Wall seconds spent in :func:`dw_weight_grad` so far in this process (for profiles)."""
    return _seconds[0]


def _threads() -> ThreadPoolExecutor:
    global _pool
    n = max(1, torch.get_num_threads())
    if _pool is None or _pool._max_workers != n:
        _pool = ThreadPoolExecutor(max_workers=n, thread_name_prefix="archtools-dw")
    return _pool


SERIAL_MACS = 2_000_000
"""Below this many multiply-adds a gradient runs in the calling thread (no hand-off)."""


def dw_weight_grad(
    g: Tensor, x: Tensor, k: int, s: int, p: int, channels: tuple[int, int] | None = None
) -> Tensor:
    """Weight gradient (C, 1, k, k) of a depthwise conv (stride ``s``, pad ``p``, no dilation).

    Args:
        g: gradient of the output, (N, C, Ho, Wo), float32 on CPU.
        x: the conv's input, (N, C, H, W), float32 on CPU.
        k: kernel size.
        s: stride.
        p: padding.
        channels: ``(lo, hi)``: the gradient of channels ``lo:hi`` only (read in place from
            channels-last ``g`` and ``x``), shape (hi - lo, 1, k, k).

    Returns:
        (C, 1, k, k) float32 (or the channel range's).

    Raises:
        RuntimeError: when the native kernel is not :func:`available`.
    """
    if not available() or _lib is None:
        raise RuntimeError(f"native kernels not available: {_error or 'disabled'}")
    t0 = time.perf_counter()
    n, width, h, w = x.shape
    ho, wo = g.shape[-2:]
    lo, hi = channels if channels is not None else (0, width)
    c = hi - lo
    xc = x.permute(0, 2, 3, 1).contiguous()  # a view's storage when x is channels-last
    gc = g.permute(0, 2, 3, 1).contiguous()
    rows = n * ho
    work = rows * wo * c * k * k
    parts = 1 if work < SERIAL_MACS else min(max(1, torch.get_num_threads()), rows)
    accs = [torch.zeros(k * k, c, dtype=torch.float32) for _ in range(parts)]
    fn = _lib.dw_wgrad_rows
    bounds = [rows * t // parts for t in range(parts + 1)]
    xp, gp = xc.data_ptr() + 4 * lo, gc.data_ptr() + 4 * lo

    def run(t: int) -> None:
        fn(xp, gp, accs[t].data_ptr(), n, h, w, c, width, ho, wo, k, s, p,
           bounds[t], bounds[t + 1])  # fmt: skip

    if parts == 1:
        run(0)
    else:
        list(_threads().map(run, range(parts)))
    acc = accs[0]
    for a in accs[1:]:
        acc += a
    out = acc.t().reshape(c, 1, k, k).contiguous()
    _seconds[0] += time.perf_counter() - t0
    return out
