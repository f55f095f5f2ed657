/* Weight gradient of a depthwise convolution on channels-last tensors (dw_wgrad).

   For every output row (n, oh) and every tap (i, j) it accumulates
   g[n, oh, ow, c] * x[n, oh*s + i - p, ow*s + j - p, c] over ow in registers, in blocks of
   32, 16 and 8 channels (the channel loop is contiguous in channels-last memory and
   vectorises). With AVX-512, at stride 1 with K = 3, 5 or 7 the interior pixels of a row
   go through a register-blocked loop instead (wgrad_s1_K). */
#include "common.h"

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
static void dw_wgrad_rows(const float *restrict x, const float *restrict g,
                          float *restrict acc, long N, long H, long W, long C, long L,
                          long Ho, long Wo, long K, long S, long P, long r0, long r1)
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

int dw_wgrad(const float *x, const float *g, float *acc, long N, long H, long W, long C,
             long L, long Ho, long Wo, long K, long S, long P, long par)
{
    long rows = N * Ho;
    if (K < 1 || S < 1 || P < 0 || C < 1 || L < C) return AK_BAD_ARGUMENT;
    int nt = NT_MAX();
    size_t n = (size_t)K * K * C, st = PADF(n);
    float *parts = (float *)calloc((size_t)nt * st, sizeof(float));
    if (!parts) return AK_NO_MEMORY;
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
    return AK_OK;
}
