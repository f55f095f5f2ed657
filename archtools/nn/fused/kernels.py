"""Native CPU kernels of the fast supernet, compiled on first use (plain C, ``ctypes``).

The slowest single piece of a fast supernet step on CPU is the weight gradient of the
depthwise convolutions with kernels wider than 3: oneDNN serves ``K <= 3`` with a blocked
depthwise kernel but falls back to a generic path for 5x5 and 7x7 (at a 4x4 input, a 7x7
weight gradient takes ~120 ms where the 3x3 one takes 0.4 ms). This module holds a small C
kernel for that gradient on channels-last tensors and compiles it with the system C compiler
into a cache directory the first time it is needed (about a second; no torch headers, no
ninja). Where no compiler is found, or ``ARCHTOOLS_NATIVE=0`` is set, :func:`available`
returns False and :mod:`archtools.nn.fused.ops` keeps its pure-torch path (column strips).

The kernel: for every output row ``(n, oh)`` and every tap ``(i, j)``, it accumulates
``g[n, oh, ow, c] * x[n, oh*s + i - p, ow*s + j - p, c]`` over ``ow`` in registers, in
blocks of 32, 16 and 8 channels (the channel loop is contiguous in channels-last memory and
vectorises). At stride 1 with K = 3, 5 or 7 the interior pixels of a row go through a
register-blocked loop instead: a strip of 8 gradient vectors and the 8 + K - 1 input vectors
they meet are loaded once and the K taps of a kernel row are summed in registers (on
(8, 320, 64, 64): 7x7 19.3 -> 12.1 ms, 5x5 11.3 -> 7.5, 3x3 6.2 -> 4.3).
Rows are split among OpenMP threads: the library is built with ``-fopenmp`` and its
``libgomp.so.1`` resolves to the copy torch has loaded, so the kernels run on torch's own
thread pool (``torch.get_num_threads()``). Per-thread partial sums are added in thread order,
so results repeat exactly for a given thread count; they agree with oneDNN's to float
rounding.

The same library holds fused batch-norm + SiLU kernels for the lean training path
(:mod:`archtools.nn.fused.lean`): :func:`bn_stats` (float64 sums, one pass),
:func:`silu_affine` (normalise + SiLU, one pass) and :func:`bn_silu_backward` (two passes
instead of aten's five). Their exponential is a Cephes-style polynomial (~1e-7 relative).
:func:`dw_act` runs depthwise convs of a BN + SiLU activation without storing it: the
activation is made row by row in a ring buffer that stays in the cache, the outputs'
batch statistics are summed as they are written, and large outputs are written with
streaming stores; at stride 1 it also runs the input gradient of a depthwise conv (the
forward conv of the gradient with the flipped kernel).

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
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor

_SOURCE = r"""
#define _POSIX_C_SOURCE 200112L /* posix_memalign under -std=c99 */
#include <stddef.h>
#include <stdlib.h>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif

/* Per-thread scratch: each thread's region of a shared block starts at least one 64-byte
   cache line after the previous thread's ends (stride in floats / doubles). Without the gap
   the two threads' per-row writes to the neighbouring ends share a line, which then moves
   between the cores on every row (bn_stats on 32768 x 320 rows: 2.6 ms -> 1.6 ms). */
#define PADF(n) ((((size_t)(n) + 15) & ~(size_t)15) + 16)
#define PADD(n) ((((size_t)(n) + 7) & ~(size_t)7) + 8)
#define GAPF 16 /* floats: one cache line before a thread's own malloc'd scratch */
/* dw_act's outputs larger than this (a core's L2 cache here is 2 MiB) are written with
   streaming stores: they leave the caches before anything reads them again, and a plain
   store first reads each line in (a third of the traffic of a pass). The same in
   silu_affine made no difference in a training step, so it keeps plain stores. */
#define STREAM_MIN_BYTES (4UL << 20)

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

/* the sums of BLOCK for channels [c0, C) and pixels [ow0, ow1) of one (row, tap) */
static void wgrad_part(const float *restrict grow, const float *restrict xrow,
                       float *restrict a, long c0, long C, long L, long ow0, long ow1,
                       long S, long j, long P)
{
    if (ow0 >= ow1) return;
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

#define WG_STRIP 8 /* output pixels of the register-blocked weight gradient's strips */
#if defined(__AVX512F__)
/* stride 1, kernel KK: for one output row and tap row, the pixels [ia, ib) (where every tap
   is inside the input row), 16 channels at a time: a strip's WG_STRIP gradient vectors and
   WG_STRIP + KK - 1 input vectors are loaded once, and the KK taps' sums stay in registers
   (the generic loop reloads both per tap: 7x7 ran at 19 ms on (8, 320, 64, 64)).
   a: (KK, C) of this tap row. */
#define WGRAD_S1(KK)                                                                         \
    static void wgrad_s1_##KK(const float *restrict xrow, const float *restrict grow,       \
                              float *restrict a, long C, long L, long C16, long ia, long ib) \
    {                                                                                        \
        for (long c0 = 0; c0 < C16; c0 += 16) {                                              \
            __m512 acc[KK];                                                                  \
            for (int j = 0; j < KK; ++j) acc[j] = _mm512_setzero_ps();                       \
            for (long ow0 = ia; ow0 < ib; ow0 += WG_STRIP) {                                 \
                __m512 gv[WG_STRIP], xv[WG_STRIP + KK - 1];                                  \
                for (int b = 0; b < WG_STRIP; ++b)                                           \
                    gv[b] = _mm512_loadu_ps(grow + (size_t)(ow0 + b) * L + c0);              \
                for (int t = 0; t < WG_STRIP + KK - 1; ++t)                                  \
                    xv[t] = _mm512_loadu_ps(xrow + (size_t)(ow0 - KK / 2 + t) * L + c0);     \
                for (int j = 0; j < KK; ++j)                                                 \
                    for (int b = 0; b < WG_STRIP; ++b)                                       \
                        acc[j] = _mm512_fmadd_ps(gv[b], xv[b + j], acc[j]);                  \
            }                                                                                \
            for (int j = 0; j < KK; ++j) {                                                   \
                float *aj = a + (size_t)j * C + c0;                                          \
                _mm512_storeu_ps(aj, _mm512_add_ps(_mm512_loadu_ps(aj), acc[j]));            \
            }                                                                                \
        }                                                                                    \
    }
WGRAD_S1(3)
WGRAD_S1(5)
WGRAD_S1(7)
#endif

/* Depthwise-conv weight gradient, channels-last, rows [r0, r1) of the N*Ho output rows, for
   C channels of pixels L floats apart (L >= C: a channel range of a wider tensor).
   x: (N, H, W, L); g: (N, Ho, Wo, L); acc: (K*K, C), accumulated into. At stride 1 with
   K = 3, 5 or 7 (pad K / 2) the interior pixels of the first C - C % 16 channels go through
   wgrad_s1_K; the rest (edges, channel tail, other strides) through wgrad_part. */
