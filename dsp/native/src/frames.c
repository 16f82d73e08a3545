/* The batched reply decoder's frame pipeline (dsp.gen2.batch._fast after the presence search
 * and the decoding primitive), compiled: one detected frame at a time, the numpy schedule's
 * decisions.
 *
 * For each frame: channel fit on the template, Viterbi over FIRST_SEGMENT_BITS bits, timing
 * refit (2 passes from ell / 3), channel refit; an EPC decodes its 16 PC bits (frame length;
 * an XPC frame stops there), refits its timing and grows on doubling segments from 32 bits
 * until a refit moves its timing by less than grow_settled_chips; then the whole frame
 * (n_total + 1 bits, the dummy 1 forced), up to final_rounds timing + channel refits (each
 * followed by a Viterbi pass unless it moved the timing by less than converged_chips, stopping
 * when the bits stand; a re-decode that breaks a CRC-16 the previous bits passed keeps them),
 * and a Miller frame locked one chip off is moved and decoded again
 * (dsp.gen2.batch._fix_chip_slip); a converged frame's eye (_Frames.eye) at its final timing
 * and what dsp.gen2.batch._finish tests it on: CRC-16 and frame length, the sample-level fine
 * fit of (h, d) on block means (_FineFit, the block data of finefit_core.h), the collision test
 * on the FIR residual's upper bound and, where that does not clear the frame, on the short-FIR
 * residual (a P <= 33 tap Toeplitz least-squares solve). _finish keeps the frames (eye rules,
 * the collided-frame rule) and builds the records.
 *
 * Precision is the numpy code's: the primitive and chip integrals complex64 (differences of
 * the primitive at the chip edges start + ell j), the channel fit float64 / complex128 sums in
 * numpy's pairwise order (np.sum of a row) with numpy's complex-by-real division (a * (1 / b)),
 * the chip-integral mean complex64 (pairwise, then times 1 / K in float32), the half-symbol
 * statistics complex128, the timing refit and the Viterbi the primitive / viterbi kernels'
 * code (shared headers). Build with -ffp-contract=off.
 *
 * Positions are float64 input-sample indices from each window's first sample; blf in Hz; the
 * chip length is ell = rate / (2 blf) input samples. Bits index 0 = the first data bit after
 * the preamble; levels are +1/-1 half-symbol levels (2 per bit) in time order.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "kernel_id.h"
#include "finefit_core.h"
#include "frame_timing.h"
#include "pairwise.h"
#include "crc16.h"
#include "viterbi_core.h"

#define FRAMES_ABI 3

DEFINE_KERNEL_ID(frames, FRAMES_ABI)

/* reply kinds (dsp.gen2.batch._KINDS order) */
enum { KIND_RN16 = 0, KIND_EPC = 1, KIND_RN16CRC = 2 };

/* per-frame outcome */
enum {
    OUT_CONVERGED = 0,      /* decoded and converged: for _finish */
    OUT_NOT_CONVERGED = 1,  /* timing still moving and bits still changing after the final rounds */
    OUT_SHORT = 2,          /* the window ends before the frame (needed_end > limit) */
    OUT_XPC = 3             /* an EPC with an XPC word: left to decode_reply */
};

/* params[] layout (the schedule constants of dsp.gen2.batch) */
enum {
    P_FIRST_SEGMENT_BITS, P_FINAL_ROUNDS, P_GROW_SEG0, P_GROW_SETTLED_CHIPS, P_CONVERGED_CHIPS,
    P_MAX_EPC_WORDS, P_FINE_BLOCKS_PER_CHIP, P_COLLISION_REL, P_COUNT
};

/* numpy's pairwise sums (pairwise.h) */
DEFINE_PAIRWISE_REAL(pw_sum, double)
DEFINE_PAIRWISE_COMPLEX(pw_sum_c128, double, double)
DEFINE_PAIRWISE_COMPLEX(pw_sum_c64, float, float)

/* ---------------------------------------------------------------- one frame */

typedef struct {
    /* the window's row of the primitive */
    const float *c;
    int64_t r0, n, lo, decim;
    double limit;                 /* usable window length (input samples) */
    /* link constants */
    double rate;
    int64_t m, kt;                /* chips per half-symbol, template chips */
    const double *q, *tchips;     /* half-symbol chip pattern (m), template chips (kt) */
    int miller;
    /* state */
    double start, blf;            /* reply start (input samples), BLF (Hz) */
    double hr, hi, dr, di;        /* channel: chip integral = ell (d + h chip) */
    int64_t nb;                   /* bits decided */
    uint8_t *bits;                /* nb bits */
    int8_t *levels;               /* 2 nb half-symbol levels */
    float *e;                     /* primitive at the edges start + ell j, j < ne, of this timing */
    int64_t ne;                   /* 0 once the timing changes */
    /* scratch (sized for the longest frame) */
    double *chips, *t1, *t2, *a, *b, *rr;
    float *zf, *wt, *mid;
    uint8_t *vscr, *pbits;
    int8_t *plevels;
} Frame;

static double ell_of(const Frame *f) { return f->rate / (2.0 * f->blf); }

