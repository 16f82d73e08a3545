/* Shared by primitive.c and candidate.c: one reply candidate (dsp.gen2.reply._Frame) on an
 * unmasked reply.Primitive (complex128 cumulative sums c and block sums y, n + 1 entries
 * each, boxcar decimation decim; positions in input samples). Static functions only; build
 * with -ffp-contract=off (the formulas are the numpy code's, operation by operation).
 */
#ifndef REPLY_FRAME_H
#define REPLY_FRAME_H

#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#include "early_late.h"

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

/* channel_fit.fit_channel: least-squares fit of z_j = scale (d + h w_j), j < K (z complex
 * interleaved, w real; cm: the mean of w as the caller's numpy code computes it). out: h (re,
 * im), d (re, im), the residual variance rss / max(K - 2, 1); h = 0 when w is constant. */
static void fit_channel_ls(const double *w, const double *z, int64_t K, double cm, double scale, double *out)
{
    double den = 0.0, szr = 0.0, szi = 0.0, sr = 0.0, si = 0.0;
    for (int64_t j = 0; j < K; j++) {
        double cc = w[j] - cm;
        den += cc * cc;
        sr += cc * z[2 * j];
        si += cc * z[2 * j + 1];
        szr += z[2 * j];
        szi += z[2 * j + 1];
    }
    double hr, hi, dr, di;
    if (den <= 0) {
        hr = hi = 0.0;
        dr = szr / (double)K / scale;
        di = szi / (double)K / scale;
    } else {
        hr = sr / (scale * den);
        hi = si / (scale * den);
        dr = szr / (double)K / scale - hr * cm;
        di = szi / (double)K / scale - hi * cm;
    }
    double rss = 0.0;
    for (int64_t j = 0; j < K; j++) {
        double mr = scale * (dr + hr * w[j]), mi = scale * (di + hi * w[j]);
        double rr = z[2 * j] - mr, ri = z[2 * j + 1] - mi;
        rss += rr * rr + ri * ri;
    }
    out[0] = hr; out[1] = hi; out[2] = dr; out[3] = di;
    out[4] = rss / (double)(K - 2 > 1 ? K - 2 : 1);
}

/* _Frame.refit_channel (channel_fit.fit_channel, scalar ell): LS fit of z_k = ell (d + h c_k)
 * over the K chips from the frame start. out: h (re, im), d (re, im), residual variance per
 * chip integral. Returns 0, -1 (K < 2) or -2 (no scratch memory). */
static int rf_refit(const double *c, const double *y, int64_t n, int64_t decim, double start, double ell,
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
    fit_channel_ls(chips, z, K, cm, ell, out);
    free(z);
    return 0;
}

/* _Frame.refine_timing: ``rounds`` early/on/late passes (delta ell/3, halved each pass) on
 * the front and back halves of the K chips (each mean-removed); updates start (input
 * samples) and blf (Hz) in place. Returns 0, or -2 without scratch memory. */
static int rf_refine(const double *c, const double *y, int64_t n, int64_t decim, const double *chips, int64_t K,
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
        early_late_update((const double (*)[2][2])C, r_f, r_b, &centre, &ell, &delta);
    }
    *blf = rate / (2.0 * ell);
    *start = centre - ell * (double)K / 2.0;
    free(wt);
    return 0;
}

/* _Frame.half_stats: the Viterbi inputs of the first n_bits data bits. The chip integrals from
 * template chip kt (2 m n_bits of them, DC ell d removed; a masked window: L[j] d, L the chips'
 * usable lengths, else NULL) summed per half-symbol with the pattern q (m values) and
 * projected on conj(h): a[i] (first half of bit i), b[i] (second). */
static int rf_half_stats(const double *c, const double *y, int64_t n, int64_t decim, double start, double ell,
                        int64_t kt, int64_t m, int64_t n_bits, const double *q, double dr, double di, double hr,
                        double hi, double *a, double *b, const double *L)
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
            double lk = L ? L[idx] : ell;
            double zr = z[2 * idx] - lk * dr, zi = z[2 * idx + 1] - lk * di;
            sr += zr * q[j];
            si += zi * q[j];
        }
        double v = sr * hr - si * (-hi);          /* real part of hs conj(h) */
        if (hsi % 2) b[hsi / 2] = v; else a[hsi / 2] = v;
    }
    free(z);
    return 0;
}

#endif
