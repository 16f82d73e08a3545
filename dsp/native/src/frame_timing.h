/* Shared by primitive.c and frames.c: the batched primitive's value at one position and the
 * early/late timing refit of one frame (dsp.gen2.batch.BatchPrimitive._value and
 * _Frames.refine_timing's per-frame body). Static functions only (each kernel includes its
 * own copy); build with -ffp-contract=off so the float operations are numpy's.
 *
 * Primitive layout: complex64 cumulative sums back to back, a window's row starts at flat
 * entry r and holds n + 1 entries from input sample lo (decimation decim). Positions are
 * float64 input-sample indices from the window's first sample.
 */
#ifndef FRAME_TIMING_H
#define FRAME_TIMING_H

#include <math.h>
#include <stdint.h>

#include "early_late.h"

/* the primitive of window (r, n, lo) at position u: linear interpolation between the
 * cumulative sums, clipped to the row's span; NaN for a NaN position. out: one complex64 */
static inline void value_at(const float *c, int64_t r, int64_t n, int64_t lo, int64_t decim, double u,
                            float *out)
{
    double v;
    if (decim > 1) {
        v = (u - (double)lo) / (double)decim;
        if (v > (double)n) v = (double)n;
        if (v < 0.0) v = 0.0;
        v += (double)r;
    } else {
        v = u + (double)(r - lo);
        if (v > (double)(r + n)) v = (double)(r + n);
        if (v < (double)r) v = (double)r;
    }
    if (isnan(u)) {
        out[0] = out[1] = NAN;
        return;
    }
    int64_t i = (int64_t)v;
    float f = (float)(v - (double)i);
    const float *c0 = c + 2 * i;
    out[0] = (c0[2] - c0[0]) * f + c0[0];
    out[1] = (c0[3] - c0[1]) * f + c0[1];
}

/* Scratch entries refine_one needs for k chips: wt (k + 2 floats) and r (k + 2 doubles). */
#define REFINE_EDGES(k) ((k) + 2)

/* Early/late timing and BLF refit of one frame of k chips (kf = k / 2 front, k - kf back;
 * caller checks kf >= 2 and k - kf >= 2) on window (r0, n, lo) of the primitive: ``rounds``
 * passes with offsets delta0 chip lengths, halved each pass (see primitive_refine_timing in
 * primitive.c for the estimator). cq: the k chips (float64); mid: NULL, or the primitive at
 * the first pass's on-time edges (k + 2 complex64: edges 0..kf, then kf..k); wt, rr:
 * scratch of REFINE_EDGES(k) entries. start (input samples) and blf (Hz) updated in place. */
static void refine_one(const float *c, int64_t r0, int64_t n, int64_t lo, int64_t decim, int64_t k,
                       const double *cq, double *start, double *blf, double rate, int64_t rounds, double delta0,
                       const float *mid, float *wt, double *r)
{
    int64_t kf = k / 2, E = k + 2, ne = kf + 1;
    for (int64_t e = 0; e < E; e++)
        r[e] = (double)(e < ne ? e : kf + (e - ne)) - (double)k / 2.0;
    double r_f = (double)kf / 2.0 - (double)k / 2.0;
    double r_b = (double)kf + (double)(k - kf) / 2.0 - (double)k / 2.0;
    /* edge weights of the zero-mean halves: -c0, c_j - c_{j+1}, c_last (float32) */
    for (int h = 0; h < 2; h++) {
        int64_t a0 = h ? kf : 0, nh = h ? k - kf : kf;
        float *o = wt + (h ? ne : 0);
        double m = 0.0;
        for (int64_t j = 0; j < nh; j++)
            m += cq[a0 + j];
        m /= (double)nh;
        o[0] = (float)(-(cq[a0] - m));
        for (int64_t j = 0; j + 1 < nh; j++)
            o[j + 1] = (float)((cq[a0 + j] - m) - (cq[a0 + j + 1] - m));
        o[nh] = (float)(cq[a0 + nh - 1] - m);
    }
    double ell = rate / (2.0 * *blf);
    double centre = *start + ell * (double)k / 2.0;
    double delta = ell * delta0;
    for (int64_t rnd = 0; rnd < rounds; rnd++) {
        double C[3][2][2];              /* [offset][half][re, im] */
        for (int i = 0; i < 3; i++) {
            float acc[2][2] = {{0.0f, 0.0f}, {0.0f, 0.0f}};
            double off = (double)(i - 1);
            for (int64_t e = 0; e < E; e++) {
                float v[2];
                if (rnd == 0 && mid && i == 1) {
                    v[0] = mid[2 * e];
                    v[1] = mid[2 * e + 1];
                } else {
                    double u = centre + ell * r[e] + delta * off;
                    value_at(c, r0, n, lo, decim, u, v);
                }
                int h = e >= ne;
                acc[h][0] += v[0] * wt[e];
                acc[h][1] += v[1] * wt[e];
            }
            for (int h = 0; h < 2; h++) {
                C[i][h][0] = (double)acc[h][0];
                C[i][h][1] = (double)acc[h][1];
            }
        }
        early_late_update((const double (*)[2][2])C, r_f, r_b, &centre, &ell, &delta);
    }
    *blf = rate / (2.0 * ell);
    *start = centre - ell * (double)k / 2.0;
}

#endif