static int64_t n_chips(const Frame *f) { return f->kt + 2 * f->m * f->nb; }

/* the template chips, then the decided levels times the half-symbol pattern (chips_all) */
static void fill_chips(Frame *f)
{
    memcpy(f->chips, f->tchips, sizeof(double) * (size_t)f->kt);
    double *o = f->chips + f->kt;
    for (int64_t i = 0; i < 2 * f->nb; i++)
        for (int64_t j = 0; j < f->m; j++)
            *o++ = (double)f->levels[i] * f->q[j];
}

/* the primitive at the first K + 1 chip edges of the current timing (kept until it changes) */
static void ensure_edges(Frame *f, int64_t K)
{
    if (f->ne >= K + 1)
        return;
    double ell = ell_of(f);
    for (int64_t j = f->ne; j <= K; j++)
        value_at(f->c, f->r0, f->n, f->lo, f->decim, f->start + ell * (double)j, f->e + 2 * j);
    f->ne = K + 1;
}

static void set_timing(Frame *f, double start, double blf)
{
    f->start = start;
    f->blf = blf;
    f->ne = 0;
}

/* _Frames.refit_channel: LS fit of z_k = ell (d + h c_k) over all known chips */
static void refit_channel(Frame *f)
{
    int64_t K = n_chips(f);
    fill_chips(f);
    ensure_edges(f, K);
    double ell = ell_of(f);
    double cm = pw_sum(f->chips, K) / (double)K;
    const float *e = f->e;
    for (int64_t j = 0; j < K; j++) {
        float zr = e[2 * j + 2] - e[2 * j], zi = e[2 * j + 3] - e[2 * j + 1];
        double cc = f->chips[j] - cm;
        f->t1[j] = cc * cc;
        f->t2[2 * j] = cc * (double)zr;
        f->t2[2 * j + 1] = cc * (double)zi;
        f->zf[2 * j] = zr;
        f->zf[2 * j + 1] = zi;
    }
    double den = pw_sum(f->t1, K), sr, si;
    pw_sum_c128(f->t2, K, &sr, &si);
    double s = 1.0 / (ell * den);             /* numpy's complex / real: times the reciprocal */
    f->hr = sr * s;
    f->hi = si * s;
    float mr, mi;
    pw_sum_c64(f->zf, K, &mr, &mi);        /* complex64 mean: sum, times 1 / K in float32 */
    float sk = 1.0f / (float)K;
    mr *= sk;
    mi *= sk;
    double il = 1.0 / ell;
    f->dr = (double)mr * il - f->hr * cm;
    f->di = (double)mi * il - f->hi * cm;
}

/* One half-symbol statistic: the m chip integrals from chip k0 (edge differences of the
 * primitive, complex64 widened), minus ell d, weighted by the template q and summed in
 * numpy's pairwise order (complex128). Used by decode and eye. */
static void half_symbol(const Frame *f, int64_t k0, double edr, double edi, double *hsr, double *hsi)
{
    int64_t m = f->m;
    double tmp[16];
    const float *e = f->e;
    for (int64_t j = 0; j < m; j++) {
        int64_t k = k0 + j;
        double zr = (double)(e[2 * k + 2] - e[2 * k]) - edr;
        double zi = (double)(e[2 * k + 3] - e[2 * k + 1]) - edi;
        tmp[2 * j] = zr * f->q[j];
        tmp[2 * j + 1] = zi * f->q[j];
    }
    pw_sum_c128(tmp, m, hsr, hsi);
}

/* _Frames.half_stats + viterbi_decode_batch: decide the first nbits data bits */
static void decode(Frame *f, int64_t nbits, int final)
{
    int64_t m = f->m, kt = f->kt;
    ensure_edges(f, kt + 2 * m * nbits);
    double ell = ell_of(f);
    double edr = ell * f->dr, edi = ell * f->di;
    for (int64_t i = 0; i < 2 * nbits; i++) {
        double hsr, hsi;
        half_symbol(f, kt + i * m, edr, edi, &hsr, &hsi);
        double y = hsr * f->hr - hsi * (-f->hi);        /* Re(hs conj(h)) */
        if (i % 2)
            f->b[i / 2] = y;
        else
            f->a[i / 2] = y;
    }
    if (f->miller)
        miller_rows(f->a, f->b, 1, nbits, final, f->vscr, f->bits, f->levels, NULL);
    else
        fm0_row(f->a, f->b, nbits, final, f->vscr, f->bits, f->levels);
    f->nb = nbits;
}

/* _Frames.refine_timing (the on-time edges of the first pass from the cache when it holds them) */
static void refine_timing(Frame *f, int64_t rounds, double delta0)
{
    int64_t K = n_chips(f), kf = K / 2;
    if (kf < 2 || K - kf < 2)
        return;
    fill_chips(f);
    const float *mid = NULL;
    if (f->ne >= K + 1) {
        for (int64_t i = 0; i < K + 2; i++) {
            int64_t src = i <= kf ? i : i - 1;        /* edges 0..kf, then kf..K */
            f->mid[2 * i] = f->e[2 * src];
            f->mid[2 * i + 1] = f->e[2 * src + 1];
        }
        mid = f->mid;
    }
    double st = f->start, bl = f->blf;
    refine_one(f->c, f->r0, f->n, f->lo, f->decim, K, f->chips, &st, &bl, f->rate, rounds, delta0, mid, f->wt,
               f->rr);
    set_timing(f, st, bl);
}

