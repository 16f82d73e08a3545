/* Noise statistics of reply-gap records (dsp.gen2.batch.noise_stats_rows), compiled.
 *
 * Per row of an (R, n) complex array of noise samples (interleaved float32 pairs for
 * complex64, double pairs for complex128):
 *
 *   var       = median |x - med|^2 / ln2, med = median(re x) + j median(im x)
 *               (channel_fit.robust_noise_var; in x's precision, as numpy computes it);
 *   block var = the same statistic (float64) of the sums of L consecutive samples of the
 *               centred record, L = floor(ell0) and floor(ell0) + 1, interpolated linearly at
 *               ell0 (channel_fit.block_sum_noise_var); NaN when floor(ell0) < 1 or
 *               n < 4 (floor(ell0) + 1).
 *
 * Medians are numpy's: the middle order statistic for an odd count, the mean of the two
 * middle ones computed in float64 for an even count. Order statistics come from sample-
 * bracketed selection into scratch buffers (see DEFINE_MEDIAN), expected O(n) per median. The row
 * mean is numpy's pairwise complex128 sum divided the way numpy divides a complex by a real
 * count (times 1/n), so the block sums are numpy's to the bit on this numpy's reduction
 * order. Build with -ffp-contract=off (no fused multiply-adds).
 *
 * Samples must be finite: a row holding NaN or inf makes noise_stats_rows return -2 (the
 * wrapper then leaves the call to numpy, whose NaN ordering is not reproduced here).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#include "kernel_id.h"
#include "pairwise.h"

#define NOISE_ABI 1

#ifndef MEDIAN_DIRECT
#define MEDIAN_DIRECT 16     /* sets this small go to SELECT */
#endif

DEFINE_KERNEL_ID(noise, NOISE_ABI)

/* ----------------------------------------------------------------------- selection
 * SELECT(a, n, k): rearrange a[0..n-1] so that a[k] is the k-th smallest (0-based), every
 * a[i < k] <= a[k] and every a[i > k] >= a[k]; returns a[k]. Quickselect with a
 * median-of-three pivot (Hoare partition; scans bounded by the range, so even unordered
 * values cannot run off it); after 2 log2(n) + 8 rounds the remaining range is heapsorted. */
