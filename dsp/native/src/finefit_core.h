/* The Gen2 reply fine fit's per-frame block data (dsp.gen2.batch.fine_block_sums for one
 * frame), shared by finefit.c (the block-sum kernel) and frames.c (the frame pipeline, which
 * runs _finish's fine fit on its converged frames).
 *
 * Conventions: positions are float64 input-sample indices from each window's first sample;
 * chip positions are float64 chips from the reply start (chip j spans [j, j + 1)). Complex
 * numbers are interleaved float32 pairs (complex64). Every operation is the numpy kernel's, in
 * the same order and precision where numpy's order is fixed (np.interp's formula, float32
 * block differences, numpy's pairwise float32 block sums); the five per-frame float64 sums are
 * sequential (numpy's pairwise/einsum order differs in the last bits). Build with
 * -ffp-contract=off: no fused multiply-adds.
 */
#ifndef FINEFIT_CORE_H
#define FINEFIT_CORE_H

#include <math.h>
#include <stdint.h>

/* np.interp(x, [0, 1, ..., K], f) for one position: x below 0 gives f[0], above K gives f[K],
 * a grid point gives its value, in between slope * (x - j) + f[j] with j = floor(x) and
 * slope = (f[j + 1] - f[j]) / 1.0 (numpy's formula; when it is NaN, numpy's retry from the
 * right end). NaN x gives NaN, except with a one-point grid (K == 0), where numpy gives f[0]. */
static double interp_unit_grid(double x, const double *f, int64_t K)
{
    if (K == 0)
        return f[0];
    if (isnan(x))
        return x;
    if (x < 0.0)
        return f[0];
    if (x >= (double)K)
        return f[K];
    int64_t j = (int64_t)x;               /* floor: 0 <= x < K */
    double xj = (double)j;
    if (xj == x)
        return f[j];
    double slope = (f[j + 1] - f[j]) / 1.0;
    double v = slope * (x - xj) + f[j];
    if (isnan(v)) {
        v = slope * (x - (double)(j + 1)) + f[j + 1];
        if (isnan(v) && f[j] == f[j + 1])
            v = f[j];
    }
    return v;
}

/* numpy's pairwise sum of 1 <= m <= 64 complex64 values a (interleaved float32): fewer than 4
 * sequentially; else four interleaved partial sums combined as (p0 + p1) + (p2 + p3), then
 * the remainder sequentially. */
static inline void pairwise_c64_small(const float *a, int64_t m, float *rr, float *ri)
{
    if (m < 4) {
        float sr = -0.0f, si = -0.0f;
        for (int64_t k = 0; k < m; k++) {
            sr += a[2 * k];
            si += a[2 * k + 1];
        }
        *rr = sr;
        *ri = si;
        return;
    }
    float p0 = a[0], p1 = a[1], p2 = a[2], p3 = a[3], p4 = a[4], p5 = a[5], p6 = a[6], p7 = a[7];
    int64_t k;
    for (k = 4; k < m - (m % 4); k += 4) {
        const float *b = a + 2 * k;
        p0 += b[0];
        p1 += b[1];
        p2 += b[2];
        p3 += b[3];
        p4 += b[4];
        p5 += b[5];
        p6 += b[6];
        p7 += b[7];
    }
    float sr = (p0 + p2) + (p4 + p6);
    float si = (p1 + p3) + (p5 + p7);
    for (; k < m; k++) {
        sr += a[2 * k];
        si += a[2 * k + 1];
    }
    *rr = sr;
    *ri = si;
}

/* numpy's pairwise sum of m >= 1 complex64 values: more than 64 split at (m - m % 8) / 2
 * (numpy's split of 2 m floats at a multiple of 8 floats) and summed recursively. */
static void pairwise_c64(const float *a, int64_t m, float *rr, float *ri)
{
    if (m <= 64) {
        pairwise_c64_small(a, m, rr, ri);
        return;
    }
    int64_t m2 = (m - m % 8) / 2;
    float ar, ai, br, bi;
    pairwise_c64(a, m2, &ar, &ai);
    pairwise_c64(a + 2 * m2, m - m2, &br, &bi);
    *rr = ar + br;
    *ri = ai + bi;
}

/* The five sums of the single-tap fit over a frame's blocks: sw = sum w, sww = sum w^2,
 * sx = sum x (complex), sxw = sum x w (complex), sxx = sum |x|^2 (w the model's mean chip level
 * per block, x the input's block sums). */
typedef struct {
    double sw, sww, sxr, sxi, sxwr, sxwi, sxx;
} FineSums;