/* _moved: timing change in chips over nch chips (start shift + BLF drift) */
static double moved(const Frame *f, double start0, double blf0, int64_t nch)
{
    return fabs(f->start - start0) / ell_of(f) + fabs(f->blf / blf0 - 1.0) * (double)nch;
}

/* the frame's bits after the n_total-bit payload: save / restore (with their levels) */
static void save_bits(Frame *f)
{
    memcpy(f->pbits, f->bits, (size_t)f->nb);
    memcpy(f->plevels, f->levels, (size_t)(2 * f->nb));
}

static void restore_bits(Frame *f)
{
    memcpy(f->bits, f->pbits, (size_t)f->nb);
    memcpy(f->levels, f->plevels, (size_t)(2 * f->nb));
}

/* grow: decode seg bits, refit (1 pass from ell / 6) and channel, double seg, until a refit
 * moves the timing by less than settled chips over the bits still to decode */
static void grow(Frame *f, int64_t nbits, int64_t seg, double settled)
{
    while (seg < nbits) {
        decode(f, seg, 0);
        double s0 = f->start, b0 = f->blf;
        refine_timing(f, 1, 1.0 / 6.0);
        refit_channel(f);
        if (moved(f, s0, b0, 2 * f->m * (nbits - seg)) < settled)
            return;
        seg *= 2;
    }
}

/* _final_rounds for one frame (after a whole-frame decode); returns 1 when converged */
static int final_rounds(Frame *f, int64_t nbits, int settled, int64_t n_crc, int64_t rounds, double conv_chips)
{
    int64_t nch = f->kt + 2 * f->m * nbits;
    for (int64_t k = 0; k < rounds; k++) {
        double s0 = f->start, b0 = f->blf;
        if (k == 0 && !settled)
            refine_timing(f, 2, 1.0 / 3.0);      /* may start up to a third of a chip off */
        else
            refine_timing(f, 1, 1.0 / 6.0);
        refit_channel(f);
        if (moved(f, s0, b0, nch) < conv_chips)
            return 1;
        save_bits(f);
        decode(f, nbits, 1);
        int same = memcmp(f->bits, f->pbits, (size_t)nbits) == 0;
        if (!same && n_crc && crc16_ok(f->pbits, n_crc) && !crc16_ok(f->bits, n_crc)) {
            restore_bits(f);
            same = 1;
        }
        if (same)
            return 1;
    }
    return 0;
}

/* numpy's argmax of 3 float64 (the first NaN if any, else the first maximum) */
static int argmax3(const double *v)
{
    int idx = 0;
    double mp = v[0];
    if (isnan(mp))
        return 0;
    for (int i = 1; i < 3; i++) {
        if (!(v[i] <= mp)) {
            mp = v[i];
            idx = i;
            if (isnan(mp))
                break;
        }
    }
    return idx;
}

/* _Frames.chip_slip: -1/0/+1 whole-chip start shift with the largest decision-directed
 * correlation (0 for FM0) */
static int chip_slip(Frame *f)
{
    if (f->m == 1)
        return 0;
    int64_t K = n_chips(f);
    fill_chips(f);
    double cm = pw_sum(f->chips, K) / (double)K;
    double *wt = f->t1;                          /* K + 1 edge weights of the zero-mean chips */
    wt[0] = -(f->chips[0] - cm);
    for (int64_t j = 1; j < K; j++)
        wt[j] = (f->chips[j - 1] - cm) - (f->chips[j] - cm);
    wt[K] = f->chips[K - 1] - cm;
    double ell = ell_of(f), corr[3];
    for (int s = 0; s < 3; s++) {
        double ar = 0.0, ai = 0.0;
        for (int64_t j = 0; j <= K; j++) {
            float v[2];
            value_at(f->c, f->r0, f->n, f->lo, f->decim, f->start + ell * (double)(s - 1 + j), v);
            ar += (double)v[0] * wt[j];
            ai += (double)v[1] * wt[j];
        }
        corr[s] = hypot(ar, ai);
    }
    int k = argmax3(corr);
    return corr[k] > corr[1] ? k - 1 : 0;
}

/* _fix_chip_slip for one frame */
static void fix_chip_slip(Frame *f, int64_t nbits, int64_t n_crc)
{
    int slip = chip_slip(f);
    if (slip == 0)
        return;
    save_bits(f);
    set_timing(f, f->start + (double)slip * ell_of(f), f->blf);
    refit_channel(f);
    decode(f, nbits, 1);
    if (n_crc && !crc16_ok(f->bits, n_crc) && crc16_ok(f->pbits, n_crc))
        restore_bits(f);          /* the old bits' levels are data_levels(old bits): the Viterbi's own */
    refine_timing(f, 2, 1.0 / 3.0);
    refit_channel(f);
}

