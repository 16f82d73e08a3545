/* PIE command decoder's sample work (dsp.gen2.pie.PieDecoder), compiled.
 *
 * The envelope is float32 (numpy's); block levels and edge levels are the numpy code's
 * (float32 thresholds compared with float32 samples, float64 edge levels and positions).
 * Every operation is the numpy kernel's in the same order and precision, so results are the
 * numpy path's bit for bit (build with -ffp-contract=off: no fused multiply-adds):
 *
 *  - pie_block_minmax: np.fmax.reduceat / np.fmin.reduceat over whole blocks (NaN ignored);
 *  - pie_trigger: the Schmitt trigger over the selected blocks (PieDecoder._run_trigger's
 *    row gather, comparisons and state changes) and each transition's edge position (the
 *    backward search for the edge-level crossing, linear interpolation);
 *  - pie_segment_sums: float32 sums of envelope segments in numpy's add.reduceat order (the
 *    first sample, plus the pairwise sum of the rest: numpy's pairwise_sum, 8 accumulators).
 *
 * Index base: sample 0 of every array passed in; absolute indices are given as offsets.
 */
#include <math.h>
#include <stdint.h>

#include "kernel_id.h"
#include "pairwise.h"

#define PIE_ABI 2

DEFINE_KERNEL_ID(pie, PIE_ABI)

/* Max and min (NaN ignored; NaN when all are) of the nb blocks x[k*B .. (k+1)*B) of x
 * (n samples; the last block may be shorter): np.fmax.reduceat(x, starts) with starts
 * 0, B, 2B, ... (the same values; of equal zeros of either sign, either may be kept).
 * Eight running extremes per block (``v > a ? v : a`` ignores a NaN v), from -inf / +inf:
 * both still there means the block held only NaN. Returns 0, or -1 when nb blocks do not fit
 * in n samples (nothing written). */
int pie_block_minmax(const float *x, int64_t n, int64_t B, int64_t nb, double *bmax, double *bmin)
{
    if (B < 1 || nb < 0 || (nb > 0 && (nb - 1) * B >= n))
        return -1;
    for (int64_t k = 0; k < nb; k++) {
        int64_t s = k * B, e = s + B < n ? s + B : n;
        float hi[8], lo[8];
        for (int j = 0; j < 8; j++) {
            hi[j] = -INFINITY;
            lo[j] = INFINITY;
        }
        int64_t i = s;
        for (; i + 8 <= e; i += 8)
            for (int j = 0; j < 8; j++) {
                float v = x[i + j];
                hi[j] = v > hi[j] ? v : hi[j];
                lo[j] = v < lo[j] ? v : lo[j];
            }
        for (; i < e; i++) {
            float v = x[i];
            hi[0] = v > hi[0] ? v : hi[0];
            lo[0] = v < lo[0] ? v : lo[0];
        }
        for (int j = 1; j < 8; j++) {
            hi[0] = hi[j] > hi[0] ? hi[j] : hi[0];
            lo[0] = lo[j] < lo[0] ? lo[j] : lo[0];
        }
        if (hi[0] == -INFINITY && lo[0] == INFINITY)
            hi[0] = lo[0] = NAN;                      /* only NaN samples */
        bmax[k] = hi[0];
        bmin[k] = lo[0];
    }
    return 0;
}

/* first q in [q0, q1) whose sample may change the state st (+1 high: v < fall; -1 low:
 * v > rise; a superset of the events that do), else q1: eight samples per test */
static int64_t next_candidate(const float *v, int64_t q0, int64_t q1, int st, float fa, float ri)
{
    int64_t q = q0;
    if (st == 1) {
        for (; q + 8 <= q1; q += 8) {
            int any = 0;
            for (int j = 0; j < 8; j++)
                any |= v[q + j] < fa;
            if (any)
                break;
        }
        for (; q < q1 && !(v[q] < fa); q++)
            ;
    } else {
        for (; q + 8 <= q1; q += 8) {
            int any = 0;
            for (int j = 0; j < 8; j++)
                any |= v[q + j] > ri;
            if (any)
                break;
        }
        for (; q < q1 && !(v[q] > ri); q++)
            ;
    }
    return q;
}