void dw_wgrad_rows(const float *restrict x, const float *restrict g, float *restrict acc,
                   long N, long H, long W, long C, long L, long Ho, long Wo,
                   long K, long S, long P, long r0, long r1)
{
    (void)N;
    long C16 = 0, ia = 0, ib = 0; /* the register-blocked part: channels [0, C16) x [ia, ib) */
#if defined(__AVX512F__)
    if (S == 1 && P == K / 2 && Wo == W && (K == 3 || K == 5 || K == 7) && W - 2 * P >= WG_STRIP) {
        C16 = C / 16 * 16;
        ia = P;
        ib = P + (W - 2 * P) / WG_STRIP * WG_STRIP;
    }
#endif
    for (long r = r0; r < r1; ++r) {
        long n = r / Ho, oh = r % Ho;
        const float *grow = g + (size_t)(n * Ho + oh) * Wo * L;
        for (long i = 0; i < K; ++i) {
            long ih = oh * S + i - P;
            if (ih < 0 || ih >= H) continue;
            const float *xrow = x + (size_t)(n * H + ih) * W * L;
#if defined(__AVX512F__)
            if (C16 && K == 3) wgrad_s1_3(xrow, grow, acc + (size_t)i * K * C, C, L, C16, ia, ib);
            if (C16 && K == 5) wgrad_s1_5(xrow, grow, acc + (size_t)i * K * C, C, L, C16, ia, ib);
            if (C16 && K == 7) wgrad_s1_7(xrow, grow, acc + (size_t)i * K * C, C, L, C16, ia, ib);
#endif
            for (long j = 0; j < K; ++j) {
                long lo = P - j, hi = W - 1 + P - j;   /* need lo <= ow*S <= hi */
                long ow0 = lo <= 0 ? 0 : (lo + S - 1) / S;
                long ow1 = hi < 0 ? 0 : hi / S + 1;
                if (ow1 > Wo) ow1 = Wo;
                if (ow0 >= ow1) continue;
                float *a = acc + (size_t)(i * K + j) * C;
                if (C16) { /* [ia, ib) of channels [0, C16) is done */
                    wgrad_part(grow, xrow, a, 0, C16, L, ow0, ow1 < ia ? ow1 : ia, S, j, P);
                    wgrad_part(grow, xrow, a, 0, C16, L, ow0 > ib ? ow0 : ib, ow1, S, j, P);
                }
                wgrad_part(grow, xrow, a, C16, C, L, ow0, ow1, S, j, P);
            }
        }
    }
}

/* ---- batch norm + SiLU over rows (R, C), float32, row ranges [r0, r1) ---- */
static inline float exp_clamped(float x)  /* exp(x), x clamped to [-87, 88]; ~1e-7 rel. */
{
    x = x < -87.0f ? -87.0f : (x > 88.0f ? 88.0f : x);
    float t = x * 1.44269504088896341f;
    float fi = (t + 12582912.0f) - 12582912.0f;  /* nearest integer (|t| < 2^22) */
    float f = t - fi;
    float p = 1.535336188319500e-4f;             /* 2^f on [-0.5, 0.5] (Cephes exp2f) */
    p = p * f + 1.339887440266574e-3f;
    p = p * f + 9.618437357674640e-3f;
    p = p * f + 5.550332471162809e-2f;
    p = p * f + 2.402264791363012e-1f;
    p = p * f + 6.931472028550421e-1f;
    p = p * f + 1.0f;
    union { float f; int i; } u;
    u.i = ((int)fi + 127) << 23;
    return p * u.f;
}

/* column sums of (z - sh) and (z - sh)^2, sh = the tensor's first row (a shift that keeps
   E[x^2] - E[x]^2 accurate); float over blocks of 32 rows, then double */
/* a[c] = silu(z[c] * scale[c] + shift[c]) and, with sg, its sigmoid: one row of C. With
   AVX-512, 16 lanes at a time (exp as 2^f scaled by vscalefps, 1 / (1 + e) by a reciprocal
   estimate and one Newton step: ~1e-7 relative, like the scalar code of the tail). */
#if defined(__AVX512F__)
#include <immintrin.h>
static inline __m512 exp16(__m512 x)
{
    x = _mm512_max_ps(_mm512_min_ps(x, _mm512_set1_ps(88.0f)), _mm512_set1_ps(-87.0f));
    __m512 t = _mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f));
    __m512 fi = _mm512_roundscale_ps(t, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    __m512 f = _mm512_sub_ps(t, fi);
    __m512 p = _mm512_set1_ps(1.535336188319500e-4f);
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.339887440266574e-3f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(9.618437357674640e-3f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(5.550332471162809e-2f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(2.402264791363012e-1f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(6.931472028550421e-1f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0f));
    return _mm512_scalef_ps(p, fi);
}
static inline __m512 sigmoid16(__m512 u)
{
    __m512 d = _mm512_add_ps(_mm512_set1_ps(1.0f), exp16(_mm512_sub_ps(_mm512_setzero_ps(), u)));
    __m512 r = _mm512_rcp14_ps(d);
    return _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0f)));
}
#endif

static void silu_row(const float *restrict z, const float *restrict scale,
                     const float *restrict shift, float *restrict a, float *restrict sg,
                     long C)
{
    long c = 0;
#if defined(__AVX512F__)
    for (; c + 16 <= C; c += 16) {
        __m512 u = _mm512_fmadd_ps(_mm512_loadu_ps(z + c), _mm512_loadu_ps(scale + c),
                                   _mm512_loadu_ps(shift + c));
        __m512 s = sigmoid16(u);
        _mm512_storeu_ps(a + c, _mm512_mul_ps(u, s));
        if (sg) _mm512_storeu_ps(sg + c, s);
    }
#endif
    for (; c < C; ++c) {
        float u = z[c] * scale[c] + shift[c];
        float s = 1.0f / (1.0f + exp_clamped(-u));
        a[c] = u * s;
        if (sg) sg[c] = s;
    }
}

void bn_stats_rows(const float *restrict z, const float *restrict sh, double *restrict s,
                   double *restrict sq, float *restrict t1, float *restrict t2, long C,
                   long r0, long r1)
{
    for (long r = r0; r < r1; ++r) {
        const float *zr = z + (size_t)r * C;
        for (long c = 0; c < C; ++c) {
            float v = zr[c] - sh[c];
            t1[c] += v;
            t2[c] += v * v;
        }
        if ((r - r0) % 32 == 31 || r == r1 - 1) {
            for (long c = 0; c < C; ++c) {
                s[c] += t1[c]; sq[c] += t2[c]; t1[c] = 0.0f; t2[c] = 0.0f;
            }
        }
    }
}

void silu_affine_rows(const float *restrict z, float *restrict a, const float *restrict scale,
                      const float *restrict shift, long C, long r0, long r1)
{
    for (long r = r0; r < r1; ++r) {
        const float *zr = z + (size_t)r * C;
        float *ar = a + (size_t)r * C;
        silu_row(zr, scale, shift, ar, NULL, C);
    }
}

/* ---- narrow Ghost projections fused with Squeeze-Excite (SE) and BN + SiLU ----
   A chunk half: rows z (R, C) of R = N * HW pixels (sample n = r / HW), its BN + SiLU
   a = silu(z * scale + shift), the SE factor m (N, C) and the projection: the columns
   [ends[i-1], ends[i]) are candidate i, whose q outputs are columns [i q, i q + q) of
   z2 (R, nseg q); w (q, C): column c holds the weights of c's candidate. */
typedef struct {
    const float *gz2;   /* (R, nseg q) gradient of z2 */
    const float *w;     /* (q, C) */
    const long *ends;   /* nseg segment ends */
    const float *m;     /* (N, C) SE factor */
    const float *gpool; /* (N, C) gradient of the pooled mean, divided by HW */
    long nseg, q, hw;
} proj_t;

/* g[c] = m[n, c] * sum_o gz2[r, i q + o] * w[o, c] + gpool[n, c]: the gradient of a */
static void proj_grad_row(const proj_t *p, long r, long C, float *restrict g)
{
    long n = r / p->hw, lo = 0, q = p->q;
    const float *gr = p->gz2 + (size_t)r * p->nseg * q;
    const float *mn = p->m + (size_t)n * C, *gp = p->gpool + (size_t)n * C;
    for (long i = 0; i < p->nseg; ++i) {
        long hi = p->ends[i], c = lo;
#if defined(__AVX512F__)
        for (; c < hi; c += 16) {  /* the q products summed in a register, tail masked */
            __mmask16 k = hi - c >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << (hi - c)) - 1u);
            __m512 acc = _mm512_setzero_ps();
            for (long o = 0; o < q; ++o)
                acc = _mm512_fmadd_ps(_mm512_set1_ps(gr[i * q + o]),
                                      _mm512_maskz_loadu_ps(k, p->w + (size_t)o * C + c), acc);
            acc = _mm512_fmadd_ps(acc, _mm512_maskz_loadu_ps(k, mn + c),
                                  _mm512_maskz_loadu_ps(k, gp + c));
            _mm512_mask_storeu_ps(g + c, k, acc);
        }
#else
        for (; c < hi; ++c) g[c] = 0.0f;
        for (long o = 0; o < q; ++o) {
            float go = gr[i * q + o];
            const float *wo = p->w + (size_t)o * C;
            for (c = lo; c < hi; ++c) g[c] += go * wo[c];
        }
        for (c = lo; c < hi; ++c) g[c] = g[c] * mn[c] + gp[c];
