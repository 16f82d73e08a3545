/* One reply candidate of dsp.gen2.reply.decode_reply (``_decode_candidate``), compiled.
 *
 * From a timing/BLF hypothesis on a window (masked or not): the channel fit on the template, the
 * decision-directed decode on doubling segments (``_Frame.grow``), the frame length (EPC: from
 * the PC), the whole-frame refit rounds, the Miller chip-slip step, the final channel refit,
 * the sample-level fit on block means with its short-FIR residual, and the eye. The
 * validity tests and the ReplyDecode fields stay with the caller. Every step is the Python
 * code's, in its order and with its formulas (reply_frame.h, viterbi_core.h); sums are
 * sequential where numpy's are pairwise (last-bit differences). Positions: input samples
 * from the window's first sample.
 *
 * Returns CAND_OK (outputs filled), CAND_TRUNCATED (the window ends inside the frame: the bits
 * that fit decoded as reply._truncated does), CAND_PYTHON (a path this kernel leaves to the
 * Python code: an XPC, a frame longer than max_bits) or CAND_ERROR (bad size, no memory).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "kernel_id.h"
#include "reply_frame.h"
#include "viterbi_core.h"
#include "crc16.h"

#define CANDIDATE_ABI 3
#define CAND_OK 0
#define CAND_PYTHON 1
#define CAND_ERROR -1
#define CAND_TRUNCATED 2

#define KIND_RN16 0
#define KIND_EPC 1
#define KIND_RN16CRC 2

DEFINE_KERNEL_ID(candidate, CANDIDATE_ABI)

/* the decoding state of the candidate (reply._Frame) */
typedef struct {
    const double *c, *y;            /* the window's reply.Primitive */
    const double *mc, *my;          /* its mask's cumulative / block usable counts (NULL: unmasked) */
    const uint8_t *mask;            /* 0/1 per input sample (NULL: unmasked) */
    int64_t n, decim;
    double limit;                   /* last position covered (input samples) */
    double rate;
    int64_t m;                      /* chips per half-symbol: 1 FM0, 2/4/8 Miller */
    double q[8];                    /* the half-symbol chip pattern */
    int64_t kt;                     /* template chips (pilot + preamble) */
    const double *tmpl_chips;
    double start, blf;              /* reply start (first template chip), BLF (Hz) */
    double h[2], d[2], rv;          /* channel fit (reply._Frame.fit): h, d, residual variance */
    int64_t n_bits;                 /* decided bits */
    uint8_t *bits;
    int8_t *levels;                 /* 2 n_bits half-symbol levels */
    double *chips;                  /* kt + 2 m n_bits chips */
    double *a, *b;                  /* Viterbi inputs */
    int64_t cap;                    /* capacity of bits / a / b (bits), levels (2 cap) */
    uint8_t *scratch;               /* survivor states / predecessors */
} frame_t;

static double ell_of(const frame_t *f) { return f->rate / (2.0 * f->blf); }

/* template chips followed by the decided levels expanded by the pattern q; returns the count */
static int64_t chips_all(frame_t *f)
{
    memcpy(f->chips, f->tmpl_chips, sizeof(double) * (size_t)f->kt);
    int64_t k = f->kt;
    for (int64_t i = 0; i < 2 * f->n_bits; i++)
        for (int64_t j = 0; j < f->m; j++)
            f->chips[k++] = (double)f->levels[i] * f->q[j];
    return k;
}

/* reply.Primitive.lengths's count at position u (input samples): mc[i] + (v - i) my[i],
 * v = u / decim clipped to [0, n] (value128_at's real twin) */
static double usable_at(const frame_t *f, double u)
{
    if (isnan(u))
        return NAN;
    double v = u / (double)f->decim;
    if (v < 0.0) v = 0.0;
    if (v > (double)f->n) v = (double)f->n;
    int64_t i = (int64_t)v;
    return f->mc[i] + (v - (double)i) * f->my[i];
}

