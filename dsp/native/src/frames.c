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
 * (dsp.gen2.batch._fix_chip_slip); a converged frame's eye (_Frames.eye) at its final timing.
 * What is left (fine fit, CRC / collision / keep rules) is dsp.gen2.batch._finish's, in numpy,
 * on the frames this kernel returns converged.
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

#include "frame_timing.h"
#include "viterbi_core.h"

#ifndef SRC_HASH
#define SRC_HASH 0ULL
#endif

#define FRAMES_ABI 2

int frames_abi(void) { return FRAMES_ABI; }
unsigned long long frames_src_hash(void) { return SRC_HASH; }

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
    P_MAX_EPC_WORDS, P_COUNT
};

/* ---------------------------------------------------------------- numpy's pairwise sums */

/* np.sum of n float64 (numpy's pairwise summation: blocks of up to 128 with 8 accumulators) */
static double pw_sum(const double *a, int64_t n)
{
    if (n < 8) {
        double s = -0.0;
        for (int64_t i = 0; i < n; i++)
            s += a[i];
        return s;
    }
    if (n <= 128) {
        double r[8];
        int64_t i;
        for (int j = 0; j < 8; j++)
            r[j] = a[j];
        for (i = 8; i < n - (n % 8); i += 8)
            for (int j = 0; j < 8; j++)
                r[j] += a[i + j];
        double s = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++)
            s += a[i];
        return s;
    }
    int64_t n2 = n / 2;
    n2 -= n2 % 8;
    return pw_sum(a, n2) + pw_sum(a + n2, n - n2);
}

/* np.sum of complex values, nf = 2 x count interleaved floats of type T (numpy's complex
 * pairwise summation: 4 complex accumulators per block of up to 64) */
#define DEFINE_PW_COMPLEX(NAME, T)                                                          \
    static void NAME(const T *x, int64_t nf, T *sr, T *si)                                  \
    {                                                                                       \
        if (nf < 8) {                                                                       \
            T a = (T)-0.0, b = (T)-0.0;                                                     \
            for (int64_t i = 0; i < nf; i += 2) {                                           \
                a += x[i];                                                                  \
                b += x[i + 1];                                                              \
            }                                                                               \
            *sr = a;                                                                        \
            *si = b;                                                                        \
            return;                                                                         \
        }                                                                                   \
        if (nf <= 128) {                                                                    \
            T r[8];                                                                         \
            int64_t i;                                                                      \
            for (int j = 0; j < 8; j++)                                                     \
                r[j] = x[j];                                                                \
            for (i = 8; i < nf - (nf % 8); i += 8)                                          \
                for (int j = 0; j < 8; j++)                                                 \
                    r[j] += x[i + j];                                                       \
            T a = (r[0] + r[2]) + (r[4] + r[6]), b = (r[1] + r[3]) + (r[5] + r[7]);         \
            for (; i < nf; i += 2) {                                                        \
                a += x[i];                                                                  \
                b += x[i + 1];                                                              \
            }                                                                               \
            *sr = a;                                                                        \
            *si = b;                                                                        \
            return;                                                                         \
        }                                                                                   \
        int64_t n2 = nf / 2;                                                                \
        n2 -= n2 % 8;                                                                       \
        T ar, ai, br, bi;                                                                   \
        NAME(x, n2, &ar, &ai);                                                              \
        NAME(x + n2, nf - n2, &br, &bi);                                                    \
        *sr = ar + br;                                                                      \
        *si = ai + bi;                                                                      \
    }

DEFINE_PW_COMPLEX(pw_sum_c128, double)
DEFINE_PW_COMPLEX(pw_sum_c64, float)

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
    pw_sum_c128(f->t2, 2 * K, &sr, &si);
    double s = 1.0 / (ell * den);             /* numpy's complex / real: times the reciprocal */
    f->hr = sr * s;
    f->hi = si * s;
    float mr, mi;
    pw_sum_c64(f->zf, 2 * K, &mr, &mi);        /* complex64 mean: sum, times 1 / K in float32 */
    float sk = 1.0f / (float)K;
    mr *= sk;
    mi *= sk;
    double il = 1.0 / ell;
    f->dr = (double)mr * il - f->hr * cm;
    f->di = (double)mi * il - f->hi * cm;
}

