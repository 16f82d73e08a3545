/* Shared by viterbi.c and frames.c: the FM0 / Miller trellis tables and the per-row decoders
 * of dsp.gen2.viterbi (see viterbi.c for the conventions: the numpy kernel's decisions,
 * comparison for comparison). Static functions only; build with -ffp-contract=off.
 */
#ifndef VITERBI_CORE_H
#define VITERBI_CORE_H

#include <math.h>
#include <stdint.h>
#include <string.h>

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
    /* FM0_TAB in closed form (fm0_tab_ok checks it): from state s the first half-symbol is
     * the inverse of s's level, the second is the level of the next state (state 0 = +1) */
    for (int64_t j = 0; j < n; j++) {
        int s0 = st[j], s1 = st[j + 1];
        bits[j] = (uint8_t)(s0 ^ s1);
        levels[2 * j] = (int8_t)(2 * s0 - 1);
        levels[2 * j + 1] = (int8_t)(1 - 2 * s1);
    }
}

/* FM0_TAB agrees with fm0_row's closed form: bit k from state s leads to s ^ k, halves
 * (2s - 1, 1 - 2 (s ^ k)). */
static int fm0_tab_ok(void)
{
    for (int s = 0; s < 2; s++)
        for (int k = 0; k < 2; k++)
            if (FM0_TAB[s][k][0] != (s ^ k) || FM0_TAB[s][k][1] != 2 * s - 1
                || FM0_TAB[s][k][2] != 1 - 2 * (s ^ k))
                return 0;
    return 1;
}

/* Transitions into each Miller state, in the numpy kernel's order (from-state ascending, bit 0
 * before bit 1): [t][0] is the first listed ("a") predecessor, [t][1] the second ("b"); each
 * entry (from, bit, coefA, coefB). Written out so the ACS below is straight-line code;
 * miller_into_ok checks it against MILLER_TAB (the decoder refuses to run on a mismatch). */
static const int MILLER_INTO[4][2][4] = {
    {{1, 0, 1, 1}, {2, 0, 1, 1}},
    {{2, 1, -1, 1}, {3, 1, -1, 1}},
    {{0, 0, -1, -1}, {3, 0, -1, -1}},
    {{0, 1, 1, -1}, {1, 1, 1, -1}},
};

static int miller_into_ok(void)
{
    int count[4] = {0, 0, 0, 0};
    for (int s = 0; s < 4; s++) {
        for (int k = 0; k < 2; k++) {
            int t = MILLER_TAB[s][k][0];
            if (t < 0 || t > 3 || count[t] > 1)
                return 0;
            const int *e = MILLER_INTO[t][count[t]++];
            if (e[0] != s || e[1] != k || e[2] != MILLER_TAB[s][k][1] || e[3] != MILLER_TAB[s][k][2])
                return 0;
        }
    }
    return count[0] == 2 && count[1] == 2 && count[2] == 2 && count[3] == 2;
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

/* x when take else y, by bit masks (no branch: the decisions of noisy frames are random, a
 * mispredicted branch per state and bit costs more than the whole add-compare). */
static inline double select_double(int take, double x, double y)
{
    uint64_t ux, uy, mask = (uint64_t)0 - (uint64_t)(take != 0);
    double r;
    memcpy(&ux, &x, sizeof ux);
    memcpy(&uy, &y, sizeof uy);
    ux = (ux & mask) | (uy & ~mask);
    memcpy(&r, &ux, sizeof r);
    return r;
}

/* Add-compare-select into state T at bit j: candidates through MILLER_INTO[T][0] ("a") and
 * [T][1] ("b"), branch metric aj * coefA + bj * coefB each, data-0 candidates replaced by
 * -1e300 on the forced last bit; "b" only when strictly better (xb > xa: false on NaN). */
#define ACS(T)                                                                               \
    do {                                                                                     \
        const int *ea = MILLER_INTO[T][0], *eb = MILLER_INTO[T][1];                          \
        double xa = m[ea[0]] + (aj * (double)ea[2] + bj * (double)ea[3]);                    \
        double xb = m[eb[0]] + (aj * (double)eb[2] + bj * (double)eb[3]);                    \
        if (forced) {                                                                        \
            xa = ea[1] == 0 ? neg : xa;                                                      \
            xb = eb[1] == 0 ? neg : xb;                                                      \
        }                                                                                    \
        int tb = xb > xa;                                                                    \
        nm[T] = select_double(tb, xb, xa);                                                   \
        p[T] = (uint8_t)(ea[0] ^ ((ea[0] ^ eb[0]) & -tb));                                   \
    } while (0)

/* Rows decoded together by miller_rows: their recursions are independent, so interleaving them
 * bit by bit lets the processor overlap them (one row alone is a chain of dependent selects). */
#define MILLER_BLOCK 8

/* R <= MILLER_BLOCK Miller rows (row r at a + r*n, b + r*n): ACS with predecessors
 * pred[(j*R + r)*4 + t] (scratch, 4*n*R bytes), traceback, output rows r of bits/levels and
 * (best not NULL) the survivor's path metric best[r]. */
static void miller_rows(const double *a, const double *b, int64_t R, int64_t n, int last_bit_one,
                        uint8_t *pred, uint8_t *bits, int8_t *levels, double *best)
{
    const double neg = -1e300;
    double mm[MILLER_BLOCK][4];
    for (int64_t r = 0; r < R; r++) {
        mm[r][0] = mm[r][1] = mm[r][2] = mm[r][3] = neg;
        mm[r][MILLER_INITIAL] = 0.0;
    }
    for (int64_t j = 0; j < n; j++) {
        const int forced = last_bit_one && j == n - 1;
        for (int64_t r = 0; r < R; r++) {
            const double aj = a[r * n + j], bj = b[r * n + j];
            double *m = mm[r];
            double nm[4];
            uint8_t *p = pred + (j * R + r) * 4;
            ACS(0);
            ACS(1);
            ACS(2);
            ACS(3);
            m[0] = nm[0];
            m[1] = nm[1];
            m[2] = nm[2];
            m[3] = nm[3];
        }
    }
    for (int64_t r = 0; r < R; r++) {
        int s = argmax4(mm[r]);
        if (best)
            best[r] = mm[r][s];
        uint8_t *br = bits + r * n;
        int8_t *lr = levels + 2 * r * n;
        /* traceback: step j goes from state prev to state s; the bit is the table's bit-1 test */
        for (int64_t j = n - 1; j >= 0; j--) {
            int prev = pred[(j * R + r) * 4 + s];
            int bit = MILLER_TAB[prev][1][0] == s;
            br[j] = (uint8_t)bit;
            lr[2 * j] = (int8_t)MILLER_TAB[prev][bit][1];
            lr[2 * j + 1] = (int8_t)MILLER_TAB[prev][bit][2];
            s = prev;
        }
    }
}

#endif