/* usable length L[j] of chips k0 .. k0 + k - 1 (reply.Primitive.lengths of a masked window) */
static void chip_lengths(const frame_t *f, double start, double ell, int64_t k0, int64_t k, double *L)
{
    double prev = usable_at(f, start + ell * (double)k0);
    for (int64_t j = 0; j < k; j++) {
        double cur = usable_at(f, start + ell * (double)(k0 + j + 1));
        L[j] = cur - prev;
        prev = cur;
    }
}

/* channel_fit.fit_channel with one usable length per chip: the normal equations of
 * min sum |z - L d - L c h|^2 in (d, h); out as fit_channel_ls */
static int refit_masked(const frame_t *f, int64_t K, double *out)
{
    if (K < 2)
        return -1;
    double *z = (double *)malloc(sizeof(double) * 3 * (size_t)K);
    if (!z)
        return -2;
    double *L = z + 2 * K, ell = ell_of(f);
    chip_z128(f->c, f->y, f->n, (double)f->decim, f->start, ell, 0, K, z);
    chip_lengths(f, f->start, ell, 0, K, L);
    const double *c = f->chips;
    double s11 = 0.0, s12 = 0.0, s22 = 0.0, b1r = 0.0, b1i = 0.0, b2r = 0.0, b2i = 0.0;
    for (int64_t j = 0; j < K; j++) {
        double ll = L[j] * L[j], lc = L[j] * c[j];
        s11 += ll;
        s12 += ll * c[j];
        s22 += ll * c[j] * c[j];
        b1r += L[j] * z[2 * j];
        b1i += L[j] * z[2 * j + 1];
        b2r += lc * z[2 * j];
        b2i += lc * z[2 * j + 1];
    }
    double det = s11 * s22 - s12 * s12, m = s11 * s22 > 1e-300 ? s11 * s22 : 1e-300;
    double hr, hi, dr, di;
    if (det <= 1e-12 * m) {
        hr = hi = 0.0;
        dr = s11 > 0 ? b1r / s11 : 0.0;
        di = s11 > 0 ? b1i / s11 : 0.0;
    } else {
        dr = (s22 * b1r - s12 * b2r) / det;
        di = (s22 * b1i - s12 * b2i) / det;
        hr = (s11 * b2r - s12 * b1r) / det;
        hi = (s11 * b2i - s12 * b1i) / det;
    }
    double rss = 0.0;
    for (int64_t j = 0; j < K; j++) {
        double rr = z[2 * j] - L[j] * (dr + hr * c[j]), ri = z[2 * j + 1] - L[j] * (di + hi * c[j]);
        rss += rr * rr + ri * ri;
    }
    out[0] = hr; out[1] = hi; out[2] = dr; out[3] = di;
    out[4] = rss / (double)(K - 2 > 1 ? K - 2 : 1);
    free(z);
    return 0;
}

static int refit(frame_t *f)
{
    int64_t K = chips_all(f);
    double out[5];
    int rc = f->mc ? refit_masked(f, K, out)
                   : rf_refit(f->c, f->y, f->n, f->decim, f->start, ell_of(f), f->chips, K, out);
    if (rc)
        return rc;
    f->h[0] = out[0]; f->h[1] = out[1]; f->d[0] = out[2]; f->d[1] = out[3]; f->rv = out[4];
    return 0;
}

static int refine(frame_t *f)
{
    int64_t K = chips_all(f);
    return rf_refine(f->c, f->y, f->n, f->decim, f->chips, K, &f->start, &f->blf, f->rate, 2);
}