/* _Frames.eye: mean decision-directed half-symbol level (template and data) in noise std,
 * s2c the chip-integral noise variance per sample of chip length; tlev: the template's
 * half-symbol levels (kt / m of them). 0 when h = 0. */
static double eye(Frame *f, const double *tlev, double s2c)
{
    int64_t m = f->m, nt = f->kt / m, nh = nt + 2 * f->nb;
    ensure_edges(f, nh * m);
    double ell = ell_of(f);
    double edr = ell * f->dr, edi = ell * f->di;
    double ah = hypot(f->hr, f->hi);
    if (!(ah > 0))
        return 0.0;
    double inv = 1.0 / ah;                    /* conj(h) / |h|: numpy's complex / real */
    double ur = f->hr * inv, ui = -f->hi * inv;
    for (int64_t i = 0; i < nh; i++) {
        double hsr, hsi;
        half_symbol(f, i * m, edr, edi, &hsr, &hsi);
        double lv = (double)(i < nt ? tlev[i] : f->levels[i - nt]);
        f->t1[i] = lv * (hsr * ur - hsi * ui);
    }
    double sig_h = sqrt((double)m * s2c * ell / 2.0);
    return pw_sum(f->t1, nh) / (double)nh / sig_h;
}

/* ---------------------------------------------------------------- _finish's checks */

/* fin[FIN_COUNT i ..]: the fine fit and the collision test's residual ratio of frame i */
enum { FIN_HR, FIN_HI, FIN_DR, FIN_DI, FIN_RV1, FIN_RATIO, FIN_COUNT };

/* flags[i]: _finish's keep inputs of frame i (bits) */
enum {
    FLAG_FIT_OK = 1,     /* the fine fit spans at least 4 blocks (_FineFit.ok) */
    FLAG_CRC_OK = 2,     /* the payload's CRC-16 passes (always set for an RN16, which has none) */
    FLAG_LEN_OK = 4,     /* the decided PC gives the decoded frame length (always set but for an EPC) */
    FLAG_COLLIDED = 8,   /* the collision test flags the frame (bound, then the FIR residual) */
    FLAG_FIR = 16        /* the FIR residual was computed (the bound did not clear the frame) */
};

/* np.maximum of two float64: NaN if either is NaN */
static double np_maximum(double a, double b)
{
    if (isnan(a))
        return a;
    if (isnan(b))
        return b;
    return a >= b ? a : b;
}

/* numpy's floor_divide of float64 (npy_divmod's quotient; b != 0) */
static double np_floor_divide(double a, double b)
{
    double mod = fmod(a, b);
    double div = (a - mod) / b;
    if (mod != 0.0 && ((b < 0) != (mod < 0)))
        div -= 1.0;
    if (div == 0.0)
        return copysign(0.0, a / b);
    double fl = floor(div);
    if (div - fl > 0.5)
        fl += 1.0;
    return fl;
}

/* Python's floor division of integers (b > 0) */
static int64_t floor_div_i64(int64_t a, int64_t b)
{
    int64_t q = a / b;
    return (a % b != 0 && a < 0) ? q - 1 : q;
}

/* dsp.gen2.batch.epc_frame_bits_rows of one decided frame (nb > 16 bits): payload bits incl.
 * CRC, from its PC's length field (at most max_words words) and XPC indicators */
static int64_t epc_frame_bits(const uint8_t *bits, int64_t max_words)
{
    int64_t words = 0;
    for (int i = 0; i < 5; i++)
        words = 2 * words + bits[i];
    if (words > max_words)
        words = max_words;
    int64_t n_x = bits[6] ? (bits[16] ? 2 : 1) : 0;
    return 16 + 16 * n_x + 16 * words + 16;
}

/* reply._collided (dsp.gen2.batch._collided_rows) of one frame: residual ratio, |h|^2 of the
 * fine fit, noise variance s2, frame and noise-reference lengths (samples) */
static int collided(double ratio, double h_abs2, double s2, double n_frame, double n_noise, double rel)
{
    double excess = (ratio - 1.0) * s2;
    double limit = 1.0 + 4.0 * sqrt(1.0 / np_maximum(n_frame, 1.0)) + (4.0 * 1.3) / sqrt(np_maximum(n_noise, 1.0));
    return isfinite(ratio) && ratio > limit && excess > rel * h_abs2;
}

/* Scratch of the fine fit: the chip levels' cumulative sums (Kmax + 1) and per-block arrays
 * for up to cap blocks (grown when a frame needs more). */
typedef struct {
    int64_t kmax, cap;
    double *mem, *cum, *wv, *cc, *xc;
    float *segs;
} FineScratch;

static int fine_reserve(FineScratch *s, int64_t nb)
{
    if (nb <= s->cap && s->mem)
        return 1;
    int64_t cap = nb > 2 * s->cap ? nb : 2 * s->cap;
    double *mem = (double *)realloc(s->mem, sizeof(double) * (size_t)(s->kmax + 1 + 5 * cap));
    if (!mem)
        return 0;
    s->mem = mem;
    s->cap = cap;
    s->cum = mem;
    s->wv = s->cum + s->kmax + 1;
    s->cc = s->wv + cap;
    s->xc = s->cc + cap;                      /* 2 cap: complex */
    s->segs = (float *)(s->xc + 2 * cap);      /* 2 cap floats: complex64 */
    return 1;
}

