/* Batched reply-window primitives (dsp.gen2.batch.BatchPrimitive), compiled.
 *
 * Complex numbers are interleaved float32 pairs (numpy complex64). Positions are float64
 * input-sample indices from each window's first sample. Every operation is the numpy
 * kernel's, in the same order and precision, so the values are the numpy path's (build with
 * -ffp-contract=off: no fused multiply-adds).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#include "kernel_id.h"
#include "frame_timing.h"
#include "reply_frame.h"

#define PRIMITIVE_ABI 5

DEFINE_KERNEL_ID(primitive, PRIMITIVE_ABI)

/* 0 when every row q < R names a window (sel[q], or q) below W whose span lies inside the
 * nc entries of c, else -1 */
static int check_rows(int64_t nc, const int64_t *rows, const int64_t *ns, int64_t W, const int64_t *sel,
                      int64_t R)
{
    for (int64_t q = 0; q < R; q++) {
        int64_t w = sel ? sel[q] : q;
        if (w < 0 || w >= W || rows[w] < 0 || ns[w] < 0 || rows[w] + ns[w] + 2 > nc)
            return -1;
    }
    return 0;
}

/* Cumulative sums of W windows back to back (BatchPrimitive.__init__).
 *
 * Window w (complex64, addr[w]) contributes ns[w] decimated samples from input sample lo[w]:
 * y[k] = sum of x[lo + k*decim .. lo + (k+1)*decim - 1] (sequential float32 sums), and
 * c[rows[w] + 1 + k] = y[0] + ... + y[k] (sequential float32: numpy's cumsum). c[rows[w]] is
 * left as it is (the caller's zeros). Returns 0, or -1 (nothing written) when a window's span
 * runs past its length lens[w] or a row past c's nc entries. */
int primitive_build(const int64_t *addr, const int64_t *lens, int64_t W, int64_t decim, const int64_t *lo,
                    const int64_t *ns, const int64_t *rows, float *c, int64_t nc)
{
    if (decim < 1 || check_rows(nc, rows, ns, W, NULL, W))
        return -1;
    for (int64_t w = 0; w < W; w++)
        if (lo[w] < 0 || lo[w] + ns[w] * decim > lens[w])
            return -1;
    for (int64_t w = 0; w < W; w++) {
        const float *x = (const float *)(intptr_t)addr[w] + 2 * lo[w];
        float *o = c + 2 * (rows[w] + 1);
        float sr = 0.0f, si = 0.0f;
        int64_t n = ns[w];
        if (decim == 1) {
            for (int64_t k = 0; k < n; k++) {
                sr += x[2 * k];
                si += x[2 * k + 1];
                o[2 * k] = sr;
                o[2 * k + 1] = si;
            }
        } else {
            for (int64_t k = 0; k < n; k++) {
                const float *b = x + 2 * k * decim;
                float yr = b[0], yi = b[1];
                for (int64_t j = 1; j < decim; j++) {
                    yr += b[2 * j];
                    yi += b[2 * j + 1];
                }
                sr += yr;
                si += yi;
                o[2 * k] = sr;
                o[2 * k + 1] = si;
            }
        }
    }
    return 0;
}

/* Primitive at positions u (BatchPrimitive._value): R rows of P positions; row q belongs to
 * window sel[q] (sel NULL: row q is window q) of the W windows laid out in the nc entries of
 * c. Linear interpolation between the cumulative sums, clipped to the window's covered span;
 * NaN positions give NaN. out: R*P complex64. Returns 0, or -1 (nothing written) when a row
 * names no window or a window's span exceeds c. */
int primitive_value(const float *c, int64_t nc, const int64_t *rows, const int64_t *ns, const int64_t *lo,
                    int64_t W, int64_t decim, const double *u, int64_t R, int64_t P, const int64_t *sel,
                    float *out)
{
    if (check_rows(nc, rows, ns, W, sel, R))
        return -1;
    for (int64_t q = 0; q < R; q++) {
        int64_t w = sel ? sel[q] : q;
        const double *uq = u + q * P;
        float *oq = out + 2 * q * P;
        for (int64_t p = 0; p < P; p++)
            value_at(c, rows[w], ns[w], lo[w], decim, uq[p], oq + 2 * p);
    }
    return 0;
}

