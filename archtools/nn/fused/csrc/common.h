/* Internal helpers shared by the kernel sources (not part of the interface that Python
   calls: that is archtools_kernels.h). */
#ifndef ARCHTOOLS_KERNELS_COMMON_H
#define ARCHTOOLS_KERNELS_COMMON_H

#define _POSIX_C_SOURCE 200112L /* posix_memalign under -std=c99 */
#include <stddef.h>
#include <stdlib.h>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif

#include "archtools_kernels.h"

/* Per-thread scratch: each thread's region of a shared block starts at least one 64-byte
   cache line after the previous thread's ends (stride in floats / doubles). Without the gap
   the two threads' per-row writes to the neighbouring ends share a line, which then moves
   between the cores on every row (bn_stats on 32768 x 320 rows: 2.6 ms -> 1.6 ms). */
#define PADF(n) ((((size_t)(n) + 15) & ~(size_t)15) + 16)
#define PADD(n) ((((size_t)(n) + 7) & ~(size_t)7) + 8)
#define GAPF 16 /* floats: one cache line before a thread's own malloc'd scratch */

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

static inline void add_parts(float *dst, const float *parts, int nt, size_t n, size_t stride) {
    for (int t = 0; t < nt; ++t)
        for (size_t i = 0; i < n; ++i) dst[i] += parts[(size_t)t * stride + i];
}

/* ---- exp, sigmoid and SiLU of float32 rows ---- */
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

/* a[c] = silu(z[c] * scale[c] + shift[c]) and, with sg, its sigmoid: one row of C. With
   AVX-512, 16 lanes at a time (exp as 2^f scaled by vscalefps, 1 / (1 + e) by a reciprocal
   estimate and one Newton step: ~1e-7 relative, like the scalar code of the tail). */
#if defined(__AVX512F__)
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

static inline void silu_row(const float *restrict z, const float *restrict scale,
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

#endif
