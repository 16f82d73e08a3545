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

#ifndef SRC_HASH
#define SRC_HASH 0ULL
#endif

#define PIE_ABI 1

int pie_abi(void) { return PIE_ABI; }
unsigned long long pie_src_hash(void) { return SRC_HASH; }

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

/* numpy's pairwise_sum of n float32 (float32 accumulators) */
static float pairwise_f32(const float *a, int64_t n)
{
    if (n < 8) {
        float res = 0.0f;
        for (int64_t i = 0; i < n; i++)
            res += a[i];
        return res;
    }
    if (n <= 128) {
        float r[8];
        int64_t i;
        for (int j = 0; j < 8; j++)
            r[j] = a[j];
        for (i = 8; i < n - (n % 8); i += 8)
            for (int j = 0; j < 8; j++)
                r[j] += a[i + j];
        float res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++)
            res += a[i];
        return res;
    }
    int64_t n2 = n / 2;
    n2 -= n2 % 8;
    return pairwise_f32(a, n2) + pairwise_f32(a + n2, n - n2);
}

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
