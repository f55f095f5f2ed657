/* Depthwise convs of a BN + SiLU activation applied on the fly, with the outputs' batch
   sums (dw_act). */
#include "common.h"

/* dw_act's outputs larger than this are written with streaming stores: they leave the
   caches before anything reads them again, and a plain store first reads each line in (a
   third of the traffic of a pass). 4 MiB is above a core's L2 cache on the CPUs this was
   measured on (2 MiB on the AVX-512 one; streaming stores exist only in its AVX-512 path).
   The same in silu_affine made no difference in a training step, so it keeps plain
   stores. */
#define STREAM_MIN_BYTES (4UL << 20)

/* z: (N, H, W, C) channels-last rows; a = silu(z * scale + shift). A work item is a sample
   n and a group of G consecutive channels (G a multiple of 16, chosen so that the item's
   rows stay in the core's L2 cache). It walks down the input rows zero-padded by Q (the
   largest pad), activating each row once into a ring of 2Q + 1 rows of (W + 2Q) x G floats,
   and writes every output row whose last input row is ready: the input is read once, each
   output is written row after row, and the activation is never stored. A conv's taps w:
   (K * K, Cp), Cp = C rounded up to 16, zero beyond C; out: (N, Ho, Wo, C), pad K / 2,
   stride S; with s, the per-(n, c) sums of out and out^2 (N, Cp) in double, accumulated by
   one item only (float over a row's pixels first). dwconv_t: archtools_kernels.h. */

#define DW_STRIP 8           /* output pixels of a row accumulated together */
/* 1 MiB: an item's ring of rows, sized to stay in a 2 MiB L2 cache (the AVX-512 CPU it was
   measured on; on a CPU with a smaller L2 it is served from L3) */
#define DW_RING_FLOATS 262144L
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
            (void)big; /* streaming stores: AVX-512 only */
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
    if (Q > DW_QMAX) return AK_PAD_TOO_LARGE;
    if (nconv < 1 || C < 1) return AK_BAD_ARGUMENT;
    for (long k = 0; k < nconv; ++k)
        if (convs[k].K % 2 == 0 || convs[k].K / 2 > Q || (convs[k].S != 1 && convs[k].S != 2))
            return AK_BAD_ARGUMENT;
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
    return fail ? AK_NO_MEMORY : AK_OK;
}