#endif
        lo = hi;
    }
}

void bnsilu_reduce_rows(const float *ga, const float *ga2, const proj_t *proj,
                        const float *restrict z, const float *restrict scale,
                        const float *restrict shift, const float *restrict mean, float *gy_out,
                        double *restrict s1, double *restrict s2, long C, long r0, long r1)
{
    /* gy = silu'(u) * ga written out; its column sums (and with z - mean) accumulated in
       float over blocks of 64 rows, then in double. ga is read (plus ga2, summed row by row
       into a buffer first: gy_out may then be ga's or ga2's memory), or (proj) computed. */
    float *blk = (float *)calloc((size_t)C * 5 + 2 * GAPF, sizeof(float));
    if (!blk) return;
    float *t1 = blk + GAPF, *t2 = t1 + C, *buf = t2 + C, *act = buf + C, *sg = buf + 2 * C;
    for (long r = r0; r < r1; ++r) {
        const float *gr, *zr = z + (size_t)r * C;
        if (proj) { proj_grad_row(proj, r, C, buf); gr = buf; }
        else if (ga2) {
            const float *a = ga + (size_t)r * C, *b = ga2 + (size_t)r * C;
            for (long c = 0; c < C; ++c) buf[c] = a[c] + b[c];
            gr = buf;
        } else gr = ga + (size_t)r * C;
        float *out = gy_out + (size_t)r * C;
        silu_row(zr, scale, shift, act, sg, C);
        for (long c = 0; c < C; ++c) {  /* silu'(u) = s + u s (1 - s) = s + a (1 - s) */
            float gy = gr[c] * (sg[c] + act[c] * (1.0f - sg[c]));
            out[c] = gy;
            t1[c] += gy;
            t2[c] += gy * (zr[c] - mean[c]);
        }
        if ((r - r0) % 64 == 63 || r == r1 - 1) {
            for (long c = 0; c < C; ++c) {
                s1[c] += t1[c]; s2[c] += t2[c]; t1[c] = 0.0f; t2[c] = 0.0f;
            }
        }
    }
    free(blk);
}

/* per-sample column sums of a over rows [r0, r1) into pool (N, C) (double; float blocks
   of at most 64 rows of one sample) */
void silu_pool_rows(const float *restrict z, const float *restrict scale,
                    const float *restrict shift, double *restrict pool, float *restrict t,
                    float *restrict buf, long C, long hw, long r0, long r1)
{
    for (long r = r0; r < r1; ++r) {
        silu_row(z + (size_t)r * C, scale, shift, buf, NULL, C);
        for (long c = 0; c < C; ++c) t[c] += buf[c];
        if ((r - r0) % 64 == 63 || r == r1 - 1 || r % hw == hw - 1) {
            double *pn = pool + (size_t)(r / hw) * C;
            for (long c = 0; c < C; ++c) { pn[c] += t[c]; t[c] = 0.0f; }
        }
    }
}

/* z2[r, i q + o] (+)= sum over candidate i's columns c of a[r, c] m[n, c] w[o, c] */
#if defined(__AVX512F__)
/* one row's projections for q = QQ: each 16-channel vector of the row is loaded once and
   multiplied into the QQ outputs' sums, kept in registers (a dot product per output
   reloaded the row QQ times: 10.9 ms on 32768 x 320, q = 8, against 2.6 ms for one
   activation pass) */
#define PROJ_FWD_Q(QQ)                                                                       \
    static void proj_fwd_row_##QQ(const float *restrict buf, const proj_t *p, long C,       \
                                  float *restrict out, long add)                             \
    {                                                                                        \
        long lo = 0;                                                                         \
        for (long i = 0; i < p->nseg; ++i) {                                                 \
            long hi = p->ends[i];                                                            \
            __m512 t[QQ];                                                                    \
            for (int o = 0; o < QQ; ++o) t[o] = _mm512_setzero_ps();                         \
            for (long c = lo; c < hi; c += 16) {                                             \
                __mmask16 k = hi - c >= 16 ? (__mmask16)0xFFFF                               \
                                           : (__mmask16)((1u << (hi - c)) - 1u);             \
                __m512 b = _mm512_maskz_loadu_ps(k, buf + c);                                \
                for (int o = 0; o < QQ; ++o)                                                 \
                    t[o] = _mm512_fmadd_ps(b, _mm512_maskz_loadu_ps(k, p->w + (size_t)o * C + c), \
                                           t[o]);                                            \
            }                                                                                \
            for (int o = 0; o < QQ; ++o) {                                                   \
                float acc = _mm512_reduce_add_ps(t[o]);                                      \
                out[i * QQ + o] = add ? out[i * QQ + o] + acc : acc;                         \
            }                                                                                \
            lo = hi;                                                                         \
        }                                                                                    \
    }
PROJ_FWD_Q(8)
PROJ_FWD_Q(12)
PROJ_FWD_Q(16)
PROJ_FWD_Q(20)
#endif

void proj_fwd_rows(const float *restrict z, const float *restrict scale,
                   const float *restrict shift, const proj_t *p, float *restrict z2,
                   float *restrict buf, long C, long add, long r0, long r1)
{
    long q = p->q;
    for (long r = r0; r < r1; ++r) {
        const float *zr = z + (size_t)r * C, *mn = p->m + (size_t)(r / p->hw) * C;
        silu_row(zr, scale, shift, buf, NULL, C);
        for (long c = 0; c < C; ++c) buf[c] *= mn[c];
        float *out = z2 + (size_t)r * p->nseg * q;
#if defined(__AVX512F__)
        if (q == 8) { proj_fwd_row_8(buf, p, C, out, add); continue; }
        if (q == 12) { proj_fwd_row_12(buf, p, C, out, add); continue; }
        if (q == 16) { proj_fwd_row_16(buf, p, C, out, add); continue; }
        if (q == 20) { proj_fwd_row_20(buf, p, C, out, add); continue; }
#endif
        long lo = 0;
        for (long i = 0; i < p->nseg; ++i) {
            long hi = p->ends[i];
            for (long o = 0; o < q; ++o) {
                const float *wo = p->w + (size_t)o * C;
                float acc = 0.0f;
#if defined(__AVX512F__)
                __m512 t = _mm512_setzero_ps();
                for (long c = lo; c < hi; c += 16) {
                    __mmask16 k = hi - c >= 16 ? (__mmask16)0xFFFF
                                               : (__mmask16)((1u << (hi - c)) - 1u);
                    t = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(k, buf + c),
                                        _mm512_maskz_loadu_ps(k, wo + c), t);
                }
                acc = _mm512_reduce_add_ps(t);
#else
                float t[16] = {0.0f};
                long c = lo;
                for (; c + 16 <= hi; c += 16)
                    for (int k = 0; k < 16; ++k) t[k] += buf[c + k] * wo[c + k];
                for (; c < hi; ++c) acc += buf[c] * wo[c];
                for (int k = 0; k < 16; ++k) acc += t[k];
#endif
                out[i * q + o] = add ? out[i * q + o] + acc : acc;
            }
            lo = hi;
        }
    }
}

/* tt[n, o, c] += sum over rows r of sample n of gz2[r, i q + o] * a[r, c] (c in candidate i) */
void proj_back_rows(const float *restrict z, const float *restrict scale,
                    const float *restrict shift, const proj_t *p, float *restrict tt,
                    float *restrict buf, long C, long r0, long r1)
{
    long q = p->q;
    for (long r = r0; r < r1; ++r) {
        const float *zr = z + (size_t)r * C;
        silu_row(zr, scale, shift, buf, NULL, C);
        const float *gr = p->gz2 + (size_t)r * p->nseg * q;
        float *tn = tt + (size_t)(r / p->hw) * q * C;
        long lo = 0;
        for (long i = 0; i < p->nseg; ++i) {
            long hi = p->ends[i];
            for (long o = 0; o < q; ++o) {
                float go = gr[i * q + o];
                float *to = tn + (size_t)o * C;
                long c = lo;
#if defined(__AVX512F__)
                __m512 g16 = _mm512_set1_ps(go);
                for (; c + 16 <= hi; c += 16)
                    _mm512_storeu_ps(to + c, _mm512_fmadd_ps(g16, _mm512_loadu_ps(buf + c),
                                                             _mm512_loadu_ps(to + c)));
#endif
                for (; c < hi; ++c) to[c] += go * buf[c];
            }
            lo = hi;
        }
    }
}