/* Schmitt trigger over the trigger blocks t = 0 .. nt - 1 (block t covers the trigger
 * region's samples q = t*B .. t*B + B - 1, sample q being x[q + xoff], present only for
 * qlo <= q < qhi: elsewhere numpy's NaN, which makes no event).
 *
 * A block is scanned when sel[t] != 0; in a scanned block with valid[t] != 0 a sample's event
 * is (v > rise[t]) - (v < fall[t]), in a scanned invalid block (forced high) 1 for any
 * non-NaN sample; scanned blocks are concatenated in order. A transition is an event that is
 * nonzero and differs from the last nonzero one (starting from *state, +1 high / -1 low).
 * For transition j: qpos[j] = its sample q, kind[j] = its event (-1 falling, +1 rising).
 *
 * Edge positions: with m = edge[qpos + eoff] (the edge level of its block, float64; eoff
 * turns a trigger block into an index of edge), the last crossing of m at or before the
 * transition: for o = 0 .. W, j = q + xoff - o (an index of x; the search stops when j < 1),
 * a crossing when (falling) x[j-1] >= m > x[j] or (rising) x[j-1] < m <= x[j]; then
 * pos = j - 1 + pos0 + clip((x[j-1] - m) / (x[j-1] - x[j]), 0, 1), else pos = q + xoff + pos0
 * (pos0: absolute index of x[0]).
 *
 * Returns the number of transitions (their entries filled; *state updated), or -1 when
 * more than cap occur or an index would leave x or edge (nothing usable written). */
int64_t pie_trigger(const float *x, int64_t nx, int64_t xoff, int64_t qlo, int64_t qhi, int64_t B, int64_t nt,
                    const uint8_t *sel, const uint8_t *valid, const float *fall, const float *rise,
                    const double *edge, int64_t nedge, int64_t eoff, int64_t W, double pos0,
                    int *state, int64_t cap, int64_t *qpos, int8_t *kind, double *pos)
{
    if (B < 1 || nt < 0 || W < 0)
        return -1;
    if (qlo < 0)
        qlo = 0;
    if (qhi > nt * B)
        qhi = nt * B;
    if (qhi > qlo && (qlo + xoff < 0 || qhi + xoff > nx))
        return -1;
    int st = *state;
    int64_t m = 0;
    for (int64_t t = 0; t < nt; t++) {
        if (!sel[t])
            continue;
        int64_t q0 = t * B > qlo ? t * B : qlo;
        int64_t q1 = t * B + B < qhi ? t * B + B : qhi;
        const float *v = x + xoff;
        if (valid[t]) {
            const float fa = fall[t], ri = rise[t];
            for (int64_t q = next_candidate(v, q0, q1, st, fa, ri); q < q1; q = next_candidate(v, q + 1, q1, st, fa, ri)) {
                int ev = (v[q] > ri) - (v[q] < fa);
                if (ev != 0 && ev != st) {
                    if (m >= cap)
                        return -1;
                    st = ev;
                    qpos[m] = q;
                    kind[m++] = (int8_t)ev;
                }
            }
        } else if (st != 1) {
            for (int64_t q = q0; q < q1; q++) {
                if (v[q] == v[q]) {           /* forced high: the first non-NaN sample rises */
                    if (m >= cap)
                        return -1;
                    st = 1;
                    qpos[m] = q;
                    kind[m++] = 1;
                    break;
                }
            }
        }
    }
    for (int64_t k = 0; k < m; k++) {
        int64_t blk = qpos[k] / B + eoff;
        if (blk < 0 || blk >= nedge)
            return -1;
    }
    for (int64_t k = 0; k < m; k++) {
        const double lvl = edge[qpos[k] / B + eoff];
        const int64_t jt = qpos[k] + xoff;
        pos[k] = (double)(jt) + pos0;
        for (int64_t o = 0; o <= W; o++) {
            int64_t j = jt - o;
            if (j < 1)
                break;
            const double y1 = x[j], y0 = x[j - 1];
            int hit = kind[k] == -1 ? (y0 >= lvl && y1 < lvl) : (y0 < lvl && y1 >= lvl);
            if (hit) {
                double r = (y0 - lvl) / (y0 - y1);
                r = r >= 0.0 ? r : 0.0;               /* np.maximum(r, 0), then np.minimum(., 1) */
                r = r <= 1.0 ? r : 1.0;
                pos[k] = (double)(j - 1) + pos0 + r;
                break;
            }
        }
    }
    *state = st;
    return m;
}

