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
#include <stddef.h>
#include <stdint.h>

#include "kernel_id.h"
#include "finefit_core.h"

#define FINEFIT_ABI 1

DEFINE_KERNEL_ID(finefit, FINEFIT_ABI)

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
 * samples). Outputs: wv, segs (R x N float64 / complex64); sums (3 x R float64: rows sw, sww,
 * sxx); csums (2 x R complex128: rows sx, sxw). Returns 0, or 1 + the first frame whose indices are out of range (nothing
 * written). */
int64_t finefit_block_sums(int64_t R, int64_t N, int64_t Dk, int64_t K, const int64_t *rows,
                           const double *start, const double *ell, const int64_t *i0,
                           const int64_t *nbk, const double *cum, int64_t decim, const float *c,
                           int64_t nc, const int64_t *prows, const int64_t *pns, const int64_t *plo,
                           int64_t W, const int64_t *addr, const int64_t *lens, double *wv,
                           float *segs, double *sums, double *csums)
{
    double *sw = sums, *sww = sums + R, *sxx = sums + 2 * R;
    double *sx = csums, *sxw = csums + 2 * R;
    int64_t bad = check(R, N, Dk, rows, i0, nbk, decim, nc, prows, pns, W, lens);
    if (bad)
        return bad;
    for (int64_t r = 0; r < R; r++) {
        double *wr = wv + r * N;
        float *sr = segs + 2 * r * N;
        int64_t w = rows[r];
        const float *x = decim == 1 ? NULL : (const float *)(intptr_t)addr[r];
        FineSums s;
        finefit_frame(cum + r * (K + 1), K, start[r], ell[r], i0[r], nbk[r], Dk, decim, c,
                      decim == 1 ? prows[w] : 0, decim == 1 ? pns[w] : 0, decim == 1 ? plo[w] : 0, x, wr, sr, &s);
        for (int64_t n = nbk[r]; n < N; n++) {
            wr[n] = 0.0;
            sr[2 * n] = sr[2 * n + 1] = 0.0f;
        }
        sw[r] = s.sw;
        sww[r] = s.sww;
        sx[2 * r] = s.sxr;
        sx[2 * r + 1] = s.sxi;
        sxw[2 * r] = s.sxwr;
        sxw[2 * r + 1] = s.sxwi;
        sxx[r] = s.sxx;
    }
    return 0;
}