/* in place: gz = ka * gy + kb * z + kc, gy read from (and gz written to) the same buffer */
void bnsilu_apply_rows(float *restrict gz, const float *restrict z,
                       const float *restrict ka, const float *restrict kb,
                       const float *restrict kc, long C, long r0, long r1)
{
    for (long r = r0; r < r1; ++r) {
        float *g = gz + (size_t)r * C;
        const float *zr = z + (size_t)r * C;
        for (long c = 0; c < C; ++c) g[c] = ka[c] * g[c] + kb[c] * zr[c] + kc[c];
    }
}

/* ---- drivers: rows split among the OpenMP threads (torch's own runtime when linked to
   it), per-thread partial sums added in thread order afterwards (deterministic for a
   given thread count); par == 0 runs in the calling thread ---- */
#ifdef _OPENMP
#include <omp.h>
#define NT_MAX() (par ? omp_get_max_threads() : 1)
/* inside a parallel region: this thread's index t among k; the team size recorded once */
#define THREAD_ID(t, k) int t = omp_get_thread_num(), k = omp_get_num_threads()
#define RECORD_TEAM(used, k) _Pragma("omp single") used = (k)
#else
#define NT_MAX() 1
#define THREAD_ID(t, k) int t = 0, k = 1
#define RECORD_TEAM(used, k) used = (k)
#endif

static void add_parts(float *dst, const float *parts, int nt, size_t n, size_t stride) {
    for (int t = 0; t < nt; ++t)
        for (size_t i = 0; i < n; ++i) dst[i] += parts[(size_t)t * stride + i];
}

int dw_wgrad(const float *x, const float *g, float *acc, long N, long H, long W, long C,
             long L, long Ho, long Wo, long K, long S, long P, long par)
{
    long rows = N * Ho;
    int nt = NT_MAX();
    size_t n = (size_t)K * K * C, st = PADF(n);
    float *parts = (float *)calloc((size_t)nt * st, sizeof(float));
    if (!parts) return 1;
    int used = 1;
#pragma omp parallel num_threads(nt) if (nt > 1)
    {
        THREAD_ID(t, k);
        RECORD_TEAM(used, k);
        dw_wgrad_rows(x, g, parts + (size_t)t * st, N, H, W, C, L, Ho, Wo, K, S, P,
                      rows * t / k, rows * (t + 1) / k);
    }
    add_parts(acc, parts, used, n, st);
    free(parts);
    return 0;
}

int bn_stats(const float *z, double *s, double *sq, long R, long C, long par)
{
    int nt = NT_MAX();
    size_t sd = PADD(2 * C), sf = PADF(2 * C);
    double *ps = (double *)calloc((size_t)nt * sd, sizeof(double));
    float *pt = (float *)calloc((size_t)nt * sf, sizeof(float));
    if (!ps || !pt) { free(ps); free(pt); return 1; }
    int used = 1;
#pragma omp parallel num_threads(nt) if (nt > 1)
    {
        THREAD_ID(t, k);
        RECORD_TEAM(used, k);
        double *pd = ps + (size_t)t * sd;
        float *pf = pt + (size_t)t * sf;
        bn_stats_rows(z, z, pd, pd + C, pf, pf + C, C, R * t / k, R * (t + 1) / k);
    }
    for (int t = 0; t < used; ++t)
        for (long c = 0; c < C; ++c) {
            s[c] += ps[(size_t)t * sd + c];
            sq[c] += ps[(size_t)t * sd + C + c];
        }
    free(ps); free(pt);
    return 0;
}

int silu_pool(const float *z, const float *scale, const float *shift, double *pool, long R,
              long C, long N, long hw, long par)
{
    int nt = NT_MAX();
    size_t n = (size_t)N * C, sd = PADD(n), sf = PADF(2 * C);
    double *pp = (double *)calloc((size_t)nt * sd, sizeof(double));
    float *pt = (float *)calloc((size_t)nt * sf, sizeof(float));
    if (!pp || !pt) { free(pp); free(pt); return 1; }
    int used = 1;
#pragma omp parallel num_threads(nt) if (nt > 1)
    {
        THREAD_ID(t, k);
        RECORD_TEAM(used, k);
        silu_pool_rows(z, scale, shift, pp + (size_t)t * sd, pt + (size_t)t * sf,
                       pt + (size_t)t * sf + C, C, hw, R * t / k, R * (t + 1) / k);
    }
    for (int t = 0; t < used; ++t)
        for (size_t i = 0; i < n; ++i) pool[i] += pp[(size_t)t * sd + i];
    free(pp); free(pt);
    return 0;
}

int proj_forward(const float *z, const float *scale, const float *shift, const float *m,
                 const float *w, const long *ends, float *z2, long R, long C, long nseg,
                 long q, long hw, long add, long par)
{
    proj_t p = {NULL, w, ends, m, NULL, nseg, q, hw};
    int nt = NT_MAX(), fail = 0;
#pragma omp parallel num_threads(nt) if (nt > 1)
    {
        THREAD_ID(t, k);
        float *blk = (float *)malloc(((size_t)C + 2 * GAPF) * sizeof(float));
        if (blk)
            proj_fwd_rows(z, scale, shift, &p, z2, blk + GAPF, C, add, R * t / k,
                          R * (t + 1) / k);
        else fail = 1;
        free(blk);
    }
    return fail;
}

int proj_backward(const float *z, const float *scale, const float *shift, const float *gz2,
                  const long *ends, float *tt, long R, long C, long N, long nseg, long q,
                  long hw, long par)
{
    proj_t p = {gz2, NULL, ends, NULL, NULL, nseg, q, hw};
    int nt = NT_MAX(), fail = 0;
    size_t n = (size_t)N * q * C, st = PADF(n);
    float *parts = (float *)calloc((size_t)nt * st, sizeof(float));
    if (!parts) return 1;
    int used = 1;
#pragma omp parallel num_threads(nt) if (nt > 1)
    {
        THREAD_ID(t, k);
        RECORD_TEAM(used, k);
        float *blk = (float *)malloc(((size_t)C + 2 * GAPF) * sizeof(float));
        if (blk) proj_back_rows(z, scale, shift, &p, parts + (size_t)t * st, blk + GAPF, C,
                                R * t / k, R * (t + 1) / k);
        else fail = 1;
        free(blk);
    }
    add_parts(tt, parts, used, n, st);
    free(parts);
    return fail;
}

int silu_affine(const float *z, float *a, const float *scale, const float *shift, long R,
                long C, long par)
{
    int nt = NT_MAX();
#pragma omp parallel num_threads(nt) if (nt > 1)
    {
        THREAD_ID(t, k);
        silu_affine_rows(z, a, scale, shift, C, R * t / k, R * (t + 1) / k);
    }
    return 0;
}

static int bnsilu_backward_p(const float *ga, const float *ga2, const proj_t *proj,
                             const float *z, const float *scale, const float *shift,
                             const float *mean, const float *gamma, const float *invstd,
                             float *gz, double *s1, double *s2, long R, long C, long par)
{
    int nt = NT_MAX();
    size_t sd = PADD(2 * C);
    double *ps = (double *)calloc((size_t)nt * sd, sizeof(double));
    float *k3 = (float *)malloc((size_t)C * 3 * sizeof(float));
    if (!ps || !k3) { free(ps); free(k3); return 1; }
    int used = 1;
#pragma omp parallel num_threads(nt) if (nt > 1)
    {
        THREAD_ID(t, k);
        RECORD_TEAM(used, k);
        long r0 = R * t / k, r1 = R * (t + 1) / k;
        bnsilu_reduce_rows(ga, ga2, proj, z, scale, shift, mean, gz, ps + (size_t)t * sd,
                           ps + (size_t)t * sd + C, C, r0, r1);
#pragma omp barrier
#pragma omp single
        {
            for (int u = 0; u < used; ++u)
                for (long c = 0; c < C; ++c) {
                    s1[c] += ps[(size_t)u * sd + c];
                    s2[c] += ps[(size_t)u * sd + C + c];
                }
            for (long c = 0; c < C; ++c) {  /* gz = ka * gy + kb * z + kc */
                double inv = invstd[c], ka = (double)gamma[c] * inv;
                double kb = -ka * inv * inv * s2[c] / (double)R;
                double kc = -ka * s1[c] / (double)R - kb * (double)mean[c];
                k3[c] = (float)ka; k3[C + c] = (float)kb; k3[2 * C + c] = (float)kc;
            }
        }
        bnsilu_apply_rows(gz, z, k3, k3 + C, k3 + 2 * C, C, r0, r1);
    }
    free(ps); free(k3);
    return 0;
}