/* _Frames.half_stats + viterbi_decode_batch: decide the first nbits data bits */
static void decode(Frame *f, int64_t nbits, int final)
{
    int64_t m = f->m, kt = f->kt;
    ensure_edges(f, kt + 2 * m * nbits);
    double ell = ell_of(f);
    double edr = ell * f->dr, edi = ell * f->di;
    double tmp[16];
    const float *e = f->e;
    for (int64_t i = 0; i < 2 * nbits; i++) {
        for (int64_t j = 0; j < m; j++) {
            int64_t k = kt + i * m + j;
            double zr = (double)(e[2 * k + 2] - e[2 * k]) - edr;
            double zi = (double)(e[2 * k + 3] - e[2 * k + 1]) - edi;
            tmp[2 * j] = zr * f->q[j];
            tmp[2 * j + 1] = zi * f->q[j];
        }
        double hsr, hsi;
        pw_sum_c128(tmp, 2 * m, &hsr, &hsi);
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

/* crc.crc16_gen2_ok of the first n bits (residue 0x1D0F; False below 16 bits) */
static int crc16_ok(const uint8_t *bits, int64_t n)
{
    if (n < 16)
        return 0;
    unsigned reg = 0xFFFF;
    for (int64_t i = 0; i < n; i++) {
        unsigned fb = ((reg >> 15) & 1u) ^ (bits[i] & 1u);
        reg = (reg << 1) & 0xFFFFu;
        if (fb)
            reg ^= 0x1021u;
    }
    return reg == 0x1D0F;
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
    double tmp[16];
    const float *e = f->e;
    for (int64_t i = 0; i < nh; i++) {
        for (int64_t j = 0; j < m; j++) {
            int64_t k = i * m + j;
            double zr = (double)(e[2 * k + 2] - e[2 * k]) - edr;
            double zi = (double)(e[2 * k + 3] - e[2 * k + 1]) - edi;
            tmp[2 * j] = zr * f->q[j];
            tmp[2 * j + 1] = zi * f->q[j];
        }
        double hsr, hsi;
        pw_sum_c128(tmp, 2 * m, &hsr, &hsi);
        double lv = (double)(i < nt ? tlev[i] : f->levels[i - nt]);
        f->t1[i] = lv * (hsr * ur - hsi * ui);
    }
    double sig_h = sqrt((double)m * s2c * ell / 2.0);
    return pw_sum(f->t1, nh) / (double)nh / sig_h;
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
 * noise variance (per sample of chip length). params: P_COUNT float64 (schedule constants, see
 * the enum). Outputs per frame: outcome[i] (OUT_*), n_total[i] (payload bits incl. CRC, when
 * decoded), hd[4 i ..] (h re, im, d re, im), eye_out[i] (converged frames, else NaN),
 * bits[i max_bits ..] (n_total + 1 bits incl. the dummy 1) and levels[2 i max_bits ..].
 * Returns 0, -1 on bad sizes or a frame naming no window / a span past c (nothing decided),
 * -2 without scratch memory or when the trellis tables disagree with the closed forms.
 */
int frames_run(const float *c, int64_t nc, const int64_t *rows, const int64_t *ns, const int64_t *lo,
               int64_t n_windows, int64_t decim, const double *limit, int64_t F, const int64_t *sel,
               const int32_t *kind, double *start, double *blf, double rate, int64_t m, const double *q,
               const double *tchips, const double *tlev, int64_t kt, const double *s2c, const double *params,
               int64_t max_bits, int32_t *outcome, int64_t *n_total, double *hd, double *eye_out, uint8_t *bits,
               int8_t *levels)
{
    if (decim < 1 || m < 1 || m > 8 || kt < 4 || kt % m || max_bits < 33 || F < 0
        || params[P_FIRST_SEGMENT_BITS] < 1 || params[P_FIRST_SEGMENT_BITS] > 16 || params[P_GROW_SEG0] < 1)
        return -1;
    for (int64_t i = 0; i < F; i++) {
        int64_t w = sel[i];
        if (w < 0 || w >= n_windows || rows[w] < 0 || ns[w] < 0 || rows[w] + ns[w] + 2 > nc
            || kind[i] < KIND_RN16 || kind[i] > KIND_RN16CRC)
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
        start[i] = f.start;
        blf[i] = f.blf;
        hd[4 * i] = f.hr;
        hd[4 * i + 1] = f.hi;
        hd[4 * i + 2] = f.dr;
        hd[4 * i + 3] = f.di;
    }
    free(mem);
    return 0;
}