/* _Frame.decode: Viterbi over the first nb bits (the last one forced to 1 when final) */
static int decode(frame_t *f, int64_t nb, int final)
{
    double *L = NULL;                       /* a masked window: the data chips' usable lengths */
    if (f->mc) {
        int64_t k = 2 * f->m * nb;
        L = (double *)malloc(sizeof(double) * (size_t)(k > 0 ? k : 1));
        if (!L)
            return -2;
        chip_lengths(f, f->start, ell_of(f), f->kt, k, L);
    }
    int rc = rf_half_stats(f->c, f->y, f->n, f->decim, f->start, ell_of(f), f->kt, f->m, nb, f->q,
                           f->d[0], f->d[1], f->h[0], f->h[1], f->a, f->b, L);
    free(L);
    if (rc)
        return rc;
    if (f->m == 1)
        fm0_row(f->a, f->b, nb, final, f->scratch, f->bits, f->levels);
    else
        miller_rows(f->a, f->b, 1, nb, final, f->scratch, f->bits, f->levels, NULL);
    f->n_bits = nb;
    return 0;
}

static double needed_end(const frame_t *f, int64_t nb)
{
    return f->start + ell_of(f) * (double)(f->kt + 2 * f->m * nb) + 2.0 * (double)f->decim;
}

/* _Frame.grow: decode n_bits on doubling segments from seg, timing + channel refit between;
 * returns the last segment length, or < 0 on an error */
static int64_t grow(frame_t *f, int64_t n_bits, int final, int64_t seg)
{
    for (;;) {
        int64_t nb = n_bits < seg ? n_bits : seg;
        if (decode(f, nb, final && nb == n_bits))
            return -1;
        if (nb == n_bits)
            return seg;
        double start0 = f->start, blf0 = f->blf;
        if (refine(f) || refit(f))
            return -1;
        double n_left = (double)(2 * f->m * (n_bits - nb));
        double moved = fabs(f->start - start0) / ell_of(f) + fabs(f->blf / blf0 - 1.0) * n_left;
        seg = moved < 0.03 ? n_bits : seg * 2;
    }
}

/* reply._epc_frame_bits: payload bits incl. the CRC, XPC words (n_x) */
static int64_t epc_frame_bits(const uint8_t *bits, int64_t n_have, int64_t max_words, int64_t *n_x)
{
    int64_t words = 0;
    for (int i = 0; i < 5; i++)
        words = 2 * words + bits[i];
    if (words > max_words)
        words = max_words;
    *n_x = 0;
    if (bits[6])
        *n_x = (n_have > 16 && bits[16]) ? 2 : 1;
    return 16 + 16 * *n_x + 16 * words + 16;
}

/* _Frame.chip_slip: -1/0/+1 whole-chip shift with the largest |decision-directed correlation| */
static int chip_slip(frame_t *f)
{
    if (f->m == 1)
        return 0;
    int64_t K = chips_all(f);
    double mean = 0.0;
    for (int64_t k = 0; k < K; k++) mean += f->chips[k];
    mean /= (double)K;
    double ell = ell_of(f), corr[3];
    for (int s = -1; s <= 1; s++) {
        double cr = 0.0, ci = 0.0;
        for (int64_t e = 0; e <= K; e++) {
            /* edge weights of the mean-removed chips: -c0, c_{e-1} - c_e, c_{K-1} (zeros skipped) */
            double w = e == 0 ? -(f->chips[0] - mean)
                     : e == K ? f->chips[K - 1] - mean
                     : (f->chips[e - 1] - mean) - (f->chips[e] - mean);
            if (w == 0.0)
                continue;
            double v[2];
            value128_at(f->c, f->y, f->n, (double)f->decim, f->start + ell * (double)(s + e), v);
            cr += v[0] * w;
            ci += v[1] * w;
        }
        corr[s + 1] = hypot(cr, ci);
    }
    int k = 0;
    for (int i = 1; i < 3; i++)
        if (corr[i] > corr[k] || (isnan(corr[i]) && !isnan(corr[k]))) k = i;
    return corr[k] > corr[1] ? k - 1 : 0;
}

/* te.miller_levels(bits, last_level, last_bit=1) into levels (2 n) */
static void miller_levels(const uint8_t *bits, int64_t n, int last_level, int8_t *levels)
{
    int64_t inv = 0;                    /* inversions before the first half of bit j */
    int prev = 1;
    for (int64_t j = 0; j < n; j++) {
        if (bits[j] == 0 && prev == 0)
            inv++;                      /* a 0 -> 0 symbol boundary */
        int first = (inv % 2 == 0) ? last_level : -last_level;
        levels[2 * j] = (int8_t)first;
        levels[2 * j + 1] = (int8_t)(bits[j] ? -first : first);
        if (bits[j])
            inv++;                      /* the mid-symbol inversion of a data-1 */
        prev = bits[j];
    }
}

