/* archtools native CPU kernels of the fused supernet: the functions that Python calls
   (archtools/nn/fused/kernels/, through ctypes) and their return codes.

   Every tensor is float32 (the index arrays int64), C-contiguous as described per function,
   on the CPU. ``par``: 1 splits the rows among the OpenMP threads (torch's own runtime),
   0 runs in the calling thread. Per-thread partial sums are added in thread order, so a
   result repeats exactly for a given thread count. */
#ifndef ARCHTOOLS_KERNELS_H
#define ARCHTOOLS_KERNELS_H

/* Return codes of every function below (archtools/nn/fused/kernels/_lib.py maps them to
   their meanings; keep the two in step). */
typedef enum {
    AK_OK = 0,               /* done */
    AK_NO_MEMORY = 1,        /* a scratch allocation failed */
    AK_PAD_TOO_LARGE = 2,    /* dw_act: a kernel's pad exceeds DW_QMAX (kernel > 15) */
    AK_BAD_ARGUMENT = 3      /* a size, kernel or stride the kernel does not take */
} ak_status;

/* One depthwise conv of dw_act: taps w (K * K, Cp), Cp = C rounded up to 16, zero beyond
   C; out (N, Ho, Wo, C); s and sq (N, Cp) per-sample sums of out and out^2 in double, or
   NULL for no statistics; kernel K (odd), stride S (1 or 2), pad K / 2. */
typedef struct {
    const float *w;
    float *out;
    double *s, *sq;
    long K, S, Ho, Wo;
} dwconv_t;

/* Depthwise-conv weight gradient: x (N, H, W, L) and g (N, Ho, Wo, L) channels-last, of
   which C channels (L >= C: a channel range of a wider tensor, the pointers offset to it)
   are used; acc (K * K, C), accumulated into. */
int dw_wgrad(const float *x, const float *g, float *acc, long N, long H, long W, long C,
             long L, long Ho, long Wo, long K, long S, long P, long par);

/* Column sums of z - z[0] and of its square, z (R, C), added to s and sq (C doubles). */
int bn_stats(const float *z, double *s, double *sq, long R, long C, long par);

/* a = silu(z * scale + shift) per column, z and a (R, C). */
int silu_affine(const float *z, float *a, const float *scale, const float *shift, long R,
                long C, long par);

/* Per-sample column sums (N, C doubles, added to pool) of silu(z * scale + shift); z holds
   N samples of hw consecutive rows. */
int silu_pool(const float *z, const float *scale, const float *shift, double *pool, long R,
              long C, long N, long hw, long par);

/* z2[r, i q + o] (+)= sum over the columns c of segment i of a[r, c] m[n, c] w[o, c],
   a = silu(z * scale + shift); ends: nseg cumulative segment ends; add: 1 adds to z2. */
int proj_forward(const float *z, const float *scale, const float *shift, const float *m,
                 const float *w, const long *ends, float *z2, long R, long C, long nseg,
                 long q, long hw, long add, long par);

/* tt[n, o, c] += sum over the rows r of sample n of gz2[r, i q + o] * a[r, c] (c in
   segment i); tt (N, q, C). */
int proj_backward(const float *z, const float *scale, const float *shift, const float *gz2,
                  const long *ends, float *tt, long R, long C, long N, long nseg, long q,
                  long hw, long par);

/* Gradient gz (R, C) of silu(BN(z)) with batch statistics, from the activation's gradient
   ga (plus ga2 when not NULL; gz may be ga2's memory); s1, s2: the column sums of the BN
   output gradient and of it times (z - mean), in double (gamma's and beta's gradients). */
int bnsilu_backward(const float *ga, const float *ga2, const float *z, const float *scale,
                    const float *shift, const float *mean, const float *gamma,
                    const float *invstd, float *gz, double *s1, double *s2, long R, long C,
                    long par);

/* bnsilu_backward whose activation gradient m * (gz2 projected back by w) + gpool is
   computed on the fly (the narrow projection of proj_forward, SE factor m, pooled-mean
   gradient gpool (N, C) divided by hw). */
int bnsilu_proj_backward(const float *gz2, const float *w, const long *ends, const float *m,
                         const float *gpool, const float *z, const float *scale,
                         const float *shift, const float *mean, const float *gamma,
                         const float *invstd, float *gz, double *s1, double *s2, long R,
                         long C, long nseg, long q, long hw, long par);

/* nconv depthwise convs (convs[k]) of silu(z * scale + shift), or of z when scale is NULL;
   z (N, H, W, C) channels-last rows; Q: the largest pad K / 2 of the convs. */
int dw_act(const float *z, const float *scale, const float *shift, const dwconv_t *convs,
           long nconv, long N, long H, long W, long C, long Q, long par);

#endif
