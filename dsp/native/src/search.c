/* Reply presence search, coarse to fine (dsp.gen2.batch._locate), compiled.
 *
 * For every window: the zero-sum template statistic |sum_e w_e P(u_e)|^2 / (ec s2c ell) over
 * the template's chip edges u_e (P the window's cumulative sum), located coarse to fine:
 *   1. coarse: Fc BLFs x Tc centres every D samples, taps at the nearest sample;
 *   2. the K strongest distinct coarse peaks (suppressing +-sup_f BLFs x +-sup_t centres
 *      around each), of which those >= thr_ref and >= half the strongest are refined through
 *      local grids (nearest taps) ...
 *   3. ... and the exact statistic (interpolated primitive, complex128 sums) on a small grid
 *      (3 x 3; a wider BLF span below batch.EXACT_LOW_SPC samples per chip);
 *      the window keeps its strongest candidate (the first one on ties).
 * Positions are template centres in input samples; a window's search segment is its samples
 * a[w] .. a[w] + L - 1 (zeros outside the window) and P is its float32 cumulative sum.
 * Arithmetic mirrors the numpy kernel operation by operation (float32 where it is float32),
 * so only the order of the float32 tap sums differs (numpy's matmul).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#include "kernel_id.h"

#define SEARCH_ABI 2
#define MAX_PEAKS 8

DEFINE_KERNEL_ID(search, SEARCH_ABI)

/* the segment's cumulative sum: c[0] = 0, c[k + 1] = c[k] + x[a + k] (0 outside [0, len)) */
static void segment_cumsum(const float *x, int64_t len, int64_t a, int64_t L, float *c)
{
    float sr = 0.0f, si = 0.0f;
    c[0] = c[1] = 0.0f;
    for (int64_t k = 0; k < L; k++) {
        int64_t i = a + k;
        if (i >= 0 && i < len) {
            sr += x[2 * i];
            si += x[2 * i + 1];
        }
        c[2 * (k + 1)] = sr;
        c[2 * (k + 1) + 1] = si;
    }
}

/* statistic at integer taps pos0 + off[e] (clipped to [0, L]) of the cumulative sum c */
static double tap_stat(const float *c, int64_t L, int64_t pos0, const int64_t *off, const double *w,
                       int64_t E, double den)
{
    float cr = 0.0f, ci = 0.0f;
    for (int64_t e = 0; e < E; e++) {
        int64_t p = pos0 + off[e];
        if (p < 0) p = 0;
        if (p > L) p = L;
        float we = (float)w[e];
        cr += c[2 * p] * we;
        ci += c[2 * p + 1] * we;
    }
    return (double)(cr * cr + ci * ci) / den;
}

/* tap_stat at the four centres pos0 + j D (j = 0..3), every tap inside [0, L] (the caller
 * checks): the same float32 sums in the same order per centre, four chains interleaved
 * (the edge loop is latency-bound on one chain). wf: the weights as float32. */
static void tap_stat4(const float *c, int64_t pos0, int64_t D, const int64_t *off, const float *wf, int64_t E,
                      double den, double *out)
{
    float r0 = 0.0f, i0 = 0.0f, r1 = 0.0f, i1 = 0.0f, r2 = 0.0f, i2 = 0.0f, r3 = 0.0f, i3 = 0.0f;
    const float *c0 = c + 2 * pos0, *c1 = c0 + 2 * D, *c2 = c1 + 2 * D, *c3 = c2 + 2 * D;
    for (int64_t e = 0; e < E; e++) {
        int64_t o = 2 * off[e];
        float we = wf[e];
        r0 += c0[o] * we;
        i0 += c0[o + 1] * we;
        r1 += c1[o] * we;
        i1 += c1[o + 1] * we;
        r2 += c2[o] * we;
        i2 += c2[o + 1] * we;
        r3 += c3[o] * we;
        i3 += c3[o + 1] * we;
    }
    out[0] = (double)(r0 * r0 + i0 * i0) / den;
    out[1] = (double)(r1 * r1 + i1 * i1) / den;
    out[2] = (double)(r2 * r2 + i2 * i2) / den;
    out[3] = (double)(r3 * r3 + i3 * i3) / den;
}