/* Solves the P x P system G y = b (two right-hand sides, b and y n x 2 row-major) by Gaussian
 * elimination with partial pivoting (the first largest |pivot|, as LAPACK's); G and b are
 * overwritten. Returns 0 when a pivot is exactly 0 (numpy's LinAlgError). */
static int solve_2rhs(double *G, double *b, int64_t P)
{
    for (int64_t k = 0; k < P; k++) {
        int64_t p = k;
        double best = fabs(G[k * P + k]);
        for (int64_t i = k + 1; i < P; i++)
            if (fabs(G[i * P + k]) > best) {
                best = fabs(G[i * P + k]);
                p = i;
            }
        if (best == 0.0)
            return 0;
        if (p != k) {
            for (int64_t j = 0; j < P; j++) {
                double t = G[k * P + j];
                G[k * P + j] = G[p * P + j];
                G[p * P + j] = t;
            }
            for (int j = 0; j < 2; j++) {
                double t = b[2 * k + j];
                b[2 * k + j] = b[2 * p + j];
                b[2 * p + j] = t;
            }
        }
        double inv = 1.0 / G[k * P + k];
        for (int64_t i = k + 1; i < P; i++) {
            double l = G[i * P + k] * inv;
            if (l == 0.0)
                continue;
            for (int64_t j = k + 1; j < P; j++)
                G[i * P + j] -= l * G[k * P + j];
            b[2 * i] -= l * b[2 * k];
            b[2 * i + 1] -= l * b[2 * k + 1];
        }
    }
    for (int64_t k = P - 1; k >= 0; k--) {
        double yr = b[2 * k], yi = b[2 * k + 1];
        for (int64_t j = k + 1; j < P; j++) {
            yr -= G[k * P + j] * b[2 * j];
            yi -= G[k * P + j] * b[2 * j + 1];
        }
        b[2 * k] = yr / G[k * P + k];
        b[2 * k + 1] = yi / G[k * P + k];
    }
    return 1;
}

#define FIR_HALF_MAX 16

/* _FineFit.fir for one frame: the short-FIR (2 L + 1 taps, L <= FIR_HALF_MAX) residual variance
 * per input sample of the block means (block sums segs times 1 / Dk) on the model's mean chip
 * levels wv, both centred (cm = mean of wv, sm = mean block sum); rv1 (the single-tap residual)
 * when the frame has too few blocks for the FIR (nb <= 2 L + 6) or its Gram matrix is singular. */
static double fir_residual(FineScratch *s, int64_t nb, int64_t Dk, int64_t L, double cm, double smr, double smi,
                           double rv1)
{
    if (L < 0 || L > FIR_HALF_MAX)
        return rv1;                            /* the caller clamps L; the buffers below hold FIR_HALF_MAX */
    int64_t P = 2 * L + 1;
    double nv = (double)nb;
    if (!(nv > (double)(P + 1 + 4)))
        return rv1;
    double inv = 1.0 / (double)Dk;            /* numpy's complex / int: times the reciprocal */
    double mr = smr * inv, mi = smi * inv;
    const double *wv = s->wv;
    const float *sg = s->segs;
    double *cc = s->cc, *xc = s->xc;
    double xx = 0.0;
    for (int64_t n = 0; n < nb; n++) {
        cc[n] = wv[n] - cm;
        xc[2 * n] = (double)sg[2 * n] * inv - mr;
        xc[2 * n + 1] = (double)sg[2 * n + 1] * inv - mi;
        xx += xc[2 * n] * xc[2 * n] + xc[2 * n + 1] * xc[2 * n + 1];
    }
    double rk[2 * FIR_HALF_MAX + 1], G[(2 * FIR_HALF_MAX + 1) * (2 * FIR_HALF_MAX + 1)];
    double bk[2 * (2 * FIR_HALF_MAX + 1)], y[2 * (2 * FIR_HALF_MAX + 1)];
    for (int64_t k = 0; k < P; k++) {          /* lag-k autocorrelation of cc */
        double a = 0.0;
        for (int64_t n = 0; n + k < nb; n++)
            a += cc[n + k] * cc[n];
        rk[k] = a;
    }
    for (int64_t k = -L; k <= L; k++) {        /* cross-correlation: sum xc[n + k] cc[n] */
        double ar = 0.0, ai = 0.0;
        int64_t n0 = k < 0 ? -k : 0, n1 = k < 0 ? nb : nb - k;
        for (int64_t n = n0; n < n1; n++) {
            ar += xc[2 * (n + k)] * cc[n];
            ai += xc[2 * (n + k) + 1] * cc[n];
        }
        bk[2 * (k + L)] = ar;
        bk[2 * (k + L) + 1] = ai;
    }
    double reg = 1e-12 * np_maximum(rk[0], 1e-300);
    for (int64_t i = 0; i < P; i++)
        for (int64_t j = 0; j < P; j++)
            G[i * P + j] = rk[i > j ? i - j : j - i] + (i == j ? reg : 0.0);
    memcpy(y, bk, sizeof(double) * (size_t)(2 * P));
    if (!solve_2rhs(G, y, P))
        return rv1;
    double fit = 0.0;                          /* Re(sum conj(bk) coef) */
    for (int64_t k = 0; k < P; k++)
        fit += bk[2 * k] * y[2 * k] + bk[2 * k + 1] * y[2 * k + 1];
    double rss = xx - fit;
    return np_maximum(rss, 0.0) / np_maximum(nv - (double)(2 * L + 2), 1.0) * (double)Dk;
}