/* ga2 (may be NULL): a second gradient of the activation, added to ga; gz may then be the
   memory of ga or ga2 (it is written row by row after both are read) */
int bnsilu_backward(const float *ga, const float *ga2, const float *z, const float *scale,
                    const float *shift, const float *mean, const float *gamma,
                    const float *invstd, float *gz, double *s1, double *s2, long R, long C,
                    long par)
{
    return bnsilu_backward_p(ga, ga2, NULL, z, scale, shift, mean, gamma, invstd, gz, s1, s2,
                             R, C, par);
}

/* ---- depthwise convs of a BN + SiLU activation, applied on the fly, with output sums ----
   z: (N, H, W, C) channels-last rows; a = silu(z * scale + shift). A work item is a sample
   n and a group of G consecutive channels (G a multiple of 16, chosen so that the item's
   rows stay in the core's L2 cache). It walks down the input rows zero-padded by Q (the
   largest pad), activating each row once into a ring of 2Q + 1 rows of (W + 2Q) x G floats,
   and writes every output row whose last input row is ready: the input is read once, each
   output is written row after row, and the activation is never stored. A conv's taps w:
   (K * K, Cp), Cp = C rounded up to 16, zero beyond C; out: (N, Ho, Wo, C), pad K / 2,
   stride S; with s, the per-(n, c) sums of out and out^2 (N, Cp) in double, accumulated by
   one item only (float over a row's pixels first). */
typedef struct {
    const float *w;
    float *out;
    double *s, *sq;
    long K, S, Ho, Wo;
} dwconv_t;

#define DW_STRIP 8           /* output pixels of a row accumulated together */
#define DW_RING_FLOATS 262144L /* 1 MiB: an item's ring of rows stays in a core's L2 cache */
#define DW_QMAX 7            /* largest pad (K <= 15) */

/* padded input row r (0 <= r < H + 2Q) of one item into pr: Wp x G floats, zero outside;
   the activation of z, or z itself when scale is NULL */
static void dwact_row(const float *z, const float *scale, const float *shift, float *pr,
                      long n, long r, long H, long W, long C, long c0, long G, long Q)
{
    long Wp = W + 2 * Q, nc = C - c0 < G ? C - c0 : G;
    int inside = r >= Q && r < H + Q;
    for (long x = 0; x < Wp; ++x) {
        float *px = pr + x * G;
        long c = 0;
        if (inside && x >= Q && x < W + Q) {
            const float *zp = z + ((size_t)(n * H + r - Q) * W + (x - Q)) * C + c0;
            if (scale)
                silu_row(zp, scale + c0, shift + c0, px, NULL, nc);
            else
                for (; c < nc; ++c) px[c] = zp[c];
            c = nc;
        }
        for (; c < G; ++c) px[c] = 0.0f;
    }
}

#if defined(__AVX512F__)
/* one strip of DW_STRIP outputs, stride 1, kernel KK known at compile time: each input
   vector of a tap row is loaded once and used by every output it reaches (registers) */
#define DW_STRIP_S1(KK)                                                                      \
    static void dw_strip_s1_##KK(const float *const *rows, long off, long G,                \
                                 const float *w, long Cp, __m512 *acc)                      \
    {                                                                                        \
        for (int b = 0; b < DW_STRIP; ++b) acc[b] = _mm512_setzero_ps();                     \
        for (int i = 0; i < KK; ++i) {                                                       \
            const float *pr = rows[i] + off;                                                 \
            __m512 x[DW_STRIP + KK - 1];                                                     \
            for (int t = 0; t < DW_STRIP + KK - 1; ++t) x[t] = _mm512_load_ps(pr + t * G);  \
            for (int j = 0; j < KK; ++j) {                                                   \
                __m512 wv = _mm512_loadu_ps(w + (size_t)(i * KK + j) * Cp);                  \
                for (int b = 0; b < DW_STRIP; ++b)                                           \
                    acc[b] = _mm512_fmadd_ps(x[b + j], wv, acc[b]);                          \
            }                                                                                \
        }                                                                                    \
    }
DW_STRIP_S1(3)
DW_STRIP_S1(5)
DW_STRIP_S1(7)
#endif

/* output row oh of conv o for the item's channels, from its K input rows rows[i] */
static void dwconv_row(const float *const *rows, long oh, long Q, long n, long C, long Cp,
                       long c0, long G, const dwconv_t *o, int big)
{
    long K = o->K, S = o->S, d = Q - K / 2, Wo = o->Wo;
    float *orow = o->out + (size_t)(n * o->Ho + oh) * Wo * C + c0;
    for (long cb = 0; cb < G && c0 + cb < C; cb += 16) {
        long nc = C - c0 - cb < 16 ? C - c0 - cb : 16;
        const float *wb = o->w + c0 + cb;
        float rs[16], rq[16];
        for (int c = 0; c < 16; ++c) { rs[c] = 0.0f; rq[c] = 0.0f; }
        for (long ow0 = 0; ow0 < Wo; ow0 += DW_STRIP) {
            long nb = Wo - ow0 < DW_STRIP ? Wo - ow0 : DW_STRIP;
            long off = (ow0 * S + d) * G + cb;
#if defined(__AVX512F__)
            __m512 acc[DW_STRIP];
            if (S == 1 && K == 3) dw_strip_s1_3(rows, off, G, wb, Cp, acc);
            else if (S == 1 && K == 5) dw_strip_s1_5(rows, off, G, wb, Cp, acc);
            else if (S == 1 && K == 7) dw_strip_s1_7(rows, off, G, wb, Cp, acc);
            else {
                for (int b = 0; b < DW_STRIP; ++b) acc[b] = _mm512_setzero_ps();
                for (long i = 0; i < K; ++i) {
                    const float *pr = rows[i] + off;
                    for (long j = 0; j < K; ++j) {
                        __m512 wv = _mm512_loadu_ps(wb + (size_t)(i * K + j) * Cp);
                        for (int b = 0; b < DW_STRIP; ++b)
                            acc[b] = _mm512_fmadd_ps(_mm512_load_ps(pr + (b * S + j) * G), wv,
                                                     acc[b]);
                    }
                }
            }
            __mmask16 m = (__mmask16)((1u << nc) - 1u);
            __m512 vs = _mm512_loadu_ps(rs), vq = _mm512_loadu_ps(rq);
            int stream = big && nc == 16 && C % 16 == 0 && ((size_t)(orow + cb) & 63) == 0;
            for (int b = 0; b < nb; ++b) {
                if (stream) _mm512_stream_ps(orow + (ow0 + b) * C + cb, acc[b]);
                else _mm512_mask_storeu_ps(orow + (ow0 + b) * C + cb, m, acc[b]);
                vs = _mm512_add_ps(vs, acc[b]);
                vq = _mm512_fmadd_ps(acc[b], acc[b], vq);
            }
            _mm512_storeu_ps(rs, vs);
            _mm512_storeu_ps(rq, vq);
#else
            float acc[DW_STRIP][16];
            for (int b = 0; b < DW_STRIP; ++b)
                for (int c = 0; c < 16; ++c) acc[b][c] = 0.0f;
            for (long i = 0; i < K; ++i) {
                const float *pr = rows[i] + off;
                for (long j = 0; j < K; ++j)
                    for (int b = 0; b < nb; ++b)
                        for (int c = 0; c < 16; ++c)
                            acc[b][c] += pr[(b * S + j) * G + c] * wb[(i * K + j) * Cp + c];
            }
            for (int b = 0; b < nb; ++b)
                for (int c = 0; c < 16; ++c) {
                    if (c < nc) orow[(ow0 + b) * C + cb + c] = acc[b][c];
                    rs[c] += acc[b][c];
                    rq[c] += acc[b][c] * acc[b][c];
                }
#endif
        }
        if (o->s) {
            double *ds = o->s + (size_t)n * Cp + c0 + cb, *dq = o->sq + (size_t)n * Cp + c0 + cb;
            for (int c = 0; c < nc; ++c) { ds[c] += rs[c]; dq[c] += rq[c]; }
        }
    }
}