/* numpy's pairwise_sum of n float32 (float32 accumulators; pairwise.h) */
DEFINE_PAIRWISE_REAL(pairwise_f32, float)

/* out[k] = sum of x[s0[k] .. s1[k]) as np.add.reduceat computes it (x[s0] + pairwise sum of
 * the rest, float32), for the ns segments with s0 < s1; segments with s0 >= s1 are left as
 * they are. Returns 0, or -1 when a segment leaves x (nothing written). */
int pie_segment_sums(const float *x, int64_t nx, const int64_t *s0, const int64_t *s1, int64_t ns, float *out)
{
    for (int64_t k = 0; k < ns; k++)
        if (s0[k] < s1[k] && (s0[k] < 0 || s1[k] > nx))
            return -1;
    for (int64_t k = 0; k < ns; k++)
        if (s0[k] < s1[k])
            out[k] = x[s0[k]] + pairwise_f32(x + s0[k] + 1, s1[k] - s0[k] - 1);
    return 0;
}

/* ---------------------------------------------------------------- envelope |x| and group means
 *
 * |x| of complex64 as numpy >= 1.25 computes it on SIMD machines (OpCabs of its
 * loops_unary_complex): re, im = |Re|, |Im|; an infinite part gives +inf, else a NaN part
 * NaN; else with L = max, S = min: r = S / L (0 when L = 0), |x| = sqrt(fma(r, r, 1)) * L, all
 * float32 with one rounding per operation (fma: a single rounding). The Python wrapper checks
 * these values against numpy's own np.abs before it uses them (another numpy, e.g. one that
 * calls hypotf, is not matched: the caller keeps numpy). */
static inline float cabs_np(float a, float b)
{
    float re = fabsf(a), im = fabsf(b);
    if (isinf(re) || isinf(im))
        return INFINITY;
    if (isnan(re) || isnan(im))
        return NAN;
    float L = re > im ? re : im, S = re > im ? im : re;
    float r = L == 0.0f ? 0.0f : S / L;
    return sqrtf(fmaf(r, r, 1.0f)) * L;
}