/* What dsp.gen2.batch._finish computes for one converged frame (its decision: nb = n_total + 1
 * bits): the keep inputs (CRC, frame length), _FineFit's single-tap LS fit of (h, d) on block
 * means (block length D = max(ell // blocks_per_chip, 1) input samples, from floor(start) to
 * ceil(start + ell K), K the frame's chips; h, d per input sample, rv1 the residual variance
 * per input sample), the collision test on the FIR residual's upper bound
 * (_FineFit.fir_upper) and, where the bound does not clear the frame (and its fit, CRC and
 * length are good), on the FIR residual itself. Window x (decim > 1; NULL with decim == 1,
 * where the block sums come from the primitive) of xlen input samples; s2 its noise variance
 * per sample, n_noise its noise reference's length. Writes out[FIN_COUNT] (NaN where not
 * computed: a frame under 4 blocks) and returns its FLAG_* bits; -1 without memory.
 * Differences from numpy that change no kept frame: the FIR runs on every frame the bound does
 * not clear (numpy: only those whose eye also passes), and a singular Gram matrix falls back to
 * the single-tap residual for that frame alone (numpy's LinAlgError: for its whole group; with
 * the 1e-12 diagonal load it does not occur for a frame with any signal). */
static int finish(Frame *f, int kind, int64_t nt, int64_t max_words, const float *x, int64_t xlen, double s2,
                  double n_noise, double blocks_per_chip, double collision_rel, FineScratch *fs, double *out)
{
    int flags = 0;
    if (kind == KIND_RN16 || crc16_ok(f->bits, nt))
        flags |= FLAG_CRC_OK;
    if (kind != KIND_EPC || epc_frame_bits(f->bits, max_words) == nt)
        flags |= FLAG_LEN_OK;
    for (int k = 0; k < FIN_COUNT; k++)
        out[k] = NAN;
    int64_t K = n_chips(f);
    double ell = ell_of(f);
    double end = f->start + ell * (double)K;
    if (!(fabs(f->start) < 1e15 && fabs(end) < 1e15))
        return flags;
    int64_t i0 = (int64_t)floor(f->start);
    if (i0 < 0)
        i0 = 0;
    int64_t i1 = (int64_t)ceil(end);
    if (i1 > xlen)
        i1 = xlen;
    int64_t Dk = (int64_t)np_floor_divide(ell, blocks_per_chip);
    if (Dk < 1)
        Dk = 1;
    int64_t nb = floor_div_i64(i1 - i0, Dk);
    int64_t L = (int64_t)fmin(ceil(ell / (double)Dk / 2.0), (double)FIR_HALF_MAX);
    if (nb < 4)
        return flags;
    if (!fine_reserve(fs, nb))
        return -1;
    fill_chips(f);
    double *cum = fs->cum;                    /* np.cumsum of the chips, 0 first */
    cum[0] = 0.0;
    for (int64_t j = 0; j < K; j++)
        cum[j + 1] = cum[j] + f->chips[j];
    FineSums s;
    finefit_frame(cum, K, f->start, ell, i0, nb, Dk, f->decim, f->c, f->r0, f->n, f->lo, x, fs->wv, fs->segs, &s);
    /* single-tap LS fit (numpy's complex / real: times the reciprocal) */
    double nv = (double)nb, rn = 1.0 / nv;
    double cm = s.sw / nv;
    double smr = s.sxr * rn, smi = s.sxi * rn;
    double den = s.sww - s.sw * cm;
    double hr = 0.0, hi = 0.0;
    if (den > 0) {
        double rd = 1.0 / den;
        hr = (s.sxwr - s.sxr * cm) * rd;
        hi = (s.sxwi - s.sxi * cm) * rd;
    }
    double dr = smr - hr * cm, di = smi - hi * cm;
    double am = hypot(smr, smi), ah = hypot(hr, hi);
    double rss = s.sxx - nv * (am * am) - (ah * ah) * den;
    double rD = 1.0 / (double)Dk;
    out[FIN_HR] = hr * rD;
    out[FIN_HI] = hi * rD;
    out[FIN_DR] = dr * rD;
    out[FIN_DI] = di * rD;
    double rv1 = np_maximum(rss, 0.0) / np_maximum(nv - 2.0, 1.0) / (double)Dk;
    out[FIN_RV1] = rv1;
    flags |= FLAG_FIT_OK;
    /* collision test: the FIR residual's upper bound first (_FineFit.fir_upper) */
    double fh = hypot(out[FIN_HR], out[FIN_HI]), h2 = fh * fh;
    double n_frame = ell * (double)K;
    double upper = rv1 * np_maximum(nv - 2.0, 1.0) / np_maximum(nv - (double)(2 * L + 2), 1.0) * 1.01;
    double ratio = upper / s2;
    int col = collided(ratio, h2, s2, n_frame, n_noise, collision_rel);
    if (col && (flags & FLAG_CRC_OK) && (flags & FLAG_LEN_OK)) {
        flags |= FLAG_FIR;
        ratio = fir_residual(fs, nb, Dk, L, cm, smr, smi, rv1) / s2;
        col = collided(ratio, h2, s2, n_frame, n_noise, collision_rel);
    }
    out[FIN_RATIO] = ratio;
    if (col)
        flags |= FLAG_COLLIDED;
    return flags;
}

