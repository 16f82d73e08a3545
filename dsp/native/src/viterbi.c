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

#include "kernel_id.h"
#include "viterbi_core.h"

#define VITERBI_ABI 2

DEFINE_KERNEL_ID(viterbi, VITERBI_ABI)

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

/* Scratch bytes viterbi_decode_batch needs for frames of n bits. */
int64_t viterbi_scratch_len(int64_t n)
{
    return n < 1 ? 1 : 4 * n * MILLER_BLOCK + 1;
}

/* Decode W frames of n bits (n >= 1). miller: 0 FM0, 1 Miller (M2/M4/M8 share the trellis).
 * scratch: at least viterbi_scratch_len(n) bytes. best: NULL, or W doubles receiving each Miller
 * frame's final path metric (the scalar decoder's; FM0 leaves it untouched: its numpy metric
 * is a pairwise sum this kernel does not reproduce). Returns 0, -1 on bad sizes, -2 when the closed forms
 * or the Miller transition list disagree with the tables (nothing written in either case). */
int viterbi_decode_batch(const double *a, const double *b, int64_t W, int64_t n, int miller,
                         int last_bit_one, uint8_t *scratch, int64_t scratch_len,
                         uint8_t *bits, int8_t *levels, double *best)
{
    if (W < 0 || n < 1 || scratch_len < viterbi_scratch_len(n))
        return -1;
    if (!miller) {
        if (!fm0_tab_ok())
            return -2;
        for (int64_t w = 0; w < W; w++)
            fm0_row(a + w * n, b + w * n, n, last_bit_one, scratch, bits + w * n, levels + 2 * w * n);
        return 0;
    }
    if (!miller_into_ok())
        return -2;
    for (int64_t w = 0; w < W; w += MILLER_BLOCK) {
        int64_t R = W - w < MILLER_BLOCK ? W - w : MILLER_BLOCK;
        miller_rows(a + w * n, b + w * n, R, n, last_bit_one, scratch, bits + w * n, levels + 2 * w * n,
                    best ? best + w : NULL);
    }
    return 0;
}