#if defined(__GNUC__) && defined(__x86_64__)
#include <immintrin.h>
#define PIE_HAVE_AVX2 1      /* x86-64 with GCC/Clang: AVX2 and AVX-512 paths, chosen at run time */
/* cabs_np of 8 interleaved complex values (AVX2 + FMA: the same operations lane by lane) */
__attribute__((target("avx2,fma"))) static void cabs8_avx2(const float *z, float *out)
{
    __m256 p = _mm256_loadu_ps(z), q = _mm256_loadu_ps(z + 8);
    /* de-interleave: re/im of samples 0,1,4,5 | 2,3,6,7 per 128-bit lane, then reorder */
    __m256 re = _mm256_shuffle_ps(p, q, _MM_SHUFFLE(2, 0, 2, 0));
    __m256 im = _mm256_shuffle_ps(p, q, _MM_SHUFFLE(3, 1, 3, 1));
    re = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(re), _MM_SHUFFLE(3, 1, 2, 0)));
    im = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(im), _MM_SHUFFLE(3, 1, 2, 0)));
    const __m256 sign = _mm256_set1_ps(-0.0f), inf = _mm256_set1_ps(INFINITY), one = _mm256_set1_ps(1.0f);
    const __m256 zero = _mm256_setzero_ps();
    re = _mm256_andnot_ps(sign, re);
    im = _mm256_andnot_ps(sign, im);
    __m256 any_inf = _mm256_or_ps(_mm256_cmp_ps(re, inf, _CMP_EQ_OQ), _mm256_cmp_ps(im, inf, _CMP_EQ_OQ));
    __m256 any_nan = _mm256_cmp_ps(re, im, _CMP_UNORD_Q);
    __m256 gt = _mm256_cmp_ps(re, im, _CMP_GT_OQ);
    __m256 L = _mm256_blendv_ps(im, re, gt), S = _mm256_blendv_ps(re, im, gt);
    __m256 r = _mm256_div_ps(S, L);
    r = _mm256_blendv_ps(r, zero, _mm256_cmp_ps(L, zero, _CMP_EQ_OQ));
    __m256 h = _mm256_mul_ps(_mm256_sqrt_ps(_mm256_fmadd_ps(r, r, one)), L);
    h = _mm256_blendv_ps(h, _mm256_set1_ps(NAN), any_nan);
    h = _mm256_blendv_ps(h, inf, any_inf);
    _mm256_storeu_ps(out, h);
}

/* the same on 16 values (AVX-512F) */
__attribute__((target("avx512f"))) static void cabs16_avx512(const float *z, float *out)
{
    __m512 p = _mm512_loadu_ps(z), q = _mm512_loadu_ps(z + 16);
    const __m512i even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
    const __m512i odd = _mm512_set_epi32(31, 29, 27, 25, 23, 21, 19, 17, 15, 13, 11, 9, 7, 5, 3, 1);
    __m512 re = _mm512_abs_ps(_mm512_permutex2var_ps(p, even, q));
    __m512 im = _mm512_abs_ps(_mm512_permutex2var_ps(p, odd, q));
    const __m512 inf = _mm512_set1_ps(INFINITY), zero = _mm512_setzero_ps();
    __mmask16 any_inf = _mm512_cmp_ps_mask(re, inf, _CMP_EQ_OQ) | _mm512_cmp_ps_mask(im, inf, _CMP_EQ_OQ);
    __mmask16 any_nan = _mm512_cmp_ps_mask(re, im, _CMP_UNORD_Q);
    __mmask16 gt = _mm512_cmp_ps_mask(re, im, _CMP_GT_OQ);
    __m512 L = _mm512_mask_blend_ps(gt, im, re), S = _mm512_mask_blend_ps(gt, re, im);
    __m512 r = _mm512_div_ps(S, L);
    r = _mm512_mask_blend_ps(_mm512_cmp_ps_mask(L, zero, _CMP_EQ_OQ), r, zero);
    __m512 h = _mm512_mul_ps(_mm512_sqrt_ps(_mm512_fmadd_ps(r, r, _mm512_set1_ps(1.0f))), L);
    h = _mm512_mask_blend_ps(any_nan, h, _mm512_set1_ps(NAN));
    h = _mm512_mask_blend_ps(any_inf, h, inf);
    _mm512_storeu_ps(out, h);
}

/* D = 2 groups of 32 complex values: out[g] = (|z[2g]| + |z[2g+1]|) * scale, 16 groups (AVX-512F) */
__attribute__((target("avx512f"))) static void pairs16_avx512(const float *z, float scale, float *out)
{
    float h[32];
    cabs16_avx512(z, h);
    cabs16_avx512(z + 32, h + 16);
    const __m512i even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
    const __m512i odd = _mm512_set_epi32(31, 29, 27, 25, 23, 21, 19, 17, 15, 13, 11, 9, 7, 5, 3, 1);
    __m512 a = _mm512_loadu_ps(h), b = _mm512_loadu_ps(h + 16);
    __m512 s = _mm512_add_ps(_mm512_permutex2var_ps(a, even, b), _mm512_permutex2var_ps(a, odd, b));
    _mm512_storeu_ps(out, _mm512_mul_ps(s, _mm512_set1_ps(scale)));
}