/* whether the window holds the frame's first nbits (needed_end <= limit) */
static int fits(const Frame *f, int64_t nbits)
{
    double end = f->start + ell_of(f) * (double)(f->kt + 2 * f->m * nbits) + 2.0 * (double)f->decim;
    return f->limit >= end;
}

/* reply._epc_frame_bits of a decoded PC: payload bits incl. CRC (-1 with an XPC) */
static int64_t epc_total_bits(const uint8_t *pc, int64_t max_words)
{
    if (pc[6])
        return -1;
    int64_t words = 0;
    for (int i = 0; i < 5; i++)
        words = 2 * words + pc[i];
    if (words > max_words)
        words = max_words;
    return 16 + 16 * words + 16;
}

/* the whole schedule of one frame; returns its outcome (n_total set when decoded) */
static int run_frame(Frame *f, int kind, const double *params, int64_t max_bits, int64_t *n_total)
{
    int64_t first = (int64_t)params[P_FIRST_SEGMENT_BITS];
    refit_channel(f);
    decode(f, first, 0);
    refine_timing(f, 2, 1.0 / 3.0);
    refit_channel(f);
    int64_t nt;
    if (kind == KIND_EPC) {
        if (!fits(f, 16))
            return OUT_SHORT;
        decode(f, 16, 0);
        nt = epc_total_bits(f->bits, (int64_t)params[P_MAX_EPC_WORDS]);
        if (nt < 0)
            return OUT_XPC;
    } else {
        nt = kind == KIND_RN16CRC ? 32 : 16;
    }
    *n_total = nt;
    if (nt + 1 > max_bits || !fits(f, nt + 1))
        return OUT_SHORT;
    if (kind == KIND_EPC) {      /* the PC is known: refit timing on it, then grow to the frame */
        refine_timing(f, 2, 1.0 / 3.0);
        refit_channel(f);
        grow(f, nt + 1, (int64_t)params[P_GROW_SEG0], params[P_GROW_SETTLED_CHIPS]);
    }
    decode(f, nt + 1, 1);
    int64_t n_crc = kind == KIND_RN16 ? 0 : nt;
    if (!final_rounds(f, nt + 1, kind == KIND_EPC, n_crc, (int64_t)params[P_FINAL_ROUNDS],
                      params[P_CONVERGED_CHIPS]))
        return OUT_NOT_CONVERGED;
    fix_chip_slip(f, nt + 1, n_crc);
    return OUT_CONVERGED;
}

/* Scratch doubles/floats/bytes of a call: sized by the longest frame (max_bits data bits). */
static size_t scratch_bytes(int64_t Kmax, int64_t max_bits)
{
    size_t d = (size_t)(Kmax + 1) * 4 + 2 * (size_t)max_bits + (size_t)REFINE_EDGES(Kmax);
    size_t fl = 2 * (size_t)(Kmax + 1) + 2 * (size_t)Kmax + (size_t)REFINE_EDGES(Kmax) + 2 * (size_t)REFINE_EDGES(Kmax);
    size_t by = 4 * (size_t)max_bits + 8 + 3 * (size_t)max_bits;
    return d * sizeof(double) + fl * sizeof(float) + by;
}

/* Decode F detected frames (see the file comment).
 *
 * Primitive: c (nc complex64), rows/ns/lo (n_windows int64), decim, limit (n_windows float64:
 * BatchPrimitive.limit). Frame i: window sel[i], kind[i] (0 rn16, 1 epc, 2 rn16crc), start[i]
 * and blf[i] (the search's peak; updated in place to the final timing). Link: rate (Hz), m
 * (chips per half-symbol: 1 FM0, else Miller), q (m float64), tchips (kt float64 template
 * chips), tlev (kt / m float64 template half-symbol levels); s2c[i] the frame's chip-integral
 * noise variance (per sample of chip length). Fine fit: lens (n_windows int64) the windows'
 * lengths (input samples), addr (n_windows int64 addresses of the complex64 windows; read only
 * with decim > 1, may be NULL with decim == 1), s2[i] the frame's noise variance per input
 * sample and n_noise[i] its noise reference's length. params: P_COUNT float64 (schedule and
 * fine-fit constants, see the enum). Outputs per frame: outcome[i] (OUT_*), n_total[i] (payload
 * bits incl. CRC, when decoded), hd[4 i ..] (h re, im, d re, im of the chip-level fit),
 * eye_out[i] (converged frames, else NaN), bits[i max_bits ..] (n_total + 1 bits incl. the
 * dummy 1), levels[2 i max_bits ..], fin[FIN_COUNT i ..] (converged frames' fine fit and
 * residual ratio, else NaN) and flags[i] (FLAG_* bits, 0 unless converged).
 * Returns 0, -1 on bad sizes or a frame naming no window / a span past c (nothing decided),
 * -2 without scratch memory or when the trellis tables disagree with the closed forms.
 */
