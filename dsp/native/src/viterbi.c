/* Batched FM0 / Miller maximum-likelihood sequence decoding (dsp.gen2.viterbi), compiled.
 *
 * Input: W frames of n bits, row-major float64 (W, n) half-symbol statistics a (first half of
 * each bit) and b (second half). Output: bits uint8 (W, n) and half-symbol levels int8
 * (W, 2n) (+1/-1; levels[w, 2j] first half of bit j, levels[w, 2j+1] second half).
 *
 * The decisions are the numpy kernel's, comparison for comparison, so the paths are identical
 * (not just close), ties and NaN included:
 *
 * - FM0 follows dsp.gen2.viterbi.fm0_ml_states (closed-form survivor path: the state after bit
 *   j-1 is 1 exactly when b[j-1] < a[j]; the final state from a+b >= b_prev with the dummy
 *   data-1 forced, from b >= 0 without it).
 * - Miller follows viterbi_decode_batch's add-compare-select: branch metric a*ca + b*cb (float64,
 *   coefficients +-1, no fused multiply-add: build with -ffp-contract=off), initial metrics
 *   -1e300 except the post-preamble state 0.0, the second listed predecessor taken only when
 *   strictly better (xb > xa), a forced last data-1 replacing data-0 candidates by -1e300,
 *   the final state numpy's argmax (first NaN if any, else the first maximum), traceback.
 *
 * State numbering and tables are dsp.gen2.viterbi's _TAB_ARR (exported by viterbi_tables so
 * the wrapper's test checks they agree).
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#ifndef SRC_HASH
#define SRC_HASH 0ULL
#endif

#define VITERBI_ABI 1

int viterbi_abi(void) { return VITERBI_ABI; }
unsigned long long viterbi_src_hash(void) { return SRC_HASH; }

/* (state, bit) -> (next_state, coefA, coefB) */
/* FM0: state 0 = last half-bit +1, state 1 = -1 */
static const int FM0_TAB[2][2][3] = {
    {{0, -1, 1}, {1, -1, -1}},
    {{1, 1, -1}, {0, 1, 1}},
};
/* Miller: states (L, p) = (+1,0), (+1,1), (-1,0), (-1,1) */
static const int MILLER_TAB[4][2][3] = {
    {{2, -1, -1}, {3, 1, -1}},
    {{0, 1, 1}, {3, 1, -1}},
    {{0, 1, 1}, {1, -1, 1}},
    {{2, -1, -1}, {1, -1, 1}},
};
#define MILLER_INITIAL 1   /* (L, p) = (+1, 1): the preamble ends at +1 with a data-1 */

/* Copy the trellis tables out (fm0: 2*2*3 int64, miller: 4*2*3 int64, [state][bit][field]). */
void viterbi_tables(int64_t *fm0, int64_t *miller)
{
    for (int s = 0; s < 2; s++)
        for (int k = 0; k < 2; k++)
            for (int f = 0; f < 3; f++)
                fm0[(s * 2 + k) * 3 + f] = FM0_TAB[s][k][f];
    for (int s = 0; s < 4; s++)
        for (int k = 0; k < 2; k++)
            for (int f = 0; f < 3; f++)
                miller[(s * 2 + k) * 3 + f] = MILLER_TAB[s][k][f];
}

/* One FM0 row: survivor states st[0..n] (scratch, n+1 bytes), then bits and levels. */
static void fm0_row(const double *a, const double *b, int64_t n, int last_bit_one,
                    uint8_t *st, uint8_t *bits, int8_t *levels)
{
    st[0] = 0;
    for (int64_t j = 1; j < n; j++)
        st[j] = (uint8_t)(b[j - 1] < a[j]);
    if (last_bit_one) {
        uint8_t final;
        if (n >= 2) {
            double s = a[n - 1] + b[n - 1];
            final = (s >= b[n - 2]) ? 0 : 1;
        } else {
            final = 1;
        }
        st[n] = final;
        st[n - 1] = (uint8_t)(1 - final);
    } else {
        st[n] = (b[n - 1] >= 0.0) ? 0 : 1;
    }
    for (int64_t j = 0; j < n; j++) {
        int prev = st[j];
        int bit = st[j + 1] != st[j];
        bits[j] = (uint8_t)bit;
        levels[2 * j] = (int8_t)FM0_TAB[prev][bit][1];
        levels[2 * j + 1] = (int8_t)FM0_TAB[prev][bit][2];
    }
}