/* 2: AVX-512F, 1: AVX2 + FMA, 0: scalar (a cpu property: the same answer for every caller) */
static int simd_level(void)
{
    static int cached = -1;
    if (cached < 0)
        cached = __builtin_cpu_supports("avx512f") ? 2
                 : (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) ? 1 : 0;
    return cached;
}
#endif

/* |x| formulas (the wrapper finds the one this numpy uses): numpy's SIMD formula (cabs_np),
 * or libm's hypotf, which numpy < 1.25 and numpy without SIMD complex loops (32-bit ARM)
 * call through npy_cabsf */
enum { ABS_NUMPY_SIMD = 0, ABS_HYPOTF = 1 };

/* |z| of the n complex64 values z (interleaved float pairs) into a, by formula */
static void cabs_block(const float *z, int64_t n, int formula, float *a)
{
    int64_t i = 0;
    if (formula == ABS_HYPOTF) {
        for (; i < n; i++)
            a[i] = hypotf(z[2 * i], z[2 * i + 1]);
        return;
    }
#ifdef PIE_HAVE_AVX2
    int level = simd_level();
    if (level == 2)
        for (; i + 16 <= n; i += 16)
            cabs16_avx512(z + 2 * i, a + i);
    if (level >= 1)
        for (; i + 8 <= n; i += 8)
            cabs8_avx2(z + 2 * i, a + i);
#endif
    for (; i < n; i++)
        a[i] = cabs_np(z[2 * i], z[2 * i + 1]);
}

/* Envelope of n complex64 samples z in groups of D: out[g] = the group's |z| (by formula,
 * ABS_NUMPY_SIMD or ABS_HYPOTF) summed as the command block's numpy code sums it (D < 4:
 * ((a0 + a1) + a2), strided adds; D >= 4: np.add.reduceat, a0 + pairwise sum of the rest),
 * times scale (float32(1 / D)); D = 1: |z| itself. n // D groups are written (a partial last
 * group is ignored). Returns 0, or -1 for D < 1, D > 4096 or an unknown formula. */
int pie_envelope(const float *z, int64_t n, int64_t D, float scale, int formula, float *out)
{
    enum { CH = 4096 };
    float a[CH];
    if (D < 1 || (formula != ABS_NUMPY_SIMD && formula != ABS_HYPOTF))
        return -1;
    if (D == 1) {
        cabs_block(z, n, formula, out);
        return 0;
    }
    if (D > CH)
        return -1;                                /* the wrapper keeps numpy for such groups */
    const int64_t per = CH / D;                   /* whole groups per scratch of |z| */
    const int64_t ng = n / D;
    int64_t g0 = 0;
#ifdef PIE_HAVE_AVX2
    if (D == 2 && formula == ABS_NUMPY_SIMD && simd_level() == 2)   /* 2 MS/s: pairs in registers */
        for (; g0 + 16 <= ng; g0 += 16)
            pairs16_avx512(z + 4 * g0, scale, out + g0);
#endif
    for (; g0 < ng; g0 += per) {
        int64_t gn = ng - g0 < per ? ng - g0 : per;
        cabs_block(z + 2 * g0 * D, gn * D, formula, a);
        for (int64_t g = 0; g < gn; g++) {
            const float *v = a + g * D;
            float s;
            if (D < 4) {
                s = v[0] + v[1];
                if (D == 3)
                    s += v[2];
            } else {
                s = v[0] + pairwise_f32(v + 1, D - 1);
            }
            out[g0 + g] = s * scale;
        }
    }
    return 0;
}
