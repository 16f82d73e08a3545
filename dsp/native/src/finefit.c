/* Block data of the Gen2 reply fine fit (dsp.gen2.batch.fine_block_sums), compiled.
 *
 * Conventions: positions are float64 input-sample indices from each window's first sample;
 * chip positions are float64 chips from the reply start (chip j spans [j, j + 1)). Complex
 * numbers are interleaved float32 pairs (complex64) or float64 pairs (complex128). Every
 * operation is the numpy kernel's, in the same order and precision where numpy's order is
 * fixed (np.interp's formula, float32 block differences, numpy's pairwise float32 block sums);
 * the five per-frame float64 sums are sequential (numpy's pairwise/einsum order differs in the
 * last bits). Build with -ffp-contract=off: no fused multiply-adds.
 */
#include <math.h>
#include <stdint.h>

#ifndef SRC_HASH
#define SRC_HASH 0ULL
#endif

#define FINEFIT_ABI 1

int finefit_abi(void) { return FINEFIT_ABI; }
unsigned long long finefit_src_hash(void) { return SRC_HASH; }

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

/* numpy's pairwise sum of m >= 1 complex64 values a (interleaved float32): fewer than 4
 * sequentially; up to 64 in four interleaved partial sums combined as (p0 + p1) + (p2 + p3),
 * then the remainder sequentially; more: split at (m - m % 8) / 2 and recurse. */
static void pairwise_c64(const float *a, int64_t m, float *rr, float *ri)
{
    if (m < 4) {
        float sr = -0.0f, si = -0.0f;
        for (int64_t k = 0; k < m; k++) {
            sr += a[2 * k];
            si += a[2 * k + 1];
        }
        *rr = sr;
        *ri = si;
    } else if (m <= 64) {
        float p[8];
        int64_t k;
        for (k = 0; k < 8; k++)
            p[k] = a[k];
        for (k = 4; k < m - (m % 4); k += 4) {
            p[0] += a[2 * k];
            p[1] += a[2 * k + 1];
            p[2] += a[2 * k + 2];
            p[3] += a[2 * k + 3];
            p[4] += a[2 * k + 4];
            p[5] += a[2 * k + 5];
            p[6] += a[2 * k + 6];
            p[7] += a[2 * k + 7];
        }
        float sr = (p[0] + p[2]) + (p[4] + p[6]);
        float si = (p[1] + p[3]) + (p[5] + p[7]);
        for (; k < m; k++) {
            sr += a[2 * k];
            si += a[2 * k + 1];
        }
        *rr = sr;
        *ri = si;
    } else {
        int64_t m2 = (m - m % 8) / 2;
        float ar, ai, br, bi;
        pairwise_c64(a, m2, &ar, &ai);
        pairwise_c64(a + 2 * m2, m - m2, &br, &bi);
        *rr = ar + br;
        *ri = ai + bi;
    }
}

/* Checks every frame's indices before anything is written; returns 0, or 1 + the first bad
 * frame (the wrapper then leaves the frames to the numpy kernel). */
static int64_t check(int64_t R, int64_t N, int64_t Dk, const int64_t *rows, const int64_t *i0,
                     const int64_t *nbk, int64_t decim, int64_t nc, const int64_t *prows,
                     const int64_t *pns, int64_t W, const int64_t *lens)
{
    if (Dk < 1 || N < 0)
        return 1;
    for (int64_t r = 0; r < R; r++) {
        if (nbk[r] < 0 || nbk[r] > N)
            return r + 1;
        if (decim == 1) {
            int64_t w = rows[r];
            if (w < 0 || w >= W || prows[w] < 0 || pns[w] < 0 || prows[w] > nc - 1 - pns[w])
                return r + 1;
        } else {
            if (i0[r] < 0 || lens[r] < i0[r] || nbk[r] > (lens[r] - i0[r]) / Dk)
                return r + 1;
        }
    }
    return 0;
}