/* nconv depthwise convs of silu(z * scale + shift) (of z when scale is NULL), z (N, H, W,
   C); Q the largest pad */
int dw_act(const float *z, const float *scale, const float *shift, const dwconv_t *convs,
           long nconv, long N, long H, long W, long C, long Q, long par)
{
    long Cp = (C + 15) / 16 * 16, R = 2 * Q + 1, Wp = W + 2 * Q;
    long G = (DW_RING_FLOATS / (R * Wp)) / 16 * 16;
    if (G < 16) G = 16;
    if (G > Cp) G = Cp;
    long ngrp = (Cp + G - 1) / G, items = N * ngrp;
    /* slack after a row: the unused lanes of a row's last strip read on (never used) */
    size_t rowf = (size_t)Wp * G + (size_t)G * (DW_STRIP * 2 + 2 * DW_QMAX);
    size_t ring = (size_t)R * rowf;
    int nt = NT_MAX(), fail = 0;
    if (Q > DW_QMAX) return 2;
#pragma omp parallel num_threads(nt) if (nt > 1)
    {
        float *pl = NULL; /* 64-byte aligned: every 16-channel vector is one cache line */
        if (posix_memalign((void **)&pl, 64, ring * sizeof(float)) == 0)
            for (size_t k = 0; k < ring; ++k) pl[k] = 0.0f;
        else
            pl = NULL;
        if (!pl) {
#pragma omp atomic write
            fail = 1;
        }
        const float *rows[2 * DW_QMAX + 1];
#pragma omp for schedule(static)
        for (long it = 0; it < items; ++it) {
            if (!pl) continue;
            long n = it / ngrp, c0 = (it % ngrp) * G;
            for (long r = 0; r < H + 2 * Q; ++r) {
                dwact_row(z, scale, shift, pl + (size_t)(r % R) * rowf, n, r, H, W, C, c0, G, Q);
                for (long k = 0; k < nconv; ++k) {
                    const dwconv_t *o = &convs[k];
                    long top = r - (Q - o->K / 2) - o->K + 1; /* = oh * S when row oh is due */
                    if (top < 0 || top % o->S || top / o->S >= o->Ho) continue;
                    for (long i = 0; i < o->K; ++i)
                        rows[i] = pl + (size_t)((top + Q - o->K / 2 + i) % R) * rowf;
                    int big = (size_t)N * o->Ho * o->Wo * C * sizeof(float) > STREAM_MIN_BYTES;
                    dwconv_row(rows, top / o->S, Q, n, C, Cp, c0, G, o, big);
                }
            }
        }
        free(pl);
#if defined(__AVX512F__)
        _mm_sfence(); /* the streaming stores are visible before the team's barrier */
#endif
    }
    return fail;
}