/*
 * Inputs per window w (W of them): addr/lens (complex64 window), a (segment start), u_lo/u_hi
 * (start search range), s2c (noise variance per sample of a chip integral), bn (nominal BLF,
 * Hz), thr_ref (refine threshold).
 * Shared: rate (S/s), half (template chips / 2), ec (sum of squared zero-mean chips), E edge
 * offsets rel_e (chips from the centre) and weights w; coarse grid: Fc BLFs (k_fe (Fc, E)
 * segment taps incl. H D, ell_c (Fc) chip lengths, rel_c (Fc) relative BLF offsets), Tc
 * centres from segment sample H D every D; K peaks, sup_f, sup_t; local stages: n_st stages,
 * stage s with st_n[s] centre offsets (st_dts, concatenated) and 5 BLF offsets st_drs[5 s ..];
 * exact stage BLF step step_f, its grid n_r3 BLF offsets r3 (in steps) x n_d3 centre offsets d3
 * (samples).
 * Outputs: top0 (coarse peak), top1 (exact peak, NaN where not refined), start (reply start,
 * input samples), blf (Hz); NaN start/blf where not refined. Returns 0, or -1 on a bad size or
 * allocation failure (outputs then undefined).
 */
int search_locate(const int64_t *addr, const int64_t *lens, int64_t W, const int64_t *a, int64_t L,
                  int64_t D, int64_t H, int64_t Tc, const double *u_lo, const double *u_hi,
                  const double *s2c, const double *bn, const double *thr_ref,
                  double rate, double half, double ec, int64_t E, const double *rel_e, const double *w,
                  int64_t Fc, const int64_t *k_fe, const double *ell_c, const double *rel_c,
                  int64_t K, int64_t sup_f, int64_t sup_t,
                  int64_t n_st, const int64_t *st_n, const int64_t *st_dts, const double *st_drs,
                  double step_f, int64_t n_r3, const double *r3, int64_t n_d3, const double *d3,
                  double *top0, double *top1, double *start, double *blf)
{
    if (W < 0 || L < 1 || D < 1 || Tc < 1 || E < 1 || Fc < 1 || K < 1 || K > MAX_PEAKS || n_st < 0 || n_r3 < 1 ||
        n_d3 < 1)
        return -1;
    float *c = (float *)malloc(sizeof(float) * 2 * (size_t)(L + 1));
    double *s = (double *)malloc(sizeof(double) * (size_t)(Fc * Tc));
    int64_t *off = (int64_t *)malloc(sizeof(int64_t) * (size_t)(5 * E));
    float *wf = (float *)malloc(sizeof(float) * (size_t)E);
    int64_t *kspan = (int64_t *)malloc(sizeof(int64_t) * 2 * (size_t)Fc);
    if (!c || !s || !off || !wf || !kspan) {
        free(c); free(s); free(off); free(wf); free(kspan);
        return -1;
    }
    for (int64_t e = 0; e < E; e++)
        wf[e] = (float)w[e];
    /* smallest and largest coarse tap of each BLF (shared by every window) */
    for (int64_t f = 0; f < Fc; f++) {
        const int64_t *kf = k_fe + f * E;
        int64_t lo = kf[0], hi = kf[0];
        for (int64_t e = 1; e < E; e++) {
            if (kf[e] < lo) lo = kf[e];
            if (kf[e] > hi) hi = kf[e];
        }
        kspan[2 * f] = lo;
        kspan[2 * f + 1] = hi;
    }
    for (int64_t wi = 0; wi < W; wi++) {
        const float *x = (const float *)(intptr_t)addr[wi];
        segment_cumsum(x, lens[wi], a[wi], L, c);
        top1[wi] = start[wi] = blf[wi] = NAN;
        /* ---- 1. coarse */
        double lo_ok = u_lo[wi] - (double)D / 2.0, hi_ok = u_hi[wi] + (double)D / 2.0;
        double sw = ec * s2c[wi];
        for (int64_t f = 0; f < Fc; f++) {
            double den = sw * ell_c[f];
            const int64_t *kf = k_fe + f * E;
            int64_t kmin = kspan[2 * f], kmax = kspan[2 * f + 1];
            double *sf = s + f * Tc, hl = half * ell_c[f];
            /* the template start of centre t in the search range (monotone in t: an interval) */
#define COARSE_OK(t) ((double)(a[wi] + (H + (t)) * D) - hl >= lo_ok && (double)(a[wi] + (H + (t)) * D) - hl <= hi_ok)
            for (int64_t t = 0; t < Tc;) {
                if (!COARSE_OK(t)) {
                    sf[t++] = -INFINITY;
                } else if (kmin >= 0 && t + 3 < Tc && (t + 3) * D + kmax <= L && COARSE_OK(t + 3)) {
                    /* four centres at once: all in the search range and every tap inside
                     * the segment (no clipping) */
                    tap_stat4(c, t * D, D, kf, wf, E, den, sf + t);
                    t += 4;
                } else {
                    sf[t] = tap_stat(c, L, t * D, kf, w, E, den);
                    t++;
                }
            }
#undef COARSE_OK
        }
        double ctop[MAX_PEAKS];
        int64_t fb[MAX_PEAKS], tb[MAX_PEAKS];
        for (int64_t q = 0; q < K; q++) {
            int64_t k = 0;
            double m = s[0];
            for (int64_t i = 1; i < Fc * Tc; i++)
                if (s[i] > m || (isnan(s[i]) && !isnan(m))) { m = s[i]; k = i; }
            ctop[q] = m;
            fb[q] = k / Tc;
            tb[q] = k % Tc;
            if (q + 1 < K) {
                for (int64_t f = fb[q] - sup_f; f <= fb[q] + sup_f; f++) {
                    if (f < 0 || f >= Fc) continue;
                    for (int64_t t = tb[q] - sup_t; t <= tb[q] + sup_t; t++)
                        if (t >= 0 && t < Tc) s[f * Tc + t] = -INFINITY;
                }
            }
        }
        top0[wi] = ctop[0];
        /* ---- 2. local grids and 3. the exact statistic, per candidate peak */
        double best = NAN;
        for (int64_t q = 0; q < K; q++) {
            if (!(ctop[q] >= thr_ref[wi] && ctop[q] >= 0.5 * ctop[0]))
                continue;
            int64_t ctr = (H + tb[q]) * D;
            double rel = rel_c[fb[q]];
            const int64_t *dts = st_dts;
            for (int64_t g = 0; g < n_st; g++) {
                int64_t nt = st_n[g];
                const double *drs = st_drs + 5 * g;
                double bm = 0.0, rel_b = rel;
                int64_t dt_b = 0, first = 1;
                for (int64_t fi = 0; fi < 5; fi++) {
                    double rr = rel + drs[fi];
                    double el = rate / (2.0 * bn[wi] * (1.0 + rr));
                    for (int64_t e = 0; e < E; e++)
                        off[e] = (int64_t)rint(el * rel_e[e]);
                    double den = sw * el;
                    for (int64_t ti = 0; ti < nt; ti++) {
                        double v = tap_stat(c, L, ctr + dts[ti], off, w, E, den);
                        if (first || v > bm || (isnan(v) && !isnan(bm))) {
                            bm = v; rel_b = rr; dt_b = dts[ti]; first = 0;
                        }
                    }
                }
                rel = rel_b;
                ctr += dt_b;
                dts += nt;
            }
            /* exact: the r3 x d3 grid, interpolated primitive, complex128 sums */
            double sk = 0.0, bl_k = 0.0, st_k = 0.0;
            int first = 1;
            for (int64_t fi = 0; fi < n_r3; fi++) {
                double rr = rel + step_f * r3[fi];
                double bl3 = bn[wi] * (1.0 + rr);
                double el = rate / (2.0 * bl3);
                double den = sw * el;
                for (int64_t ti = 0; ti < n_d3; ti++) {
                    double cpos = (double)(a[wi] + ctr) + d3[ti];
                    double cr = 0.0, ci = 0.0;
                    for (int64_t e = 0; e < E; e++) {
                        double v = (cpos + el * rel_e[e]) - (double)a[wi];
                        if (v < 0.0) v = 0.0;
                        if (v > (double)L) v = (double)L;
                        int64_t i = (int64_t)v;
                        if (i > L - 1) i = L - 1;
                        float fr = (float)(v - (double)i);
                        const float *c0 = c + 2 * i;
                        float pr = (c0[2] - c0[0]) * fr + c0[0];
                        float pi = (c0[3] - c0[1]) * fr + c0[1];
                        cr += (double)pr * w[e];
                        ci += (double)pi * w[e];
                    }
                    double v = (cr * cr + ci * ci) / den;
                    if (first || v > sk || (isnan(v) && !isnan(sk))) {
                        sk = v; bl_k = bl3; st_k = cpos - half * el; first = 0;
                    }
                }
            }
            if (isnan(best) || sk > best) {
                best = sk;
                top1[wi] = sk;
                blf[wi] = bl_k;
                start[wi] = st_k;
            }
        }
    }
    free(c); free(s); free(off); free(wf); free(kspan);
    return 0;
}