/* One frame's block data: nb blocks of Dk input samples from input sample i0, reply start
 * `start` and chip length `ell` (input samples), cum the K + 1 cumulative sums of its chip
 * levels (0 first). Input block sums: decim == 1, differences of the primitive's cumulative
 * sum c (the window's row starts at c entry prow, holds pn + 1 entries, begins at input sample
 * plo; blocks past the row's end are 0); decim > 1, direct sums of the window x (the caller
 * checks 0 <= i0 and i0 + nb Dk <= its length). Writes wr[0 .. nb) (float64 mean chip level per
 * block), sr[0 .. nb) (complex64 block sums) and the sums. */
static void finefit_frame(const double *cum, int64_t K, double start, double ell, int64_t i0, int64_t nb,
                          int64_t Dk, int64_t decim, const float *c, int64_t prow, int64_t pn, int64_t plo,
                          const float *x, double *wr, float *sr, FineSums *out)
{
    int64_t nbr, n;
    if (decim == 1) {
        int64_t off = i0 - plo;
        if (off < 0)
            off = 0;
        if (off > pn)
            off = pn;
        int64_t a0 = prow + off;
        nbr = (prow + pn - a0) / Dk;
        if (nbr > nb)
            nbr = nb;
        const float *cs = c + 2 * a0;
        for (n = 0; n < nbr; n++) {
            const float *e0 = cs + 2 * n * Dk, *e1 = e0 + 2 * Dk;
            sr[2 * n] = e1[0] - e0[0];
            sr[2 * n + 1] = e1[1] - e0[1];
        }
    } else {
        nbr = nb;
        const float *xb = x + 2 * i0;
        for (n = 0; n < nbr; n++) {
            float br, bi;
            if (Dk <= 64)
                pairwise_c64_small(xb + 2 * n * Dk, Dk, &br, &bi);
            else
                pairwise_c64(xb + 2 * n * Dk, Dk, &br, &bi);
            sr[2 * n] = 0.0f + br;           /* numpy's reduction starts from +0 */
            sr[2 * n + 1] = 0.0f + bi;
        }
    }
    for (n = nbr; n < nb; n++)
        sr[2 * n] = sr[2 * n + 1] = 0.0f;
    /* model: mean chip level per block, from the chip primitive at the block edges; and the
     * five float64 sums over the frame's blocks, in two interleaved partial sums (even and odd
     * blocks: independent dependency chains) */
    double sc = (double)Dk / ell;                   /* block length in chips */
    double p0 = -(start - (double)i0) / ell;        /* first block edge, chips */
    double inv = 1.0 / sc;
    double prev = interp_unit_grid(0.0 * sc + p0, cum, K);
    double w0 = 0.0, ww0 = 0.0, xr0 = 0.0, xi0 = 0.0, xwr0 = 0.0, xwi0 = 0.0, xxr0 = 0.0, xxi0 = 0.0;
    double w1 = 0.0, ww1 = 0.0, xr1 = 0.0, xi1 = 0.0, xwr1 = 0.0, xwi1 = 0.0, xxr1 = 0.0, xxi1 = 0.0;
    for (n = 0; n + 1 < nb; n += 2) {
        double c0 = interp_unit_grid((double)(n + 1) * sc + p0, cum, K);
        double c1 = interp_unit_grid((double)(n + 2) * sc + p0, cum, K);
        double v0 = (c0 - prev) * inv, v1 = (c1 - c0) * inv;
        double re0 = (double)sr[2 * n], im0 = (double)sr[2 * n + 1];
        double re1 = (double)sr[2 * n + 2], im1 = (double)sr[2 * n + 3];
        wr[n] = v0;
        wr[n + 1] = v1;
        w0 += v0;
        w1 += v1;
        ww0 += v0 * v0;
        ww1 += v1 * v1;
        xr0 += re0;
        xr1 += re1;
        xi0 += im0;
        xi1 += im1;
        xwr0 += re0 * v0;
        xwr1 += re1 * v1;
        xwi0 += im0 * v0;
        xwi1 += im1 * v1;
        xxr0 += re0 * re0;
        xxr1 += re1 * re1;
        xxi0 += im0 * im0;
        xxi1 += im1 * im1;
        prev = c1;
    }
    if (n < nb) {
        double c0 = interp_unit_grid((double)(n + 1) * sc + p0, cum, K);
        double v0 = (c0 - prev) * inv;
        double re0 = (double)sr[2 * n], im0 = (double)sr[2 * n + 1];
        wr[n] = v0;
        w0 += v0;
        ww0 += v0 * v0;
        xr0 += re0;
        xi0 += im0;
        xwr0 += re0 * v0;
        xwi0 += im0 * v0;
        xxr0 += re0 * re0;
        xxi0 += im0 * im0;
    }
    out->sw = w0 + w1;
    out->sww = ww0 + ww1;
    out->sxr = xr0 + xr1;
    out->sxi = xi0 + xi1;
    out->sxwr = xwr0 + xwr1;
    out->sxwi = xwi0 + xwi1;
    out->sxx = (xxr0 + xxr1) + (xxi0 + xxi1);
}

#endif