/* numpy's 1-D float64 mean over n values (sequential) */
static double mean_d(const double *v, int64_t n)
{
    double s = 0.0;
    for (int64_t i = 0; i < n; i++) s += v[i];
    return s / (double)n;
}

/* Solve the P x P symmetric system G x = b (real) for the real and imaginary parts of b by
 * Gaussian elimination with partial pivoting (numpy.linalg.solve's LU); 0, or -1 when G is
 * singular. G and b are overwritten. */
static int solve_sym(double *G, double *br, double *bi, int64_t P)
{
    for (int64_t k = 0; k < P; k++) {
        int64_t p = k;
        for (int64_t i = k + 1; i < P; i++)
            if (fabs(G[i * P + k]) > fabs(G[p * P + k])) p = i;
        if (G[p * P + k] == 0.0 || !isfinite(G[p * P + k]))
            return -1;
        if (p != k) {
            for (int64_t j = 0; j < P; j++) {
                double t = G[k * P + j]; G[k * P + j] = G[p * P + j]; G[p * P + j] = t;
            }
            double t = br[k]; br[k] = br[p]; br[p] = t;
            t = bi[k]; bi[k] = bi[p]; bi[p] = t;
        }
        for (int64_t i = k + 1; i < P; i++) {
            double l = G[i * P + k] / G[k * P + k];
            for (int64_t j = k; j < P; j++)
                G[i * P + j] -= l * G[k * P + j];
            br[i] -= l * br[k];
            bi[i] -= l * bi[k];
        }
    }
    for (int64_t k = P - 1; k >= 0; k--) {
        double sr = br[k], si = bi[k];
        for (int64_t j = k + 1; j < P; j++) {
            sr -= G[k * P + j] * br[j];
            si -= G[k * P + j] * bi[j];
        }
        br[k] = sr / G[k * P + k];
        bi[k] = si / G[k * P + k];
    }
    return 0;
}

/* channel_fit.fir_fit_residual_var of the block means seg (complex, nb) on the model wv (nb),
 * 2 L + 1 taps: residual variance per block, NaN when too few blocks or singular */
static double fir_residual(const double *seg, const double *wv, int64_t nb, int64_t L)
{
    int64_t P = 2 * L + 1;
    if (nb <= 2 * L + 2 + 4)
        return NAN;
    double *buf = (double *)malloc(sizeof(double) * (size_t)(3 * nb + P * P + 3 * P));
    if (!buf)
        return NAN;
    double *xr = buf, *xi = buf + nb, *wc = buf + 2 * nb, *G = buf + 3 * nb, *br = G + P * P, *bi = br + P,
           *r = bi + P;
    double mr = 0.0, mi = 0.0;
    for (int64_t i = 0; i < nb; i++) { mr += seg[2 * i]; mi += seg[2 * i + 1]; }
    mr /= (double)nb; mi /= (double)nb;
    double mw = mean_d(wv, nb);
    for (int64_t i = 0; i < nb; i++) {
        xr[i] = seg[2 * i] - mr;
        xi[i] = seg[2 * i + 1] - mi;
        wc[i] = wv[i] - mw;
    }
    for (int64_t k = 0; k < P; k++) {
        double s = 0.0;
        for (int64_t i = k; i < nb; i++) s += wc[i] * wc[i - k];
        r[k] = s;
    }
    for (int64_t i = 0; i < P; i++)
        for (int64_t j = 0; j < P; j++)
            G[i * P + j] = r[i > j ? i - j : j - i];
    double ridge = 1e-12 * (G[0] > 1e-300 ? G[0] : 1e-300);
    for (int64_t i = 0; i < P; i++) G[i * P + i] += ridge;
    for (int64_t t = 0; t < P; t++) {
        int64_t k = t - L;
        double sr = 0.0, si = 0.0;
        if (k >= 0)
            for (int64_t i = k; i < nb; i++) { sr += xr[i] * wc[i - k]; si += xi[i] * wc[i - k]; }
        else
            for (int64_t i = 0; i < nb + k; i++) { sr += xr[i] * wc[i - k]; si += xi[i] * wc[i - k]; }
        br[t] = sr;
        bi[t] = si;
    }
    double b0r[33], b0i[33];
    memcpy(b0r, br, sizeof(double) * (size_t)P);
    memcpy(b0i, bi, sizeof(double) * (size_t)P);
    double out = NAN;
    if (solve_sym(G, br, bi, P) == 0) {
        double xx = 0.0, bc = 0.0;
        for (int64_t i = 0; i < nb; i++) xx += xr[i] * xr[i] + xi[i] * xi[i];
        for (int64_t t = 0; t < P; t++) bc += b0r[t] * br[t] + b0i[t] * bi[t];   /* Re(conj(b) . coef) */
        double rss = xx - bc;
        out = (rss > 0.0 ? rss : 0.0) / (double)(nb - (2 * L + 2));
    }
    free(buf);
    return out;
}