/* fine_block_sums for R frames of N blocks of Dk input samples (see dsp/native/finefit.py).
 *
 * Frame r: window rows[r], reply start start[r] and chip length ell[r] (input samples), nbk[r]
 * blocks from input sample i0[r]; cum: R x (K + 1) float64, the chip levels' cumulative sums.
 * decim == 1: block sums are differences of the primitive's cumulative sum c (nc complex64;
 * window w's row starts at prows[w], holds pns[w] + 1 entries and begins at input sample
 * plo[w]; W windows). decim > 1: direct sums of the frame's window addr[r] (complex64, lens[r]
 * samples). Outputs: wv, segs (R x N float64 / complex64), sw, sww, sxx (R float64), sx, sxw
 * (R complex128). Returns 0, or 1 + the first frame whose indices are out of range (nothing
 * written). */
int64_t finefit_block_sums(int64_t R, int64_t N, int64_t Dk, int64_t K, const int64_t *rows,
                           const double *start, const double *ell, const int64_t *i0,
                           const int64_t *nbk, const double *cum, int64_t decim, const float *c,
                           int64_t nc, const int64_t *prows, const int64_t *pns, const int64_t *plo,
                           int64_t W, const int64_t *addr, const int64_t *lens, double *wv,
                           float *segs, double *sw, double *sww, double *sx, double *sxw,
                           double *sxx)
{
    int64_t bad = check(R, N, Dk, rows, i0, nbk, decim, nc, prows, pns, W, lens);
    if (bad)
        return bad;
    for (int64_t r = 0; r < R; r++) {
        const double *f = cum + r * (K + 1);
        double *wr = wv + r * N;
        float *sr = segs + 2 * r * N;
        int64_t nb = nbk[r];
        /* model: mean chip level per block, from the chip primitive at the block edges */
        double sc = (double)Dk / ell[r];                   /* block length in chips */
        double p0 = -(start[r] - (double)i0[r]) / ell[r];  /* first block edge, chips */
        double inv = 1.0 / sc;
        double prev = interp_unit_grid(0.0 * sc + p0, f, K);
        double a_w = 0.0, a_ww = 0.0;
        int64_t n;
        for (n = 0; n < nb; n++) {
            double cur = interp_unit_grid((double)(n + 1) * sc + p0, f, K);
            double v = (cur - prev) * inv;
            wr[n] = v;
            a_w += v;
            a_ww += v * v;
            prev = cur;
        }
        for (; n < N; n++)
            wr[n] = 0.0;
        /* input: block sums */
        int64_t nbr;
        if (decim == 1) {
            int64_t w = rows[r];
            int64_t off = i0[r] - plo[w];
            if (off < 0)
                off = 0;
            if (off > pns[w])
                off = pns[w];
            int64_t a0 = prows[w] + off;
            nbr = (prows[w] + pns[w] - a0) / Dk;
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
            const float *x = (const float *)(intptr_t)addr[r] + 2 * i0[r];
            for (n = 0; n < nbr; n++) {
                float br, bi;
                pairwise_c64(x + 2 * n * Dk, Dk, &br, &bi);
                sr[2 * n] = 0.0f + br;           /* numpy's reduction starts from +0 */
                sr[2 * n + 1] = 0.0f + bi;
            }
        }
        for (n = nbr; n < N; n++)
            sr[2 * n] = sr[2 * n + 1] = 0.0f;
        /* the five sums, float64, over the frame's blocks */
        double xr = 0.0, xi = 0.0, xwr = 0.0, xwi = 0.0, xxr = 0.0, xxi = 0.0;
        for (n = 0; n < nb; n++) {
            double re = (double)sr[2 * n], im = (double)sr[2 * n + 1], v = wr[n];
            xr += re;
            xi += im;
            xwr += re * v;
            xwi += im * v;
            xxr += re * re;
            xxi += im * im;
        }
        sw[r] = a_w;
        sww[r] = a_ww;
        sx[2 * r] = xr;
        sx[2 * r + 1] = xi;
        sxw[2 * r] = xwr;
        sxw[2 * r + 1] = xwi;
        sxx[r] = xxr + xxi;
    }
    return 0;
}