/* bnsilu_backward with the gradient of a computed from a narrow projection (proj_t) */
int bnsilu_proj_backward(const float *gz2, const float *w, const long *ends, const float *m,
                         const float *gpool, const float *z, const float *scale,
                         const float *shift, const float *mean, const float *gamma,
                         const float *invstd, float *gz, double *s1, double *s2, long R,
                         long C, long nseg, long q, long hw, long par)
{
    proj_t p = {gz2, w, ends, m, gpool, nseg, q, hw};
    return bnsilu_backward_p(NULL, NULL, &p, z, scale, shift, mean, gamma, invstd, gz, s1, s2,
                             R, C,
                             par);
}
"""

_FLAGS = ["-O3", "-march=native", "-fPIC", "-shared", "-std=c99", "-fno-math-errno", "-fopenmp"]
_PREFERRED = ["-mprefer-vector-width=512"]
"""Tried first: compilers otherwise vectorise with 256-bit registers on AVX-512 CPUs (the
depthwise weight gradient runs ~20% faster with 512); where no 512-bit unit exists the
flag changes nothing."""
"""``-fopenmp``: the library needs ``libgomp.so.1``, which the loader resolves to the copy torch
has already loaded (its own OpenMP runtime: the kernels share torch's threads)."""
_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_tried = False
_error = ""
_seconds = {"dw": 0.0, "bn": 0.0, "conv": 0.0}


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
    parts = [_SOURCE, cc, *_FLAGS, *_PREFERRED, _cpu_flags()]
    key = hashlib.sha256("\n".join(parts).encode()).hexdigest()
    out = _cache_dir() / f"archtools_dw_{key[:16]}.so"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
            src, lib = Path(tmp) / "k.c", Path(tmp) / "k.so"
            src.write_text(_SOURCE)
            proc = None
            for extra in (_PREFERRED, []):  # a compiler without the preference: plain flags
                proc = subprocess.run(
                    [cc, *_FLAGS, *extra, str(src), "-o", str(lib)], capture_output=True, text=True
                )
                if proc.returncode == 0:
                    break
            assert proc is not None
            if proc.returncode != 0:
                raise RuntimeError(f"{cc} failed: {proc.stderr.strip()[:500]}")
            os.replace(lib, out)  # atomic: a concurrent build leaves one complete file
    lib_ = ctypes.CDLL(str(out))
    ptr, long = ctypes.c_void_p, ctypes.c_long
    signatures = {
        "dw_wgrad": [ptr] * 3 + [long] * 11,
        "bn_stats": [ptr] * 3 + [long] * 3,
        "silu_affine": [ptr] * 4 + [long] * 3,
        "bnsilu_backward": [ptr] * 11 + [long] * 3,
        "silu_pool": [ptr] * 4 + [long] * 5,
        "proj_forward": [ptr] * 7 + [long] * 7,
        "proj_backward": [ptr] * 6 + [long] * 7,
        "bnsilu_proj_backward": [ptr] * 14 + [long] * 6,
        "dw_act": [ptr] * 4 + [long] * 7,
    }
    for name, args in signatures.items():
        fn = getattr(lib_, name)
        fn.restype = ctypes.c_int
        fn.argtypes = args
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


def native_seconds() -> dict[str, float]:
    """Wall seconds spent so far in this process in the native kernels, by kind (profiles).

    ``dw``: the depthwise weight gradient; ``bn``: the batch-norm + SiLU kernels; ``conv``:
    the depthwise convs of :func:`dw_act`.
    """
    return dict(_seconds)


def _lib_or_raise() -> ctypes.CDLL:
    if not available() or _lib is None:
        raise RuntimeError(f"native kernels not available: {_error or 'disabled'}")
    return _lib


def _par(work: int) -> int:
    """1: split the work among the OpenMP threads; 0: run it in the calling thread."""
    return int(work >= SERIAL_MACS and torch.get_num_threads() > 1)


def _check(rc: int, name: str) -> None:
    if rc != 0:
        raise MemoryError(f"native kernel {name}: out of memory")


def bn_stats(rows: Tensor) -> tuple[Tensor, Tensor]:
    """Per-column mean and biased variance of a contiguous float32 (R, C) matrix.

    One pass: sums of ``x - x[0]`` and its square (the first row as a shift, so
    ``E[x^2] - E[x]^2`` does not cancel), in float over blocks of 32 rows, then in float64.

    Example:
        >>> x = torch.randn(1000, 3) + 100.0
        >>> m, v = bn_stats(x) if available() else (x.mean(0), x.var(0, unbiased=False))
        >>> bool(torch.allclose(v, x.var(0, unbiased=False), rtol=1e-4))
        True
    """
    lib = _lib_or_raise()
    t0 = time.perf_counter()
    r, c = rows.shape
    s = torch.zeros(c, dtype=torch.float64)
    sq = torch.zeros(c, dtype=torch.float64)
    _check(lib.bn_stats(rows.data_ptr(), s.data_ptr(), sq.data_ptr(), r, c, _par(r * c)), "bn")
    d = s / r
    mean = rows[0].double() + d
    var = (sq / r - d * d).clamp_(min=0.0)
    _seconds["bn"] += time.perf_counter() - t0
    return mean.float(), var.float()


def silu_affine(rows: Tensor, scale: Tensor, shift: Tensor) -> Tensor:
    """``silu(rows * scale + shift)`` (per column), one pass; float32 (R, C) contiguous."""
    lib = _lib_or_raise()
    t0 = time.perf_counter()
    r, c = rows.shape
    out = torch.empty_like(rows)
    sc, sh = scale.contiguous(), shift.contiguous()
    lib.silu_affine(rows.data_ptr(), out.data_ptr(), sc.data_ptr(), sh.data_ptr(), r, c,
                    _par(r * c))  # fmt: skip
    _seconds["bn"] += time.perf_counter() - t0
    return out


def silu_pool(rows: Tensor, scale: Tensor, shift: Tensor, n: int) -> Tensor:
    """Per-sample column means (n, C) of ``silu(rows * scale + shift)``, without writing it.

    ``rows`` (R, C) float32 contiguous holds ``n`` samples of ``R / n`` consecutive rows
    (channels-last pixels). Sums in float over blocks of 64 rows, then in float64.

    Example:
        >>> z = torch.randn(12, 5)
        >>> sc, sh = torch.rand(5), torch.randn(5)
        >>> ref = torch.nn.functional.silu(z * sc + sh).view(3, 4, 5).mean(1)
        >>> ok = not available() or torch.allclose(silu_pool(z, sc, sh, 3), ref, atol=1e-6)
        >>> ok
        True
    """
    lib = _lib_or_raise()
    t0 = time.perf_counter()
    r, c = rows.shape
    pool = torch.zeros(n, c, dtype=torch.float64)
    sc, sh = scale.contiguous(), shift.contiguous()
    _check(lib.silu_pool(rows.data_ptr(), sc.data_ptr(), sh.data_ptr(), pool.data_ptr(), r, c,
                         n, r // n, _par(r * c)), "silu_pool")  # fmt: skip
    _seconds["bn"] += time.perf_counter() - t0
    return (pool / (r // n)).float()


def proj_forward(
    rows: Tensor,
    scale: Tensor,
    shift: Tensor,
    mult: Tensor,
    weight: Tensor,
    ends: Tensor,
    out: Tensor | None = None,
) -> Tensor:
    """A narrow segmented projection of ``silu(rows * scale + shift) * mult`` (one pass).

    Column segment ``i`` of the rows (``ends``: cumulative segment ends) is one candidate;
    its ``q`` outputs are columns ``i q .. i q + q`` of the result: ``out[r, i q + o] =
    sum_{c in i} a[r, c] mult[n, c] weight[o, c]`` (``n``: the sample of row ``r``).

    Args:
        rows: (R, C) float32 contiguous, ``n`` samples of ``R / n`` rows.
        scale: (C,) per-column scale of the BN.
        shift: (C,) per-column shift.
        mult: (n, C) per-sample factor (Squeeze-Excite).
        weight: (q, C): column ``c`` holds the weights of ``c``'s candidate.
        ends: (segments,) int64 cumulative column ends.
        out: (R, segments q) float32 to add to (default: a new tensor).

    Returns:
        (R, segments q).
    """
    lib = _lib_or_raise()
    t0 = time.perf_counter()
    r, c = rows.shape
    n, q, nseg = mult.shape[0], weight.shape[0], ends.shape[0]
    add = out is not None
    res = out if out is not None else torch.empty(r, nseg * q, dtype=rows.dtype)
    args = [t.contiguous() for t in (scale, shift, mult, weight, ends)]
    rc = lib.proj_forward(rows.data_ptr(), *[t.data_ptr() for t in args], res.data_ptr(), r, c,
                          nseg, q, r // n, int(add), _par(r * c * q))  # fmt: skip
    _check(rc, "proj_forward")
    _seconds["bn"] += time.perf_counter() - t0
    return res


def proj_backward(
    rows: Tensor, scale: Tensor, shift: Tensor, gz2: Tensor, ends: Tensor, n: int
) -> Tensor:
    """Per-sample products (n, q, C) of :func:`proj_forward`'s output gradient and activation.

    ``out[n, o, c] = sum over the rows r of sample n of gz2[r, i q + o] * a[r, c]`` for ``c``
    in segment ``i``, ``a = silu(rows * scale + shift)``; from it the projection's weight
    gradient and the Squeeze-Excite factor's gradient are small contractions.
    """
    lib = _lib_or_raise()
    t0 = time.perf_counter()
    r, c = rows.shape
    nseg = ends.shape[0]
    q = gz2.shape[1] // nseg
    tt = torch.zeros(n, q, c, dtype=rows.dtype)
    args = [t.contiguous() for t in (scale, shift, gz2, ends)]
    rc = lib.proj_backward(rows.data_ptr(), *[t.data_ptr() for t in args], tt.data_ptr(), r, c,
                           n, nseg, q, r // n, _par(r * c * q))  # fmt: skip
    _check(rc, "proj_backward")
    _seconds["bn"] += time.perf_counter() - t0
    return tt


def bn_silu_backward(
    ga: Tensor | None,
    rows: Tensor,
    gamma: Tensor,
    beta: Tensor,
    mean: Tensor,
    invstd: Tensor,
    proj: tuple[Tensor, Tensor, Tensor, Tensor, Tensor] | None = None,
    ga2: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Gradients (input, gamma, beta) of ``silu(BN(rows))`` with batch statistics, two passes.

    Args:
        ga: gradient of the activation, (R, C) float32 contiguous (None with ``proj``).
        rows: the BN input, (R, C) float32 contiguous.
        gamma: BN weight.
        beta: BN bias.
        mean: batch mean.
        invstd: batch ``1 / sqrt(var + eps)``.
        proj: ``(gz2, weight, ends, mult, gpool)``: the activation feeds
            :func:`proj_forward` (times ``mult``) and a mean pool whose gradient, divided by
            the pixels per sample, is ``gpool`` (n, C); the activation's gradient
            ``mult * (gz2 projected back) + gpool`` is computed on the fly, never stored.
        ga2: a second gradient of the activation (same shape as ``ga``; not with
            ``proj``), added to ``ga`` in the first pass (no separate sum is stored). The
            input gradient is then written into ``ga2``'s memory, which the caller gives
            up (the activation feeds two convolutions: their input gradients are ``ga``
            and ``ga2``).

    Example:
        >>> z = torch.randn(6, 4, dtype=torch.float64, requires_grad=True)
        >>> g, b = torch.rand(4) + 0.5, torch.randn(4)
        >>> ga, ga2 = torch.randn(6, 4), torch.randn(6, 4)
        >>> bn = torch.nn.functional.batch_norm
        >>> y = torch.nn.functional.silu(bn(z, None, None, g.double(), b.double(), True))
        >>> ref = torch.autograd.grad(y, z, (ga + ga2).double())[0].float()
        >>> zf = z.detach().float()
        >>> m, v = zf.mean(0), zf.var(0, unbiased=False)
        >>> inv = torch.rsqrt(v + 1e-5)
        >>> got = bn_silu_backward(ga, zf, g, b, m, inv, ga2=ga2.clone())[0] if available() else ref
        >>> bool(torch.allclose(got, ref, atol=1e-4))
        True
    """
    lib = _lib_or_raise()
    t0 = time.perf_counter()
    r, c = rows.shape
    scale = (gamma * invstd).contiguous()
    shift = (beta - mean * scale).contiguous()
    stats = [t.contiguous() for t in (scale, shift, mean, gamma, invstd)]
    s1 = torch.zeros(c, dtype=torch.float64)
    s2 = torch.zeros(c, dtype=torch.float64)
    if proj is not None and ga2 is not None:
        raise ValueError("bn_silu_backward: ga2 is for a read gradient, not with proj")
    second = None if ga2 is None else ga2.contiguous()
    gz = torch.empty_like(rows) if second is None else second
    tail = [gz.data_ptr(), s1.data_ptr(), s2.data_ptr(), r, c]
    if proj is None:
        assert ga is not None
        ga = ga.contiguous()
        rc = lib.bnsilu_backward(ga.data_ptr(), None if second is None else second.data_ptr(),
                                 rows.data_ptr(), *[t.data_ptr() for t in stats], *tail,
                                 _par(r * c))  # fmt: skip
    else:
        gz2, weight, ends, mult, gpool = (t.contiguous() for t in proj)
        nseg, q = ends.shape[0], weight.shape[0]
        rc = lib.bnsilu_proj_backward(
            gz2.data_ptr(), weight.data_ptr(), ends.data_ptr(), mult.data_ptr(),
            gpool.data_ptr(), rows.data_ptr(), *[t.data_ptr() for t in stats], *tail, nseg, q,
            r // mult.shape[0], _par(r * c * q),
        )  # fmt: skip
    _check(rc, "bn_silu_backward")
    _seconds["bn"] += time.perf_counter() - t0
    return gz, (s2 * invstd.double()).to(gamma.dtype), s1.to(beta.dtype)


SERIAL_MACS = 200_000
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
    lib = _lib_or_raise()
    t0 = time.perf_counter()
    n, width, h, w = x.shape
    ho, wo = g.shape[-2:]
    lo, hi = channels if channels is not None else (0, width)
    c = hi - lo
    xc = x.permute(0, 2, 3, 1).contiguous()  # a view's storage when x is channels-last
    gc = g.permute(0, 2, 3, 1).contiguous()
    acc = torch.zeros(k * k, c, dtype=torch.float32)
    xp, gp = xc.data_ptr() + 4 * lo, gc.data_ptr() + 4 * lo
    rc = lib.dw_wgrad(xp, gp, acc.data_ptr(), n, h, w, c, width, ho, wo, k, s, p,
                      _par(n * ho * wo * c * k * k))  # fmt: skip
    _check(rc, "dw_wgrad")
    out = acc.t().reshape(c, 1, k, k).contiguous()
    _seconds["dw"] += time.perf_counter() - t0
    return out


class _DWConv(ctypes.Structure):
    """One conv of :func:`dw_act` (the C ``dwconv_t``)."""

    _fields_ = [("w", ctypes.c_void_p), ("out", ctypes.c_void_p), ("s", ctypes.c_void_p),
                ("sq", ctypes.c_void_p), ("K", ctypes.c_long), ("S", ctypes.c_long),
                ("Ho", ctypes.c_long), ("Wo", ctypes.c_long)]  # fmt: skip


DWOut = tuple[Tensor, Tensor | None, Tensor | None]
"""A conv of :func:`dw_act`: output rows, batch mean and biased variance (or None)."""


def dw_act(
    rows: Tensor,
    shape: tuple[int, int, int],
    scale: Tensor | None,
    shift: Tensor | None,
    convs: Sequence[tuple[Tensor, int]],
    stats: bool = True,
) -> list[DWOut]:
    """Depthwise convs (pad K // 2) of ``silu(rows * scale + shift)``, which is never stored.

    Outputs larger than a core's cache are written with streaming stores (they leave the
    caches before anything reads them again, and a plain store first reads each line in);
    that is most of the gain: on (8, 320, 64, 64), 3x3 with the activation and statistics,
    7.1 ms against 12.1 ms for activation, oneDNN conv and statistics (with plain stores,
    12.8 against 15.2 ms in another run; ``reports/bench-supernet.md``). With ``scale``
    None the convs are of ``rows`` itself (the input gradient of a depthwise conv at stride
    1 is one, with the flipped kernel).

    Each sample's activation is computed once, row by row, into a ring of rows that stays
    in the cache, and every conv reads it there; with ``stats`` each output's per-channel
    batch mean and biased variance are summed as it is written (float over a row, float64
    over rows). Against the activation, a oneDNN conv and :func:`bn_stats` one after the
    other, three passes over memory fewer.

    Args:
        rows: (N*H*W, C) float32 contiguous: a channels-last (N, C, H, W) tensor's pixels.
        shape: (N, H, W).
        scale: per-channel scale (C,) of the activation's affine map, or None (no activation).
        shift: per-channel shift (C,) (ignored without ``scale``).
        convs: ``(weight (C, 1, K, K), stride)`` per conv, K odd, at most 15, stride 1 or 2.
        stats: whether to return the outputs' statistics.

    Returns:
        Per conv: (output rows (N*Ho*Wo, C), batch mean (C,) or None, biased variance or None).

    Raises:
        RuntimeError: when the native kernels are not :func:`available`.
        ValueError: for an even kernel or one wider than 15, a stride other than 1 or 2, or
            no conv.

    Example:
        >>> import torch.nn.functional as F
        >>> z = torch.randn(2 * 5 * 5, 20)
        >>> sc, sh, wt = torch.rand(20), torch.randn(20), torch.randn(20, 1, 3, 3)
        >>> a = F.silu(z * sc + sh).view(2, 5, 5, 20).permute(0, 3, 1, 2)
        >>> ref = F.conv2d(a, wt, None, 2, 1, 1, 20).permute(0, 2, 3, 1).reshape(-1, 20)
        >>> if available():
        ...     [(out, mean, var)] = dw_act(z, (2, 5, 5), sc, sh, [(wt, 2)])
        ... else:
        ...     out, mean = ref, ref.mean(0)
        >>> bool(torch.allclose(out, ref, atol=1e-5))
        True
        >>> bool(torch.allclose(mean, ref.mean(0), atol=1e-5))
        True
    """
    lib = _lib_or_raise()
    t0 = time.perf_counter()
    n, h, w = shape
    c = rows.shape[1]
    cp = (c + 15) // 16 * 16
    bad = [int(wt.shape[-1]) for wt, _ in convs if int(wt.shape[-1]) % 2 == 0 or wt.shape[-1] > 15]
    if bad or not convs:
        raise ValueError(f"dw_act: kernels must be odd and at most 15, got {bad or 'none'}")
    if any(stride not in (1, 2) for _, stride in convs):  # the rows' slack is sized for these
        raise ValueError(f"dw_act: strides must be 1 or 2, got {[st for _, st in convs]}")
    rows = rows.contiguous()
    structs = (_DWConv * len(convs))()
    keep: list[Tensor] = []
    outs: list[tuple[Tensor, Tensor | None, Tensor | None]] = []
    for k, (wt, stride) in enumerate(convs):
        kk = int(wt.shape[-1])
        taps = rows.new_zeros(kk * kk, cp)
        taps[:, :c] = wt.detach().reshape(c, kk * kk).t()
        ho, wo = (h - 1) // stride + 1, (w - 1) // stride + 1
        out = rows.new_empty(n * ho * wo, c)
        s = torch.zeros(n, cp, dtype=torch.float64) if stats else None
        sq = torch.zeros(n, cp, dtype=torch.float64) if stats else None
        structs[k] = _DWConv(
            taps.data_ptr(), out.data_ptr(), s.data_ptr() if s is not None else None,
            sq.data_ptr() if sq is not None else None, kk, stride, ho, wo,
        )  # fmt: skip
        keep.append(taps)
        outs.append((out, s, sq))
    sc = scale.detach().contiguous() if scale is not None else None
    sh = shift.detach().contiguous() if shift is not None and sc is not None else None
    q = max(int(wt.shape[-1]) // 2 for wt, _ in convs)
    rc = lib.dw_act(rows.data_ptr(), sc.data_ptr() if sc is not None else None,
                    sh.data_ptr() if sh is not None else None, ctypes.addressof(structs),
                    len(convs), n, h, w, c, q, _par(rows.numel() * 9))  # fmt: skip
    _check(rc, "dw_act")
    result: list[DWOut] = []
    for out, s, sq in outs:
        if s is None or sq is None:
            result.append((out, None, None))
            continue
        count = out.shape[0]
        mean = s.sum(0)[:c] / count
        var = (sq.sum(0)[:c] / count - mean * mean).clamp_(min=0.0)
        result.append((out, mean.float(), var.float()))
    _seconds["conv"] += time.perf_counter() - t0
    return result