/* reply._sample_level_fit of the frame's K chips on the window x (complex64, len_x samples):
 * out h, d (complex), residual variance per input sample; 0, 1 (fewer than 4 blocks: no fit),
 * or -1 (no memory). A masked window keeps the blocks whose samples are all usable (n_blocks:
 * those kept). */
static int sample_level_fit(const frame_t *f, const float *x, int64_t len_x, int64_t K, double *out,
                            int64_t *n_blocks)
{
    double ell = ell_of(f);
    double fs = floor(f->start);
    int64_t i0 = fs > 0.0 ? (int64_t)fs : 0;
    double e = ceil(f->start + ell * (double)K);
    int64_t i1 = e < (double)len_x ? (int64_t)e : len_x;
    int64_t D = (int64_t)floor(ell / 6.0);             /* FINE_BLOCKS_PER_CHIP */
    if (D < 1) D = 1;
    int64_t nb = (i1 - i0) / D;
    *n_blocks = nb;
    if (nb < 4)
        return 1;
    double *seg = (double *)malloc(sizeof(double) * (size_t)(3 * nb));
    if (!seg)
        return -1;
    double *wv = seg + 2 * nb;
    /* block means (complex128 accumulation of the complex64 samples) */
    for (int64_t j = 0; j < nb; j++) {
        double sr = 0.0, si = 0.0;
        const float *xb = x + 2 * (i0 + j * D);
        for (int64_t i = 0; i < D; i++) { sr += xb[2 * i]; si += xb[2 * i + 1]; }
        seg[2 * j] = sr / (double)D;
        seg[2 * j + 1] = si / (double)D;
    }
    /* te.chips_to_waveform(chips, rate / D, blf, nb, t0 = (start - i0) / rate), "average" */
    double rate_d = f->rate / (double)D, tc = 1.0 / (2.0 * f->blf), t0 = (f->start - (double)i0) / f->rate;
    double prev = 0.0;
    double cum_k = 0.0;                                 /* cum[k] for the current k */
    int64_t k_have = 0;
    for (int64_t j = 0; j <= nb; j++) {
        double p = ((double)j / rate_d - t0) / tc;
        if (p < 0.0) p = 0.0;
        if (p > (double)K) p = (double)K;
        int64_t k = (int64_t)floor(p);
        if (k > K - 1) k = K - 1;
        while (k_have < k) cum_k += f->chips[k_have++];    /* positions only increase */
        double prim = cum_k + (p - (double)k) * f->chips[k];
        if (j)
            wv[j - 1] = (prim - prev) * (rate_d * tc);
        prev = prim;
    }
    double fit[5];
    if (f->mask) {
        int64_t kept = 0;
        for (int64_t j = 0; j < nb; j++) {
            const uint8_t *mb = f->mask + i0 + j * D;
            int all = 1;
            for (int64_t i = 0; i < D; i++) all &= mb[i] != 0;
            if (!all)
                continue;
            seg[2 * kept] = seg[2 * j];
            seg[2 * kept + 1] = seg[2 * j + 1];
            wv[kept++] = wv[j];
        }
        /* wv sits after seg: move it next to the compacted block means */
        memmove(seg + 2 * kept, wv, sizeof(double) * (size_t)kept);
        wv = seg + 2 * kept;
        nb = kept;
        *n_blocks = nb;
        if (nb < 4) {
            free(seg);
            return 1;
        }
    }
    fit_channel_ls(wv, seg, nb, mean_d(wv, nb), 1.0, fit);    /* channel_fit.fit_channel(seg, wv, 1.0) */
    double half = ceil(ell / (double)D / 2.0);
    int64_t L = (int64_t)(half < 16.0 ? half : 16.0);
    double rv = fir_residual(seg, wv, nb, L);
    rv = isfinite(rv) ? rv * (double)D : fit[4] * (double)D;
    out[0] = fit[0]; out[1] = fit[1]; out[2] = fit[2]; out[3] = fit[3]; out[4] = rv;
    free(seg);
    return 0;
}

