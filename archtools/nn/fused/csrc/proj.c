/* Narrow Ghost projections fused with Squeeze-Excite and BN + SiLU (proj_forward,
   proj_backward): the activation a = silu(z * scale + shift) of each row is made in a
   per-thread buffer and never stored. See proj_t (common.h) for the layout. */
#include "common.h"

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

static void proj_fwd_rows(const float *restrict z, const float *restrict scale,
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
static void proj_back_rows(const float *restrict z, const float *restrict scale,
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
    return fail ? AK_NO_MEMORY : AK_OK;
}

int proj_backward(const float *z, const float *scale, const float *shift, const float *gz2,
                  const long *ends, float *tt, long R, long C, long N, long nseg, long q,
                  long hw, long par)
{
    proj_t p = {gz2, NULL, ends, NULL, NULL, nseg, q, hw};
    int nt = NT_MAX(), fail = 0;
    size_t n = (size_t)N * q * C, st = PADF(n);
    float *parts = (float *)calloc((size_t)nt * st, sizeof(float));
    if (!parts) return AK_NO_MEMORY;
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
    return fail ? AK_NO_MEMORY : AK_OK;
}