/* Transitions into each Miller state, in the numpy kernel's order (from-state ascending, bit 0
 * before bit 1): into[t][0] is the first listed ("a") predecessor, into[t][1] the second ("b"). */
typedef struct {
    int from, bit;
    double ca, cb;
} Edge;

static void miller_into(Edge into[4][2])
{
    int count[4] = {0, 0, 0, 0};
    for (int s = 0; s < 4; s++) {
        for (int k = 0; k < 2; k++) {
            int t = MILLER_TAB[s][k][0];
            if (count[t] < 2) {
                Edge *e = &into[t][count[t]++];
                e->from = s;
                e->bit = k;
                e->ca = (double)MILLER_TAB[s][k][1];
                e->cb = (double)MILLER_TAB[s][k][2];
            }
        }
    }
}

/* numpy's argmax of 4 float64: the first NaN if any, else the first maximum. */
static int argmax4(const double *m)
{
    int idx = 0;
    double mp = m[0];
    if (isnan(mp))
        return 0;
    for (int i = 1; i < 4; i++) {
        if (!(m[i] <= mp)) {
            mp = m[i];
            idx = i;
            if (isnan(mp))
                break;
        }
    }
    return idx;
}

/* One Miller row: ACS with predecessors pred[4*j + t] (scratch, 4n bytes), traceback, output. */
static void miller_row(const double *a, const double *b, int64_t n, int last_bit_one,
                       const Edge into[4][2], uint8_t *pred, uint8_t *bits, int8_t *levels)
{
    const double neg = -1e300;
    double m[4] = {neg, neg, neg, neg};
    double nm[4];
    m[MILLER_INITIAL] = 0.0;
    for (int64_t j = 0; j < n; j++) {
        int forced = last_bit_one && j == n - 1;
        double aj = a[j], bj = b[j];
        for (int t = 0; t < 4; t++) {
            const Edge *ea = &into[t][0];
            const Edge *eb = &into[t][1];
            double ga = aj * ea->ca + bj * ea->cb;
            double gb = aj * eb->ca + bj * eb->cb;
            double xa = m[ea->from] + ga;
            double xb = m[eb->from] + gb;
            if (forced) {
                if (ea->bit == 0) xa = neg;
                if (eb->bit == 0) xb = neg;
            }
            if (xb > xa) {
                nm[t] = xb;
                pred[4 * j + t] = (uint8_t)eb->from;
            } else {
                nm[t] = xa;
                pred[4 * j + t] = (uint8_t)ea->from;
            }
        }
        memcpy(m, nm, sizeof m);
    }
    int s = argmax4(m);
    /* traceback: the step j from state prev to state s; the bit is the table's bit-1 entry test */
    for (int64_t j = n - 1; j >= 0; j--) {
        int prev = pred[4 * j + s];
        int bit = MILLER_TAB[prev][1][0] == s;
        bits[j] = (uint8_t)bit;
        levels[2 * j] = (int8_t)MILLER_TAB[prev][bit][1];
        levels[2 * j + 1] = (int8_t)MILLER_TAB[prev][bit][2];
        s = prev;
    }
}

/* Decode W frames of n bits (n >= 1). miller: 0 FM0, 1 Miller (M2/M4/M8 share the trellis).
 * scratch: at least 4*n + 1 bytes. Returns 0, or -1 on bad sizes (nothing written). */
int viterbi_decode_batch(const double *a, const double *b, int64_t W, int64_t n, int miller,
                         int last_bit_one, uint8_t *scratch, int64_t scratch_len,
                         uint8_t *bits, int8_t *levels)
{
    if (W < 0 || n < 1 || scratch_len < 4 * n + 1)
        return -1;
    if (!miller) {
        for (int64_t w = 0; w < W; w++)
            fm0_row(a + w * n, b + w * n, n, last_bit_one, scratch, bits + w * n, levels + 2 * w * n);
        return 0;
    }
    Edge into[4][2];
    miller_into(into);
    for (int64_t w = 0; w < W; w++)
        miller_row(a + w * n, b + w * n, n, last_bit_one, (const Edge(*)[2])into, scratch,
                   bits + w * n, levels + 2 * w * n);
    return 0;
}