/* _Frame.stats's eye over the whole frame (template levels + decided levels) with the chip
 * fit (h, d): mean(l * Re(hs conj(h) / |h|)) / sqrt(m s2 ell / 2); 0 when h = 0 */
static double eye_of(frame_t *f, const int8_t *tmpl_levels, int64_t n_tl, double s2)
{
    double ah = hypot(f->h[0], f->h[1]);
    if (ah == 0.0)
        return 0.0;
    double ell = ell_of(f);
    int64_t nl = n_tl + 2 * f->n_bits, m = f->m;
    double *z = (double *)malloc(sizeof(double) * 2 * (size_t)(nl * m));
    if (!z)
        return NAN;
    chip_z128(f->c, f->y, f->n, (double)f->decim, f->start, ell, 0, nl * m, z);
    double *L = NULL;
    if (f->mc) {
        L = (double *)malloc(sizeof(double) * (size_t)(nl * m > 0 ? nl * m : 1));
        if (!L) {
            free(z);
            return NAN;
        }
        chip_lengths(f, f->start, ell, 0, nl * m, L);
    }
    double ur = f->h[0] / ah, ui = -f->h[1] / ah, acc = 0.0;
    for (int64_t i = 0; i < nl; i++) {
        double hr = 0.0, hi = 0.0;
        for (int64_t j = 0; j < m; j++) {
            double lk = L ? L[i * m + j] : ell;
            hr += (z[2 * (i * m + j)] - lk * f->d[0]) * f->q[j];
            hi += (z[2 * (i * m + j) + 1] - lk * f->d[1]) * f->q[j];
        }
        double l = (double)(i < n_tl ? tmpl_levels[i] : f->levels[i - n_tl]);
        acc += l * (hr * ur - hi * ui);
    }
    if (L) {                                  /* the mean usable chip length (reply._Frame.stats) */
        ell = mean_d(L, nl * m);
        free(L);
    }
    free(z);
    return acc / (double)nl / sqrt((double)m * s2 * ell / 2.0);
}

/* reply._truncated: decode the whole data bits that fit in the window (doubling segments from
 * 8, a timing and channel refit, a last decode and refit); returns the bits decoded (0: none
 * fit, the frame keeps what it had), or < 0 on an error */
static int64_t truncate_frame(frame_t *f)
{
    double per_bit = 2.0 * (double)f->m * ell_of(f);
    double avail = floor((f->limit - 2.0 * (double)f->decim - (f->start + ell_of(f) * (double)f->kt)) / per_bit);
    if (!(avail >= 1.0))
        return 0;
    int64_t n_avail = (int64_t)avail;
    if (n_avail > f->cap)
        return -1;
    if (grow(f, n_avail, 0, 8) < 0 || refine(f) || refit(f) || decode(f, n_avail, 0) || refit(f))
        return -1;
    return n_avail;
}