int frames_run(const float *c, int64_t nc, const int64_t *rows, const int64_t *ns, const int64_t *lo,
               int64_t n_windows, int64_t decim, const double *limit, int64_t F, const int64_t *sel,
               const int32_t *kind, double *start, double *blf, double rate, int64_t m, const double *q,
               const double *tchips, const double *tlev, int64_t kt, const double *s2c, const double *params,
               int64_t max_bits, const int64_t *lens, const int64_t *addr, const double *s2,
               const double *n_noise, int32_t *outcome, int64_t *n_total, double *hd, double *eye_out,
               uint8_t *bits, int8_t *levels, double *fin, int32_t *flags)
{
    if (decim < 1 || m < 1 || m > 8 || kt < 4 || kt % m || max_bits < 33 || F < 0
        || params[P_FIRST_SEGMENT_BITS] < 1 || params[P_FIRST_SEGMENT_BITS] > 16 || params[P_GROW_SEG0] < 1
        || !(params[P_FINE_BLOCKS_PER_CHIP] > 0) || (decim > 1 && !addr))
        return -1;
    for (int64_t i = 0; i < F; i++) {
        int64_t w = sel[i];
        if (w < 0 || w >= n_windows || rows[w] < 0 || ns[w] < 0 || rows[w] + ns[w] + 2 > nc
            || kind[i] < KIND_RN16 || kind[i] > KIND_RN16CRC || lens[w] < 0 || (decim > 1 && !addr[w]))
            return -1;
    }
    if (!fm0_tab_ok() || !miller_into_ok())
        return -2;
    int64_t Kmax = kt + 2 * m * max_bits;
    char *mem = (char *)malloc(scratch_bytes(Kmax, max_bits));
    if (!mem)
        return -2;
    Frame f;
    memset(&f, 0, sizeof f);
    double *dp = (double *)mem;
    f.chips = dp; dp += Kmax + 1;
    f.t1 = dp; dp += Kmax + 1;
    f.t2 = dp; dp += 2 * (Kmax + 1);
    f.a = dp; dp += max_bits;
    f.b = dp; dp += max_bits;
    f.rr = dp; dp += REFINE_EDGES(Kmax);
    float *fp = (float *)dp;
    f.e = fp; fp += 2 * (Kmax + 1);
    f.zf = fp; fp += 2 * Kmax;
    f.wt = fp; fp += REFINE_EDGES(Kmax);
    f.mid = fp; fp += 2 * REFINE_EDGES(Kmax);
    uint8_t *bp = (uint8_t *)fp;
    f.vscr = bp; bp += 4 * max_bits + 8;
    f.pbits = bp; bp += max_bits;
    f.plevels = (int8_t *)bp;
    f.c = c;
    f.decim = decim;
    f.rate = rate;
    f.m = m;
    f.kt = kt;
    f.q = q;
    f.tchips = tchips;
    f.miller = m > 1;
    FineScratch fs;
    memset(&fs, 0, sizeof fs);
    fs.kmax = Kmax;
    int rc = 0;
    for (int64_t i = 0; i < F; i++) {
        int64_t w = sel[i];
        f.r0 = rows[w];
        f.n = ns[w];
        f.lo = lo[w];
        f.limit = limit[w];
        f.nb = 0;
        f.bits = bits + i * max_bits;
        f.levels = levels + 2 * i * max_bits;
        f.hr = f.hi = f.dr = f.di = 0.0;
        set_timing(&f, start[i], blf[i]);
        n_total[i] = 0;
        outcome[i] = run_frame(&f, kind[i], params, max_bits, n_total + i);
        eye_out[i] = outcome[i] == OUT_CONVERGED ? eye(&f, tlev, s2c[i]) : NAN;
        flags[i] = 0;
        for (int k = 0; k < FIN_COUNT; k++)
            fin[FIN_COUNT * i + k] = NAN;
        if (outcome[i] == OUT_CONVERGED) {
            const float *x = decim > 1 ? (const float *)(intptr_t)addr[w] : NULL;
            flags[i] = finish(&f, kind[i], n_total[i], (int64_t)params[P_MAX_EPC_WORDS], x, lens[w], s2[i],
                              n_noise[i], params[P_FINE_BLOCKS_PER_CHIP], params[P_COLLISION_REL], &fs,
                              fin + FIN_COUNT * i);
            if (flags[i] < 0) {
                rc = -2;
                break;
            }
        }
        start[i] = f.start;
        blf[i] = f.blf;
        hd[4 * i] = f.hr;
        hd[4 * i + 1] = f.hi;
        hd[4 * i + 2] = f.dr;
        hd[4 * i + 3] = f.di;
    }
    free(fs.mem);
    free(mem);
    return rc;
}