/* Early/late timing and BLF refit of W frames (dsp.gen2.batch._Frames.refine_timing).
 *
 * Frame q (window sel[q] of the primitive) has k chips chips[q*k ..] (template and decided
 * levels), reply start start[q] (input samples) and BLF blf[q] (Hz, chip length
 * rate / (2 blf)). Each of ``rounds`` passes correlates the zero-mean chips of the front and
 * back halves (kf = k / 2 chips and k - kf) with the primitive at their chip edges, on time
 * and +-delta (delta0 chip lengths, halved each pass), fits a parabola to each half's three
 * correlations (projected on its on-time phase) and moves the centre by the front offset and
 * the chip length by the front/back difference (scale clipped to +-10 %). mid (nullable,
 * (W, k + 2) complex64): the primitive at the on-time edges of the first pass (the caller's
 * cached chip edges). start and blf are updated in place. Returns 0, or -1 (nothing changed)
 * when a frame names no window, a window's span exceeds c's nc entries, or a scratch buffer
 * cannot be allocated.
 */
int primitive_refine_timing(const float *c, int64_t nc, const int64_t *rows, const int64_t *ns,
                            const int64_t *lo, int64_t n_windows, int64_t decim, const int64_t *sel, int64_t W,
                            int64_t k, const double *chips, double *start, double *blf, double rate,
                            int64_t rounds, double delta0, const float *mid)
{
    int64_t kf = k / 2, E = REFINE_EDGES(k);
    if (check_rows(nc, rows, ns, n_windows, sel, W))
        return -1;
    if (kf < 2 || k - kf < 2)
        return 0;
    float *wt = (float *)malloc(sizeof(float) * (size_t)E);
    double *r = (double *)malloc(sizeof(double) * (size_t)E);
    if (!wt || !r) {
        free(wt); free(r);
        return -1;
    }
    for (int64_t q = 0; q < W; q++) {
        int64_t w = sel ? sel[q] : q;
        refine_one(c, rows[w], ns[w], lo[w], decim, k, chips + q * k, start + q, blf + q, rate, rounds, delta0,
                   mid ? mid + 2 * q * E : NULL, wt, r);
    }
    free(wt); free(r);
    return 0;
}

/* reply.Primitive.value at the P positions u: out (P complex128). */
void primitive_value128(const double *c, const double *y, int64_t n, int64_t decim, const double *u, int64_t P,
                        double *out)
{
    for (int64_t p = 0; p < P; p++)
        value128_at(c, y, n, (double)decim, u[p], out + 2 * p);
}

/* The template correlation of reply._search: corr[f, t] = sum_e w[e] P(taus[t] + ells[f] idx[e])
 * over F chip lengths ells, T starts taus and E edges (idx chips, weights w), P the window's
 * reply.Primitive (complex128 c, y with n + 1 entries each). out: F*T complex128 (NaN where a
 * position is NaN). Each (f, t) sum runs over e in order, held in registers (the loops f, t,
 * e: no store per term). */
void primitive_template_corr128(const double *c, const double *y, int64_t n, int64_t decim, const double *taus,
                                int64_t T, const double *ells, int64_t F, const double *idx, const double *w,
                                int64_t E, double *out)
{
    double dn = (double)n, dd = (double)decim;
    for (int64_t f = 0; f < F; f++) {
        double *o = out + 2 * f * T;
        /* one (f, t) at a time, its terms summed over e in order in registers */
        for (int64_t t = 0; t < T; t++) {
            double sr = 0.0, si = 0.0;
            int nan_pos = 0;
            for (int64_t e = 0; e < E; e++) {
                double u = taus[t] + ells[f] * idx[e];
                double v = decim > 1 ? u / dd : u;
                if (v < 0.0) v = 0.0;
                if (v > dn) v = dn;
                if (u != u) {                       /* NaN position */
                    nan_pos = 1;
                    continue;
                }
                int64_t i = (int64_t)v;
                double fr = v - (double)i;
                sr += (c[2 * i] + fr * y[2 * i]) * w[e];
                si += (c[2 * i + 1] + fr * y[2 * i + 1]) * w[e];
            }
            o[2 * t] = nan_pos ? NAN : sr;
            o[2 * t + 1] = nan_pos ? NAN : si;
        }
    }
}

/* ---- one reply candidate (dsp.gen2.reply._Frame): see reply_frame.h */
int frame128_refit(const double *c, const double *y, int64_t n, int64_t decim, double start, double ell,
                   const double *chips, int64_t K, double *out)
{
    return rf_refit(c, y, n, decim, start, ell, chips, K, out);
}

int frame128_refine(const double *c, const double *y, int64_t n, int64_t decim, const double *chips, int64_t K,
                    double *start, double *blf, double rate, int64_t rounds)
{
    return rf_refine(c, y, n, decim, chips, K, start, blf, rate, rounds);
}

int frame128_half_stats(const double *c, const double *y, int64_t n, int64_t decim, double start, double ell,
                        int64_t kt, int64_t m, int64_t n_bits, const double *q, double dr, double di, double hr,
                        double hi, double *a, double *b)
{
    return rf_half_stats(c, y, n, decim, start, ell, kt, m, n_bits, q, dr, di, hr, hi, a, b, NULL);
}