/*
 * Inputs: the window's reply.Primitive (c, y, n, decim, limit; mc, my, mask of a masked window,
 * else NULL) and samples x (complex64, len_x); rate; kind (KIND_*); m; the template (tmpl_chips kt, tmpl_levels n_tl); pre_last
 * (the preamble's last level: Miller's data levels start from it); start, blf (the
 * hypothesis); seg0 (the first segment, from the detection statistic); s2c (chip-integral
 * noise variance per sample); max_words (EPC); max_bits (capacity of bits_out).
 * Outputs: fo[0..9] = start, blf, chip-fit h (re, im), d (re, im), eye, fine h (re, im),
 * fine d (re, im), fine residual variance per sample (NaN: no fine fit), so fo has 12 entries;
 * io[0..3] = n_total (payload bits incl. CRC), n_x (XPC words), levels decided (2 (n_total + 1)),
 * blocks of the sample-level fit;
 * bits_out (n_total + 1 bits), levels_out (2 (n_total + 1)).
 */
int candidate_decode(const double *c, const double *y, int64_t n, int64_t decim, double limit,
                     const double *mc, const double *my, const uint8_t *mask,
                     const float *x, int64_t len_x, double rate, int64_t kind, int64_t m,
                     const double *tmpl_chips, int64_t kt, const int8_t *tmpl_levels, int64_t n_tl, int64_t pre_last,
                     double start, double blf, int64_t seg0, double s2c, int64_t max_words, int64_t max_bits,
                     double *fo, int64_t *io, uint8_t *bits_out, int8_t *levels_out)
{
    if (n < 1 || decim < 1 || m < 1 || m > 8 || kt < 1 || max_bits < 17 || seg0 < 1 || kind < 0 || kind > 2)
        return CAND_ERROR;
    if (!fm0_tab_ok() || !miller_into_ok())
        return CAND_ERROR;                                  /* the trellis tables disagree */
    frame_t f;
    memset(&f, 0, sizeof f);
    if ((mc == NULL) != (my == NULL) || (mc == NULL) != (mask == NULL))
        return CAND_ERROR;
    f.c = c; f.y = y; f.mc = mc; f.my = my; f.mask = mask; f.n = n; f.decim = decim; f.limit = limit; f.rate = rate; f.m = m; f.kt = kt;
    f.tmpl_chips = tmpl_chips; f.start = start; f.blf = blf;
    for (int64_t j = 0; j < m; j++) f.q[j] = (j % 2 == 0) ? 1.0 : -1.0;
    int64_t cap = max_bits;
    size_t nchips = (size_t)(kt + 2 * m * cap);
    f.bits = bits_out;
    f.levels = levels_out;
    f.chips = (double *)malloc(sizeof(double) * nchips);
    f.a = (double *)malloc(sizeof(double) * 2 * (size_t)cap);
    f.scratch = (uint8_t *)malloc((size_t)(4 * cap + 8));
    uint8_t *prev_bits = (uint8_t *)malloc((size_t)cap);
    if (!f.chips || !f.a || !f.scratch || !prev_bits) {
        free(f.chips); free(f.a); free(f.scratch); free(prev_bits);
        return CAND_ERROR;
    }
    f.b = f.a + cap;
    f.cap = cap;
    int rc = CAND_PYTHON;
    int64_t n_total = kind == KIND_RN16CRC ? 32 : 16, n_x = 0, seg;
    int sized = kind == KIND_EPC;
    if (refit(&f))
        goto done;
    if (limit < needed_end(&f, n_total))
        goto cut;
    seg = grow(&f, n_total, !sized, seg0);
    if (seg < 0)
        goto done;
    if (kind == KIND_EPC) {
        if (f.bits[6])
            goto done;                                      /* XPC: the Python path */
        n_total = epc_frame_bits(f.bits, f.n_bits, max_words, &n_x);
        if (n_total + 1 > cap)
            goto done;
        if (limit < needed_end(&f, n_total + 1))
            goto cut;
        if (grow(&f, n_total, 1, seg) < 0)
            goto done;
    } else {
        if (limit < needed_end(&f, n_total + 1))
            goto cut;
        if (decode(&f, n_total + 1, 1))
            goto done;
    }
    /* whole-frame refit rounds */
    for (int r = 0; r < 3; r++) {
        if (refine(&f) || refit(&f))
            goto done;
        int64_t nb_prev = f.n_bits;
        memcpy(prev_bits, f.bits, (size_t)nb_prev);
        if (decode(&f, n_total + 1, 1))
            goto done;
        if (sized) {
            int64_t nx_new;
            int64_t n_new = epc_frame_bits(f.bits, f.n_bits, max_words, &nx_new);
            if (n_new != n_total && n_new + 1 <= cap && limit >= needed_end(&f, n_new + 1)) {
                n_total = n_new;
                n_x = nx_new;
                if (decode(&f, n_total + 1, 1))
                    goto done;
                continue;
            }
        }
        if (nb_prev == f.n_bits && memcmp(prev_bits, f.bits, (size_t)nb_prev) == 0)
            break;
    }
    if (n_x)
        goto done;                                          /* an XPC appeared: the Python path */
    int slip = chip_slip(&f);
    if (slip) {
        int64_t nb_old = f.n_bits;
        memcpy(prev_bits, f.bits, (size_t)nb_old);
        f.start += (double)slip * ell_of(&f);
        if (refit(&f) || decode(&f, n_total + 1, 1))
            goto done;
        if (kind != KIND_RN16 && !crc16_ok(f.bits, n_total) && crc16_ok(prev_bits, n_total)) {
            memcpy(f.bits, prev_bits, (size_t)nb_old);
            f.n_bits = nb_old;
            miller_levels(f.bits, f.n_bits, (int)pre_last, f.levels);
        }
        if (refine(&f))
            goto done;
    }
    if (refit(&f))
        goto done;
    int64_t K = chips_all(&f), n_blocks = 0;
    double fine[5] = {0.0, 0.0, 0.0, 0.0, 0.0};
    int fr = sample_level_fit(&f, x, len_x, K, fine, &n_blocks);
    if (fr < 0)
        goto done;
    fo[0] = f.start; fo[1] = f.blf;
    fo[2] = f.h[0]; fo[3] = f.h[1]; fo[4] = f.d[0]; fo[5] = f.d[1];
    fo[6] = eye_of(&f, tmpl_levels, n_tl, s2c);
    if (fr == 0) {
        fo[7] = fine[0]; fo[8] = fine[1]; fo[9] = fine[2]; fo[10] = fine[3]; fo[11] = fine[4];
    } else {
        fo[7] = fo[8] = fo[9] = fo[10] = fo[11] = NAN;
    }
    io[0] = n_total; io[1] = n_x; io[2] = 2 * f.n_bits; io[3] = n_blocks;
    rc = CAND_OK;
    goto done;
cut:
    /* the window ends inside the frame: reply._truncated (start, blf, the chip fit, the eye
     * over the levels the frame holds (io[2] of them), io[0] the bits that fit, 0: none) */
    int64_t n_cut = truncate_frame(&f);
    if (n_cut < 0)
        goto done;
    fo[0] = f.start; fo[1] = f.blf;
    fo[2] = f.h[0]; fo[3] = f.h[1]; fo[4] = f.d[0]; fo[5] = f.d[1];
    fo[6] = eye_of(&f, tmpl_levels, n_tl, s2c);
    fo[7] = fo[8] = fo[9] = fo[10] = fo[11] = NAN;
    io[0] = n_cut; io[1] = 0; io[2] = 2 * f.n_bits; io[3] = 0;
    rc = CAND_TRUNCATED;
done:
    free(f.chips); free(f.a); free(f.scratch); free(prev_bits);
    return rc;
}
