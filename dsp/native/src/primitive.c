/* Batched reply-window primitives (dsp.gen2.batch.BatchPrimitive), compiled.
 *
 * Complex numbers are interleaved float32 pairs (numpy complex64). Positions are float64
 * input-sample indices from each window's first sample. Every operation is the numpy
 * kernel's, in the same order and precision, so the values are the numpy path's (build with
 * -ffp-contract=off: no fused multiply-adds).
 */
#include <math.h>
#include <stdint.h>

#ifndef SRC_HASH
#define SRC_HASH 0ULL
#endif

#define PRIMITIVE_ABI 1

int primitive_abi(void) { return PRIMITIVE_ABI; }
unsigned long long primitive_src_hash(void) { return SRC_HASH; }

/* Cumulative sums of W windows back to back (BatchPrimitive.__init__).
 *
 * Window w (complex64, addr[w]) contributes ns[w] decimated samples from input sample lo[w]:
 * y[k] = sum of x[lo + k*decim .. lo + (k+1)*decim - 1] (sequential float32 sums), and
 * c[rows[w] + 1 + k] = y[0] + ... + y[k] (sequential float32: numpy's cumsum). c[rows[w]] is
 * left as it is (the caller's zeros). */
void primitive_build(const int64_t *addr, int64_t W, int64_t decim, const int64_t *lo,
                     const int64_t *ns, const int64_t *rows, float *c)
{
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
}

/* Primitive at positions u (BatchPrimitive._value): R rows of P positions; row q belongs to
 * window sel[q] (sel NULL: row q is window q). Linear interpolation between the cumulative
 * sums, clipped to the window's covered span; NaN positions give NaN. out: R*P complex64. */
void primitive_value(const float *c, const int64_t *rows, const int64_t *ns, const int64_t *lo,
                     int64_t decim, const double *u, int64_t R, int64_t P, const int64_t *sel,
                     float *out)
{
    for (int64_t q = 0; q < R; q++) {
        int64_t w = sel ? sel[q] : q;
        double r = (double)rows[w], n = (double)ns[w], l = (double)lo[w];
        const double *uq = u + q * P;
        float *oq = out + 2 * q * P;
        for (int64_t p = 0; p < P; p++) {
            double v;
            if (decim > 1) {
                v = (uq[p] - l) / (double)decim;
                if (v > n) v = n;
                if (v < 0.0) v = 0.0;
                v += r;
            } else {
                v = uq[p] + (double)(rows[w] - lo[w]);
                if (v > r + n) v = r + n;
                if (v < r) v = r;
            }
            if (isnan(uq[p])) {
                oq[2 * p] = oq[2 * p + 1] = NAN;
                continue;
            }
            int64_t i = (int64_t)v;
            float f = (float)(v - (double)i);
            const float *c0 = c + 2 * i;
            oq[2 * p] = (c0[2] - c0[0]) * f + c0[0];
            oq[2 * p + 1] = (c0[3] - c0[1]) * f + c0[1];
        }
    }
}
