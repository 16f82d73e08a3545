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

#include "frame_timing.h"

#ifndef SRC_HASH
#define SRC_HASH 0ULL
#endif

#define PRIMITIVE_ABI 5

int primitive_abi(void) { return PRIMITIVE_ABI; }
unsigned long long primitive_src_hash(void) { return SRC_HASH; }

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

/* dsp.gen2.reply.Primitive.value of one window (complex128 cumulative sums c[0..n] and
 * block sums y[0..n], decimation decim) at position u: c[i] + (v - i) y[i], v = u / decim
 * clipped to [0, n], i = floor(v). out: one complex128. */
static inline void value128_at(const double *c, const double *y, int64_t n, double decim, double u, double *out)
{
    double v = u / decim;
    if (v < 0.0) v = 0.0;
    if (v > (double)n) v = (double)n;
    if (isnan(u)) {
        out[0] = out[1] = NAN;
        return;
    }
    int64_t i = (int64_t)v;
    double f = v - (double)i;
    out[0] = c[2 * i] + f * y[2 * i];
    out[1] = c[2 * i + 1] + f * y[2 * i + 1];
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
 * reply.Primitive (complex128 c, y with n + 1 entries each). out: F*T complex128. Each sum runs
 * over e in order (loops f, e, t: the same terms and additions as one (f, t) at a time). */
void primitive_template_corr128(const double *c, const double *y, int64_t n, int64_t decim, const double *taus,
                                int64_t T, const double *ells, int64_t F, const double *idx, const double *w,
                                int64_t E, double *out)
{
    double dn = (double)n, dd = (double)decim;
    for (int64_t f = 0; f < F; f++) {
        double *o = out + 2 * f * T;
        for (int64_t t = 0; t < T; t++)
            o[2 * t] = o[2 * t + 1] = 0.0;
        for (int64_t e = 0; e < E; e++) {
            double off = ells[f] * idx[e], we = w[e];
            for (int64_t t = 0; t < T; t++) {
                double u = taus[t] + off;
                double v = decim > 1 ? u / dd : u;
                if (v < 0.0) v = 0.0;
                if (v > dn) v = dn;
                if (u != u) {                       /* NaN position */
                    o[2 * t] = o[2 * t + 1] = NAN;
                    continue;
                }
                int64_t i = (int64_t)v;
                double fr = v - (double)i;
                o[2 * t] += (c[2 * i] + fr * y[2 * i]) * we;
                o[2 * t + 1] += (c[2 * i + 1] + fr * y[2 * i + 1]) * we;
            }
        }
    }
}

/* ---- one reply candidate (dsp.gen2.reply._Frame) on an unmasked reply.Primitive ---- */

/* chip integrals z[j] = P(e[j+1]) - P(e[j]), e[j] = start + ell (k0 + j), j = 0 .. k - 1 */
static void chip_z128(const double *c, const double *y, int64_t n, double decim, double start, double ell,
                      int64_t k0, int64_t k, double *z)
{
    double prev[2], cur[2];
    value128_at(c, y, n, decim, start + ell * (double)k0, prev);
    for (int64_t j = 0; j < k; j++) {
        value128_at(c, y, n, decim, start + ell * (double)(k0 + j + 1), cur);
        z[2 * j] = cur[0] - prev[0];
        z[2 * j + 1] = cur[1] - prev[1];
        prev[0] = cur[0];
        prev[1] = cur[1];
    }
}

/* _Frame.refit_channel (channel_fit.fit_channel, scalar ell): LS fit of z_k = ell (d + h c_k)
 * over the K chips from the frame start. out: h (re, im), d (re, im), residual variance per
 * chip integral. Returns 0, -1 (K < 2) or -2 (no scratch memory). */
int frame128_refit(const double *c, const double *y, int64_t n, int64_t decim, double start, double ell,
                   const double *chips, int64_t K, double *out)
{
    if (K < 2)
        return -1;
    double *z = (double *)malloc(sizeof(double) * 2 * (size_t)K);
    if (!z)
        return -2;
    chip_z128(c, y, n, (double)decim, start, ell, 0, K, z);
    double cm = 0.0;
    for (int64_t j = 0; j < K; j++) cm += chips[j];
    cm /= (double)K;
    double den = 0.0, szr = 0.0, szi = 0.0, sr = 0.0, si = 0.0;
    for (int64_t j = 0; j < K; j++) {
        double cc = chips[j] - cm;
        den += cc * cc;
        sr += cc * z[2 * j];
        si += cc * z[2 * j + 1];
        szr += z[2 * j];
        szi += z[2 * j + 1];
    }
    double hr, hi, dr, di;
    if (den <= 0) {
        hr = hi = 0.0;
        dr = szr / (double)K / ell;
        di = szi / (double)K / ell;
    } else {
        hr = sr / (ell * den);
        hi = si / (ell * den);
        dr = szr / (double)K / ell - hr * cm;
        di = szi / (double)K / ell - hi * cm;
    }
    double rss = 0.0;
    for (int64_t j = 0; j < K; j++) {
        double mr = ell * (dr + hr * chips[j]), mi = ell * (di + hi * chips[j]);
        double rr = z[2 * j] - mr, ri = z[2 * j + 1] - mi;
        rss += rr * rr + ri * ri;
    }
    free(z);
    out[0] = hr; out[1] = hi; out[2] = dr; out[3] = di;
    out[4] = rss / (double)(K - 2 > 1 ? K - 2 : 1);
    return 0;
}

/* _Frame.refine_timing: ``rounds`` early/on/late passes (delta ell/3, halved each pass) on
 * the front and back halves of the K chips (each mean-removed); updates start (input
 * samples) and blf (Hz) in place. Returns 0, or -2 without scratch memory. */
int frame128_refine(const double *c, const double *y, int64_t n, int64_t decim, const double *chips, int64_t K,
                    double *start, double *blf, double rate, int64_t rounds)
{
    int64_t kf = K / 2, E = K + 2, ne = kf + 1;
    if (kf < 2 || K - kf < 2)
        return 0;
    double *wt = (double *)malloc(sizeof(double) * 2 * (size_t)E);
    if (!wt)
        return -2;
    double *r = wt + E;
    for (int h = 0; h < 2; h++) {
        int64_t a0 = h ? kf : 0, m = h ? K - kf : kf;
        double *o = wt + (h ? ne : 0);
        double mean = 0.0;
        for (int64_t j = 0; j < m; j++) mean += chips[a0 + j];
        mean /= (double)m;
        o[0] = -(chips[a0] - mean);
        for (int64_t j = 0; j + 1 < m; j++)
            o[j + 1] = (chips[a0 + j] - mean) - (chips[a0 + j + 1] - mean);
        o[m] = chips[a0 + m - 1] - mean;
    }
    for (int64_t e = 0; e < E; e++)
        r[e] = (double)(e < ne ? e : kf + (e - ne)) - (double)K / 2.0;
    double r_f = (double)kf / 2.0 - (double)K / 2.0;
    double r_b = (double)kf + (double)(K - kf) / 2.0 - (double)K / 2.0;
    double ell = rate / (2.0 * *blf);
    double centre = *start + ell * (double)K / 2.0;
    double delta = ell / 3.0;
    for (int64_t rnd = 0; rnd < rounds; rnd++) {
        double C[3][2][2];
        for (int i = 0; i < 3; i++) {
            double acc[2][2] = {{0.0, 0.0}, {0.0, 0.0}};
            for (int64_t e = 0; e < E; e++) {
                if (wt[e] == 0.0)
                    continue;                 /* reply._edge_weights keeps the nonzero weights only */
                double v[2];
                value128_at(c, y, n, (double)decim, centre + ell * r[e] + delta * (double)(i - 1), v);
                int h = e >= ne;
                acc[h][0] += v[0] * wt[e];
                acc[h][1] += v[1] * wt[e];
            }
            for (int h = 0; h < 2; h++) {
                C[i][h][0] = acc[h][0];
                C[i][h][1] = acc[h][1];
            }
        }
        double tau[2];
        for (int h = 0; h < 2; h++) {
            double mag = hypot(C[1][h][0], C[1][h][1]);
            if (mag < 1e-300) mag = 1e-300;
            double rr = C[1][h][0] / mag, ri = C[1][h][1] / mag;
            double cm[3];
            for (int i = 0; i < 3; i++)
                cm[i] = C[i][h][0] * rr - C[i][h][1] * (-ri);
            double cmin = cm[0] < cm[2] ? cm[0] : cm[2];
            if (isnan(cm[0]) || isnan(cm[2])) cmin = NAN;
            double den = 2.0 * (cm[1] - cmin);
            double t = den > 0 ? delta * (cm[2] - cm[0]) / den : 0.0;
            if (t < -delta) t = -delta;
            if (t > delta) t = delta;
            tau[h] = t;
        }
        double sc = 1.0 + (tau[1] - tau[0]) / (ell * (r_b - r_f));
        if (sc < 0.9) sc = 0.9;
        if (sc > 1.1) sc = 1.1;
        centre = centre + tau[0] - (sc - 1.0) * ell * r_f;
        ell = ell * sc;
        delta /= 2.0;
    }
    *blf = rate / (2.0 * ell);
    *start = centre - ell * (double)K / 2.0;
    free(wt);
    return 0;
}

/* _Frame.half_stats: the Viterbi inputs of the first n_bits data bits. The chip integrals from
 * template chip kt (2 m n_bits of them, DC ell d removed) summed per half-symbol with the
 * pattern q (m values) and projected on conj(h): a[i] (first half of bit i), b[i] (second). */
int frame128_half_stats(const double *c, const double *y, int64_t n, int64_t decim, double start, double ell,
                        int64_t kt, int64_t m, int64_t n_bits, const double *q, double dr, double di, double hr,
                        double hi, double *a, double *b)
{
    int64_t k = 2 * m * n_bits;
    double *z = (double *)malloc(sizeof(double) * 2 * (size_t)(k > 0 ? k : 1));
    if (!z)
        return -2;
    chip_z128(c, y, n, (double)decim, start, ell, kt, k, z);
    for (int64_t hsi = 0; hsi < 2 * n_bits; hsi++) {
        double sr = 0.0, si = 0.0;
        for (int64_t j = 0; j < m; j++) {
            int64_t idx = hsi * m + j;
            double zr = z[2 * idx] - ell * dr, zi = z[2 * idx + 1] - ell * di;
            sr += zr * q[j];
            si += zi * q[j];
        }
        double v = sr * hr - si * (-hi);          /* real part of hs conj(h) */
        if (hsi % 2) b[hsi / 2] = v; else a[hsi / 2] = v;
    }
    free(z);
    return 0;
}
