/* Batch norm + SiLU over float32 rows (R, C): statistics (bn_stats), the activation
   (silu_affine), its per-sample mean (silu_pool), and the two-pass backward
   (bnsilu_backward, bnsilu_proj_backward). Row ranges [r0, r1) per thread. */
#include "common.h"

/* column sums of (z - sh) and (z - sh)^2, sh = the tensor's first row (a shift that keeps
   E[x^2] - E[x]^2 accurate); float over blocks of 32 rows, then double */
static void bn_stats_rows(const float *restrict z, const float *restrict sh,
                          double *restrict s,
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

static void silu_affine_rows(const float *restrict z, float *restrict a,
                             const float *restrict scale,
                             const float *restrict shift, long C, long r0, long r1)
{
    for (long r = r0; r < r1; ++r) {
        const float *zr = z + (size_t)r * C;
        float *ar = a + (size_t)r * C;
        silu_row(zr, scale, shift, ar, NULL, C);
    }
}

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

static int bnsilu_reduce_rows(const float *ga, const float *ga2, const proj_t *proj,
                        const float *restrict z, const float *restrict scale,
                        const float *restrict shift, const float *restrict mean, float *gy_out,
                        double *restrict s1, double *restrict s2, long C, long r0, long r1)
{
    /* gy = silu'(u) * ga written out; its column sums (and with z - mean) accumulated in
       float over blocks of 64 rows, then in double. ga is read (plus ga2, summed row by row
       into a buffer first: gy_out may then be ga's or ga2's memory), or (proj) computed. */
    float *blk = (float *)calloc((size_t)C * 5 + 2 * GAPF, sizeof(float));
    if (!blk) return AK_NO_MEMORY;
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
    return AK_OK;
}

/* per-sample column sums of a over rows [r0, r1) into pool (N, C) (double; float blocks
   of at most 64 rows of one sample) */
static void silu_pool_rows(const float *restrict z, const float *restrict scale,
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

/* in place: gz = ka * gy + kb * z + kc, gy read from (and gz written to) the same buffer */
static void bnsilu_apply_rows(float *restrict gz, const float *restrict z,
                       const float *restrict ka, const float *restrict kb,
                       const float *restrict kc, long C, long r0, long r1)
{
    for (long r = r0; r < r1; ++r) {
        float *g = gz + (size_t)r * C;
        const float *zr = z + (size_t)r * C;
        for (long c = 0; c < C; ++c) g[c] = ka[c] * g[c] + kb[c] * zr[c] + kc[c];
    }
}

int bn_stats(const float *z, double *s, double *sq, long R, long C, long par)
{
    int nt = NT_MAX();
    size_t sd = PADD(2 * C), sf = PADF(2 * C);
    double *ps = (double *)calloc((size_t)nt * sd, sizeof(double));
    float *pt = (float *)calloc((size_t)nt * sf, sizeof(float));
    if (!ps || !pt) { free(ps); free(pt); return AK_NO_MEMORY; }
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
    return AK_OK;
}

int silu_pool(const float *z, const float *scale, const float *shift, double *pool, long R,
              long C, long N, long hw, long par)
{
    int nt = NT_MAX();
    size_t n = (size_t)N * C, sd = PADD(n), sf = PADF(2 * C);
    double *pp = (double *)calloc((size_t)nt * sd, sizeof(double));
    float *pt = (float *)calloc((size_t)nt * sf, sizeof(float));
    if (!pp || !pt) { free(pp); free(pt); return AK_NO_MEMORY; }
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
    return AK_OK;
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
    return AK_OK;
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
    if (!ps || !k3) { free(ps); free(k3); return AK_NO_MEMORY; }
    int used = 1, fail = 0;
#pragma omp parallel num_threads(nt) if (nt > 1)
    {
        THREAD_ID(t, k);
        RECORD_TEAM(used, k);
        long r0 = R * t / k, r1 = R * (t + 1) / k;
        if (bnsilu_reduce_rows(ga, ga2, proj, z, scale, shift, mean, gz, ps + (size_t)t * sd,
                               ps + (size_t)t * sd + C, C, r0, r1) != AK_OK) {
#pragma omp atomic write
            fail = 1;
        }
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
    return fail ? AK_NO_MEMORY : AK_OK;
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


/* bnsilu_backward with the gradient of a computed from a narrow projection (proj_t) */
int bnsilu_proj_backward(const float *gz2, const float *w, const long *ends, const float *m,
                         const float *gpool, const float *z, const float *scale,
                         const float *shift, const float *mean, const float *gamma,
                         const float *invstd, float *gz, double *s1, double *s2, long R,
                         long C, long nseg, long q, long hw, long par)
{
    proj_t p = {gz2, w, ends, m, gpool, nseg, q, hw};
    return bnsilu_backward_p(NULL, NULL, &p, z, scale, shift, mean, gamma, invstd, gz, s1, s2,
                             R, C, par);
}