#define DEFINE_SELECT(NAME, T)                                                              \
    static void NAME##_sift(T *a, int64_t root, int64_t end)                                \
    {                                                                                       \
        for (;;) {                                                                          \
            int64_t c = 2 * root + 1;                                                       \
            if (c >= end) return;                                                           \
            if (c + 1 < end && a[c] < a[c + 1]) c++;                                        \
            if (!(a[root] < a[c])) return;                                                  \
            T t = a[root]; a[root] = a[c]; a[c] = t;                                        \
            root = c;                                                                       \
        }                                                                                   \
    }                                                                                       \
    static void NAME##_heapsort(T *a, int64_t n)                                            \
    {                                                                                       \
        for (int64_t i = n / 2 - 1; i >= 0; i--) NAME##_sift(a, i, n);                      \
        for (int64_t e = n - 1; e > 0; e--) {                                               \
            T t = a[0]; a[0] = a[e]; a[e] = t;                                              \
            NAME##_sift(a, 0, e);                                                           \
        }                                                                                   \
    }                                                                                       \
    static T NAME(T *a, int64_t n, int64_t k)                                               \
    {                                                                                       \
        int64_t lo = 0, hi = n - 1, rounds = 8;                                             \
        for (int64_t m = n; m > 1; m >>= 1) rounds += 2;                                    \
        while (hi > lo) {                                                                   \
            if (hi - lo < 12) {                     /* insertion sort of a small range */   \
                for (int64_t i = lo + 1; i <= hi; i++) {                                    \
                    T v = a[i];                                                             \
                    int64_t j = i - 1;                                                      \
                    while (j >= lo && v < a[j]) { a[j + 1] = a[j]; j--; }                   \
                    a[j + 1] = v;                                                           \
                }                                                                           \
                break;                                                                      \
            }                                                                               \
            if (--rounds < 0) { NAME##_heapsort(a + lo, hi - lo + 1); break; }              \
            int64_t mid = lo + (hi - lo) / 2;                                               \
            T t;                                                                            \
            if (a[mid] < a[lo]) { t = a[mid]; a[mid] = a[lo]; a[lo] = t; }                  \
            if (a[hi] < a[mid]) { t = a[hi]; a[hi] = a[mid]; a[mid] = t; }                  \
            if (a[mid] < a[lo]) { t = a[mid]; a[mid] = a[lo]; a[lo] = t; }                  \
            T piv = a[mid];                                                                 \
            int64_t i = lo, j = hi;                                                         \
            while (i <= j) {                                                                \
                while (i < hi && a[i] < piv) i++;                                           \
                while (j > lo && piv < a[j]) j--;                                           \
                if (i <= j) { t = a[i]; a[i] = a[j]; a[j] = t; i++; j--; }                  \
            }                                                                               \
            if (k <= j) hi = j;                                                             \
            else if (k >= i) lo = i;                                                        \
            else break;                          /* j < k < i: a[k] == piv, in place */     \
        }                                                                                   \
        return a[k];                                                                        \
    }

DEFINE_SELECT(select_f32, float)
DEFINE_SELECT(select_f64, double)

/* numpy's median of the n >= 1 values a[0], a[stride], ..., a[(n - 1) stride] (not modified):
 * the middle order statistic for odd n; for even n, 0.5 * (lower + upper) in float64 with
 * lower, upper the order statistics n/2 - 1 and n/2. work: 4 n entries of T.
 *
 * Sample-bracketed selection: each round sorts 9 values sampled across the current set,
 * takes the two sample values around the target rank as a bracket [lo, hi] and splits the set
 * in one branchless pass into below lo / within / above hi (order statistics are kept by
 * counting), continuing with the part holding the target rank (the largest value below the
 * kept part is tracked for the even case). Rounds alternate between two pairs of work
 * buffers; once MEDIAN_DIRECT or fewer values are left (or a round cannot shrink the set: ties) SELECT
 * finishes. Every comparison is on finite values (the wrapper checks), so ranks are exact. */
#define DEFINE_MEDIAN(NAME, SELECT, T)                                                      \
    static T NAME##_max(const T *a, int64_t n)          /* n >= 1 */                        \
    {                                                                                       \
        T m = a[0];                                                                         \
        for (int64_t i = 1; i < n; i++) m = a[i] > m ? a[i] : m;                            \
        return m;                                                                           \
    }                                                                                       \
    static double NAME(const T *a, int64_t n, int64_t stride, T *work)                      \
    {                                                                                       \
        const int64_t k = n / 2;                                                            \
        const int even = n % 2 == 0;                                                        \
        const T *cur = a;                                                                   \
        int64_t len = n, kk = k, st = stride, round = 0;                                    \
        T below = -(T)INFINITY;          /* largest value under the kept set */             \
        while (len > MEDIAN_DIRECT) {                                                                  \
            T smp[9];                                                                       \
            for (int q = 0; q < 9; q++) smp[q] = cur[st * ((q * (len - 1)) / 8)];           \
            for (int q = 1; q < 9; q++) {                                                   \
                T v = smp[q];                                                               \
                int j = q - 1;                                                              \
                while (j >= 0 && v < smp[j]) { smp[j + 1] = smp[j]; j--; }                  \
                smp[j + 1] = v;                                                             \
            }                                                                               \
            int r = (int)(((2 * kk + 1) * 9) / (2 * len));      /* target rank in smp */    \
            T lo = r >= 1 ? smp[r - 1] : -(T)INFINITY;                                      \
            T hi = r <= 7 ? smp[r + 1] : (T)INFINITY;                                       \
            T *b = work + (round & 1) * 2 * n, *c = b + n;                                  \
            int64_t nl = 0, nh = 0, nm = 0;                                                 \
            for (int64_t i = 0; i < len; i++) {                                             \
                T v = cur[st * i];                                                          \
                int isl = v < lo, ish = hi < v;                                             \
                int ism = !(isl | ish);                                                     \
                b[nl] = v;                                                                  \
                b[len - 1 - nh] = v;                                                        \
                c[nm] = v;                                                                  \
                nl += isl;                                                                  \
                nh += ish;                                                                  \
                nm += ism;                                                                  \
            }                                                                               \
            if (kk < nl) {                                                                  \
                cur = b; len = nl;                                                          \
            } else if (kk < nl + nm) {                                                      \
                if (nm == len) break;            /* all within the bracket: ties */         \
                if (even && nl) below = NAME##_max(b, nl);                                  \
                cur = c; len = nm; kk -= nl;                                                \
            } else {                                                                        \
                if (even && nm) below = NAME##_max(c, nm);                                  \
                else if (even && nl) below = NAME##_max(b, nl);                             \
                cur = b + (len - nh); len = nh; kk -= nl + nm;                              \
            }                                                                               \
            st = 1;                                                                         \
            round++;                                                                        \
        }                                                                                   \
        T *f = work + (round & 1) * 2 * n;  /* not holding cur: the other pair (or a) */    \
        for (int64_t i = 0; i < len; i++) f[i] = cur[st * i];                               \
        T hiv = SELECT(f, len, kk);                                                         \
        if (n % 2) return (double)hiv;                                                      \
        T lov = kk ? NAME##_max(f, kk) : below;                                            \
        return 0.5 * ((double)lov + (double)hiv);                                           \
    }

DEFINE_MEDIAN(median_f32, select_f32, float)
DEFINE_MEDIAN(median_f64, select_f64, double)

/* ----------------------------------------------------------------------- robust variance
 * median |x - med|^2 / ln2 of one row of n complex samples x (interleaved pairs of T), med
 * the componentwise median rounded to T (numpy casts the complex median to x's dtype); the
 * deviations and their squared magnitudes in T. s: n entries of T, work: 4 n. */
#define DEFINE_ROBUST(NAME, MEDIAN, T)                                                      \
    static double NAME(const T *x, int64_t n, T *s, T *work, double ln2)                    \
    {                                                                                       \
        T mr = (T)MEDIAN(x, n, 2, work);                                                    \
        T mi = (T)MEDIAN(x + 1, n, 2, work);                                                \
        for (int64_t i = 0; i < n; i++) {                                                   \
            T dr = x[2 * i] - mr, di = x[2 * i + 1] - mi;                                   \
            T p = dr * dr;                                                                  \
            T q = di * di;                                                                  \
            s[i] = p + q;                                                                   \
        }                                                                                   \
        return MEDIAN(s, n, 1, work) / ln2;                                                 \
    }

DEFINE_ROBUST(robust_var_f32, median_f32, float)
DEFINE_ROBUST(robust_var_f64, median_f64, double)

/* Robust variance (float64) of the m = n + 1 - L block sums s[j] = c[j + L] - c[j] of one
 * row's cumulative sums (real parts cr, imaginary parts ci, n + 1 entries each, c[0] = 0).
 * s: n + 1 doubles, work: 4 (n + 1). */
static double block_var(const double *cr, const double *ci, int64_t n, int64_t L, double *s,
                        double *work, double ln2)
{
    int64_t m = n + 1 - L;
    for (int64_t j = 0; j < m; j++) s[j] = cr[j + L] - cr[j];
    double mr = median_f64(s, m, 1, work);
    for (int64_t j = 0; j < m; j++) s[j] = ci[j + L] - ci[j];
    double mi = median_f64(s, m, 1, work);
    for (int64_t j = 0; j < m; j++) {
        double dr = (cr[j + L] - cr[j]) - mr;
        double di = (ci[j + L] - ci[j]) - mi;
        dr *= dr;
        di *= di;
        s[j] = dr + di;
    }
    return median_f64(s, m, 1, work) / ln2;
}

/* ----------------------------------------------------------------------- row mean
 * numpy's pairwise sum of count complex values summed in double (x is converted to
 * complex128 first; pairwise.h) */
DEFINE_PAIRWISE_COMPLEX(pairwise_f32, float, double)
DEFINE_PAIRWISE_COMPLEX(pairwise_f64, double, double)

/* ----------------------------------------------------------------------- entry points */

/* 1 when every one of the n floats (f64 == 0) or doubles (f64 != 0) at a is finite, else 0:
 * an exponent field of all ones (inf, NaN) carries into the top bit when its lowest bit is
 * added; integer ops only, so the loop vectorizes. */
static int all_finite(const void *a, int64_t n, int f64)
{
    if (f64) {
        const uint64_t *d = (const uint64_t *)a, e = 0x7ff0000000000000ULL, one = 0x0010000000000000ULL;
        uint64_t bad = 0;
        for (int64_t i = 0; i < n; i++) bad |= (d[i] & e) + one;
        return (bad >> 63) == 0;
    } else {
        const uint32_t *f = (const uint32_t *)a, e = 0x7f800000U, one = 0x00800000U;
        uint32_t bad = 0;
        for (int64_t i = 0; i < n; i++) bad |= (f[i] & e) + one;
        return (bad >> 31) == 0;
    }
}

/* var[r], bv[r] of the R rows of n >= 1 complex samples at x (complex64 when f64 == 0,
 * complex128 otherwise); ell[r] the chip length in samples, L0[r] = floor(ell[r]) (as numpy
 * casts it). bv[r] = NaN where L0[r] < 1 or n < 4 (L0[r] + 1). Returns 0; -1 when the
 * scratch memory cannot be allocated, -2 when a sample is NaN or infinite (outputs then
 * partly written: the caller runs numpy). */
int noise_stats_rows(const void *x, int64_t R, int64_t n, int f64, const double *ell,
                     const int64_t *L0, double ln2, double *var, double *bv)
{
    if (R <= 0 || n <= 0) return 0;
    /* cumulative sums (2 (n + 1)), values (n + 1), selection work (4 (n + 1)); the first
     * stage uses the last two regions (5 n entries of x's component type) */
    double *mem = (double *)malloc((size_t)(7 * (n + 1)) * sizeof(double));
    if (mem == NULL) return -1;
    double *cr = mem, *ci = mem + (n + 1), *s = mem + 2 * (n + 1), *work = mem + 3 * (n + 1);
    int64_t Lmax = n / 4 - 1;                      /* n >= 4 (L0 + 1)  <=>  L0 <= n / 4 - 1 */
    double inv_n = 1.0 / (double)n;
    for (int64_t r = 0; r < R; r++) {
        double mr, mi;
        if (!all_finite((const char *)x + (size_t)(2 * n * r) * (f64 ? 8 : 4), 2 * n, f64)) {
            free(mem);
            return -2;
        }
        if (f64) {
            const double *xr = (const double *)x + 2 * n * r;
            var[r] = robust_var_f64(xr, n, s, s + n, ln2);
            if (L0[r] < 1 || L0[r] > Lmax) { bv[r] = NAN; continue; }
            pairwise_f64(xr, n, &mr, &mi);
            mr *= inv_n; mi *= inv_n;
            cr[0] = ci[0] = 0.0;
            for (int64_t i = 0; i < n; i++) {
                cr[i + 1] = cr[i] + (xr[2 * i] - mr);
                ci[i + 1] = ci[i] + (xr[2 * i + 1] - mi);
            }
        } else {
            const float *xr = (const float *)x + 2 * n * r;
            var[r] = robust_var_f32(xr, n, (float *)s, (float *)s + n, ln2);
            if (L0[r] < 1 || L0[r] > Lmax) { bv[r] = NAN; continue; }
            pairwise_f32(xr, n, &mr, &mi);
            mr *= inv_n; mi *= inv_n;
            cr[0] = ci[0] = 0.0;
            for (int64_t i = 0; i < n; i++) {
                cr[i + 1] = cr[i] + ((double)xr[2 * i] - mr);
                ci[i + 1] = ci[i] + ((double)xr[2 * i + 1] - mi);
            }
        }
        double v0 = block_var(cr, ci, n, L0[r], s, work, ln2);
        double v1 = block_var(cr, ci, n, L0[r] + 1, s, work, ln2);
        double w = ell[r] - (double)L0[r];
        bv[r] = (1 - w) * v0 + w * v1;
    }
    free(mem);
    return 0;
}
