"""Evidence that a short PIE frame is a reader command and not noise (the commands without a
CRC: QueryRep, NAK, QueryAdjust, ACK).

:func:`frame_evidence` scores a frame's low pulses with a matched-filter statistic against the
carrier level and noise measured in the frame's own carrier samples (before the delimiter,
between the pulses, in the quiet after the end), on a Student-t tail, less a union bound over
the pulse placements a noise frame could take (:func:`search_nats`); :func:`evidence_bound` is
the cheap version from a frame's measured levels. Values are in nats; the command block keeps a
command without CRC only when its evidence is at least ln(envelope rate x false-alarm time).
Positions are envelope-sample indices; times in envelope samples unless stated.
"""

import math
from typing import Optional

import numpy as np

from ..indexing import ix

#: frames of at most this many bits get an ``evidence`` value (the commands without a CRC:
#: QueryRep 4, NAK 8, QueryAdjust 9, ACK 18 bits); longer frames get NaN
EVIDENCE_MAX_BITS = 18
#: guard (samples) between a pulse edge and the carrier samples that measure the noise
EVIDENCE_GUARD = 1.0
#: the evidence stages of frame_evidence, tried in turn while a frame stays below the target:
#: (pre_samples in s, pre_rtcal, pre_most, per_pulse, per_gap, post_rtcal, post_most, robust);
#: with the cheap bound of PieDecoder._bound_column first, the evidence kept is the largest of
#: the 4 tests less ln 4.
EVIDENCE_STAGES = ((100e-6, 1.0, 48, 3, 1, 0.6, 8, False),
                   (0.0, 2.0, 256, 12, 8, 1.9, 256, False),
                   (400e-6, 1.0, 160, 12, 6, 1.9, 64, True))
#: carrier samples more than this many std below / above the carrier mean of the previous pass
#: are left out of the noise estimate (another command's pulses, a drop-out), EVIDENCE_PASSES
#: passes; on Gaussian noise this drops ~0.02 % of the samples (the std shrinks by < 0.5 %)
EVIDENCE_TRIM = (3.5, 5.0)
EVIDENCE_PASSES = 3
#: carrier read after a command's end, in RTcal (Gen2: T1 >= RTcal (1 - FT) - 2 us, FT <= 22 %)
EVIDENCE_POST_RTCAL = 0.6


def _spans(lo: np.ndarray, hi: np.ndarray, most):
    """Sample indices n = lo, lo + st, ... <= hi of each span (st = ceil(count / most), at most
    ``most`` (scalar or one per span) per span; empty spans give nothing) and the span of each
    index."""
    cnt = np.maximum(hi - lo + 1, 0)
    st = np.maximum(1, -(-cnt // most))
    k = -(-cnt // st)
    tot = int(k.sum())
    span = np.repeat(np.arange(lo.size), ix(k))
    first = np.cumsum(k) - k
    j = np.arange(tot) - np.repeat(first, ix(k))
    return lo[span] + j * st[span], span


#: probability that the noise std exceeds the bound :func:`evidence_bound` takes from a block's range
EVIDENCE_RANGE_P = 1e-9
#: level blocks before the delimiter's block whose smallest range gives that bound
EVIDENCE_BLOCKS = 3


def search_nats(nsym, tari, pw, delim_freedom: float, nbits=None, rtcal=None, has_tr=None,
                tari_span: Optional[float] = None):
    """ln of the number of distinct frames a noise frame could be (the union bound of
    :func:`frame_evidence`; samples units), the smaller of two counts:

    * per pulse: each of the ``nsym`` symbol pulses at one of 2 x max(1, 1.8 tari / max(pw, 1))
      resolvable positions and widths (symbol lengths 0.7-2.5 Tari, widths 0.4-1.8 PW,
      resolved to about one PW), the delimiter at one of ``delim_freedom`` widths;
    * per parameter (the statistic depends on the pulses only through start, delimiter, Tari,
      RTcal, TRcal, PW, end and the bits): Tari within ``tari_span`` and the end each resolved to
      PW / nsym (a change moves the last pulse nsym times as far), RTcal within 1.1 Tari and
      TRcal within 1.9 RTcal likewise, PW within 0.8 Tari resolved to max(0.5, PW / 4), the
      delimiter, and 2^nbits bit patterns (needs ``nbits``, ``rtcal``, ``has_tr``, ``tari_span``).
    """
    nsym = np.asarray(nsym, dtype=np.float64)
    tari = np.asarray(tari, dtype=np.float64)
    pw = np.asarray(pw, dtype=np.float64)
    ln_d = math.log(max(1.0, delim_freedom))
    per_pulse = nsym * np.log(2.0 * np.maximum(1.0, 1.8 * tari / np.maximum(pw, 1.0))) + ln_d
    if tari_span is None:
        return per_pulse
    r = nsym / np.maximum(pw, 1.0)
    ln_t = np.log(np.maximum(1.0, tari_span * r))
    ln_r = np.log(np.maximum(1.0, 1.1 * tari * r))
    ln_tr = np.where(np.asarray(has_tr, dtype=bool), np.log(np.maximum(1.0, 1.9 * np.asarray(rtcal) * r)), 0.0)
    ln_pw = np.log(np.maximum(1.0, 0.8 * tari / np.maximum(0.5, 0.25 * pw)))
    param = 2.0 * ln_t + ln_r + ln_tr + ln_pw + np.asarray(nbits) * math.log(2.0) + ln_d
    return np.minimum(per_pulse, param)


def range_quantile(n: int, p: float = EVIDENCE_RANGE_P) -> float:
    """q with P(range of n iid Gaussian samples < q sigma) <= p, from the bound
    P(range < q sigma) <= n (2 Phi(q / 2) - 1)^(n - 1) (all samples in one band of width q sigma
    starting at the smallest)."""
    from scipy.special import ndtri
    n = max(int(n), 2)
    return float(2.0 * ndtri(0.5 * (1.0 + (p / n) ** (1.0 / (n - 1)))))


def evidence_bound(vals: np.ndarray, nbits: np.ndarray, block_range: np.ndarray, q: float,
                   delim_freedom: float, tari_span: Optional[float] = None) -> np.ndarray:
    """A cheap lower bound of a frame's evidence (nats), from numbers the decoder has already.

    ``vals``: rows (start, end, delimiter, tari, rtcal, trcal, pw, high, low) of the frames:
    ``high``/``low`` are the means of the interior samples of the highs before the pulses and of
    the pulses (about K max(1, tari - pw - 2) and K max(1, pw - 2) samples for K pulses);
    ``block_range``: max - min of the envelope over a level-tracking block of n samples before
    the delimiter (NaN: unknown). With sigma <= range / ``q`` (:func:`range_quantile`: fails
    with probability <= EVIDENCE_RANGE_P; a block holding anything but carrier only widens
    it), z = (high - low) / (sigma sqrt(1 / n_low + 1 / n_high)) is, for one placement of the
    pulses on a carrier without command, at most N(0, 1); the bound is z |z| / 2 less
    :func:`search_nats` (NaN where the range is unknown)."""
    start, end, delim, tari, rtcal, trcal, pw, hi, lo = vals.T
    k = 3 + (trcal == trcal).astype(np.int64) + nbits
    n_lo = k * np.maximum(1.0, pw - 2.0)
    n_hi = k * np.maximum(1.0, tari - pw - 2.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (hi - lo) * q / (block_range * np.sqrt(1.0 / n_lo + 1.0 / n_hi))
    z = np.where(block_range > 0, z, np.where(block_range == 0, np.inf * np.sign(hi - lo), np.nan))
    return 0.5 * z * np.abs(z) - search_nats(k - 1, tari, pw, delim_freedom, nbits, rtcal, trcal == trcal, tari_span)


def _t_log_sf(t: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """ln P(T > t) for Student's t with ``nu`` degrees of freedom (the matched-filter statistic
    with the noise std estimated from nu + 1 samples); the tail's leading term where the
    probability underflows."""
    from scipy.special import betaln, stdtr
    t = np.asarray(t, dtype=np.float64)
    with np.errstate(divide="ignore"):
        p = np.log(stdtr(nu, -t))
    a = 0.5 * nu
    x = nu / (nu + t * t)
    with np.errstate(divide="ignore"):
        tail = math.log(0.5) + a * np.log(x) - np.log(a) - betaln(a, 0.5)
    return np.where(np.isfinite(p) & (p > -600.0), p, np.where(t > 0, tail, p))


def frame_evidence(buf: np.ndarray, buf0: int, rows: list, bits: list, delim_freedom: float,
                   pre_samples: float = 150.0, pre_rtcal: float = 1.0, pre_most: int = 64, per_pulse: int = 4,
                   per_gap: int = 2, post_rtcal: float = EVIDENCE_POST_RTCAL, post_most: int = 12, robust: bool = False, after: Optional[np.ndarray] = None,
                   detail: bool = False, tari_span: Optional[float] = None):
    """Evidence (nats) that each frame is a PIE command rather than noise on a carrier.

    ``buf`` holds envelope samples ``buf0``, ``buf0 + 1``, ...; ``rows``/``bits`` are
    :meth:`PieDecoder.push_frames` rows (start, end, delimiter, tari, rtcal, trcal, pw, ...) and
    bit strings. Sample n integrates positions [n - 1/2, n + 1/2).

    The frame's low pulses are rebuilt from its row: the delimiter [start, start + delimiter),
    then each symbol (data-0 = tari, RTcal, TRcal when present, then data-0 = tari or data-1 =
    RTcal - tari per bit, stretched to end at ``end``) as [symbol end - pw, symbol end). The
    carrier level ``c`` and the noise std ``sigma`` of the envelope are measured on the frame's
    own carrier samples (>= EVIDENCE_GUARD samples from every pulse edge): a window before the
    delimiter, the highs between pulses, and a window after the end (quiet carrier until T1;
    Gen2's T4 >= 2 RTcal keeps reader pulses out of 2 RTcal on either side). The pulses'
    matched-filter statistic, with o_n the overlap of sample n with its pulse,

        z = sum_n o_n (c - x_n) / (sigma sqrt(sum_n o_n^2)),

    (the denominator also holds (sum o)^2 / k for the carrier level estimated from k samples)
    follows Student's t with k - 1 degrees of freedom on a carrier without a command, for any
    one placement of the pulses. The decoder searched many placements; by the union bound over
    them (:func:`search_nats`) the expected number of noise frames per start sample whose
    statistic reaches z is <= exp(-(-ln P_t(T > z) - ln N_placements)). Returned:
    -ln P_t(T > z) - ln N_placements; a caller requires ln(start samples per false alarm) of it
    (``sdr_reader.gen2.command_block``).

    Options: ``pre_samples``/``pre_rtcal``: the carrier window before the delimiter is
    max(pre_rtcal x RTcal, pre_samples) long (and starts after ``after``, the previous frame's
    end, when given); ``post_rtcal``: the window after the end in RTcal; ``pre_most``,
    ``per_gap``, ``post_most``, ``per_pulse``: samples read at most per window / high gap /
    pulse (evenly strided beyond); ``robust``: start the noise estimate from the median and MAD
    (a window that may hold an undecoded command); the estimate then drops samples more than
    EVIDENCE_TRIM std off in EVIDENCE_PASSES passes. ``tari_span``: the decoder's accepted Tari
    range (samples) for the per-parameter count. ``detail``: also return the intermediate
    values (dict). NaN for frames of more than EVIDENCE_MAX_BITS bits, for frames whose pulse
    samples are not in ``buf`` and with fewer than 4 carrier samples; NaN samples are ignored.
    """
    nf = len(rows)
    out = np.full(nf, np.nan)
    sel = [i for i in range(nf) if len(bits[i]) <= EVIDENCE_MAX_BITS]
    if not sel or buf.size == 0:
        return out
    R = np.array([rows[i][:7] for i in sel], dtype=np.float64)
    start, end, delim, tari, rtcal, trcal, pw = R.T
    has_tr = trcal == trcal
    nb = np.array([len(bits[i]) for i in sel], dtype=np.int64)
    nh = 2 + has_tr.astype(np.int64)
    ns = nh + nb                                          # symbols per frame
    m = len(sel)
    fid = np.repeat(np.arange(m), ix(ns))
    o = np.cumsum(ns) - ns                                # first symbol of each frame
    pos = np.arange(fid.size) - o[fid]                    # symbol number within its frame
    flat_bits = np.frombuffer("".join(bits[i] for i in sel).encode("ascii"), dtype=np.uint8) == 49
    L = np.where(flat_bits[np.maximum(0, np.minimum(flat_bits.size - 1,
                                                    np.arange(fid.size) - np.repeat(o + nh - (np.cumsum(nb) - nb), ix(ns))))],
                 (rtcal - tari)[fid], tari[fid])
    L = np.where(pos == 0, tari[fid], np.where(pos == 1, rtcal[fid], L))
    L = np.where((pos == 2) & has_tr[fid], np.where(has_tr, trcal, 0.0)[fid], L)
    # cumulative length within each frame (row-wise cumsum: no rounding shared across frames)
    Lm = np.zeros((m, int(ns.max())))
    Lm[fid, pos] = L
    Cm = np.cumsum(Lm, axis=1)
    rel = Cm[fid, pos]
    tot = Cm[np.arange(m), ns - 1]
    scale = np.where(tot > 0, (end - start - delim) / np.where(tot > 0, tot, 1.0), 1.0)
    rise = start[fid] + delim[fid] + rel * scale[fid]
    fall = rise - pw[fid]
    # pulses: the delimiter of each frame, then the symbols' pulses
    pf = np.concatenate([start, fall])
    pr = np.concatenate([start + delim, rise])
    pid = np.concatenate([np.arange(m), fid])
    # carrier intervals: before the delimiter, between pulses, after the end
    g = EVIDENCE_GUARD
    prev_rise = np.concatenate([[0.0], rise[:-1]])
    prev_rise = np.where(pos == 0, (start + delim)[fid], prev_rise)
    ca = np.concatenate([start - np.maximum(pre_rtcal * rtcal, float(pre_samples)) - g, prev_rise + g, end + g])
    cb = np.concatenate([start - g, fall - g, end + np.maximum(post_rtcal * rtcal, 4.0) + g])
    if after is not None:                                 # not into the previous frame
        ca[:m] = np.maximum(ca[:m], np.asarray(after, dtype=np.float64)[np.array(sel)] + g)
    cid = np.concatenate([np.arange(m), fid, np.arange(m)])
    most = np.concatenate([np.full(m, pre_most), np.full(fid.size, per_gap), np.full(m, post_most)])
    lim = buf0 + buf.size                                 # carrier windows clipped to the buffer
    n_c, sc = _spans(np.maximum(np.ceil(ca + 0.5).astype(np.int64), buf0),
                     np.minimum(np.floor(cb - 0.5).astype(np.int64), lim - 1), most)
    n_p, sp = _spans(np.floor(pf + 0.5).astype(np.int64), np.floor(pr + 0.5).astype(np.int64), per_pulse)
    fc, fp = cid[sc], pid[sp]
    missing = np.zeros(m, dtype=bool)
    bad = (n_p < buf0) | (n_p >= lim)
    if bad.any():
        missing[fp[bad]] = True
    xc = buf[np.clip(n_c - buf0, 0, buf.size - 1)].astype(np.float64)
    xp = buf[np.clip(n_p - buf0, 0, buf.size - 1)].astype(np.float64)
    okc = xc == xc
    xc = np.where(okc, xc, 0.0)
    w = okc.astype(np.float64)
    if robust:                            # first pass: median and MAD of each frame's samples
        order = np.lexsort((np.where(okc, xc, np.inf), fc))
        cnt = np.bincount(ix(fc), weights=w, minlength=m).astype(np.int64)
        first = np.searchsorted(fc[order], np.arange(m))
        med = xc[order][np.minimum(first + cnt // 2, xc.size - 1)]
        dev = np.abs(xc - med[fc])
        order = np.lexsort((np.where(okc, dev, np.inf), fc))
        mad = dev[order][np.minimum(first + cnt // 2, xc.size - 1)]
        sr = 1.4826 * mad[fc]
        dv = xc - med[fc]
        w = np.where(okc & (dv >= -EVIDENCE_TRIM[0] * sr) & (dv <= EVIDENCE_TRIM[1] * sr), 1.0, 0.0)
    for _ in range(EVIDENCE_PASSES):      # mean/std, then again without the samples TRIM std off
        k = np.bincount(ix(fc), weights=w, minlength=m)
        s1 = np.bincount(ix(fc), weights=w * xc, minlength=m)
        s2 = np.bincount(ix(fc), weights=w * xc * xc, minlength=m)
        kk = np.maximum(k, 1.0)
        c = s1 / kk
        var = np.maximum(s2 / kk - c * c, 0.0) * kk / np.maximum(k - 1.0, 1.0)
        sigma = np.sqrt(var)
        dev = xc - c[fc]
        sf = sigma[fc]
        w = np.where(okc & (dev >= -EVIDENCE_TRIM[0] * sf) & (dev <= EVIDENCE_TRIM[1] * sf), 1.0, 0.0)
    sigma = np.maximum(sigma, 1e-6 * np.abs(c) + 1e-30)
    ov = np.minimum(pr[sp], n_p + 0.5) - np.maximum(pf[sp], n_p - 0.5)
    okp = xp == xp
    ov = np.where(okp, np.maximum(ov, 0.0), 0.0)
    d = np.bincount(ix(fp), weights=ov * (c[fp] - np.where(okp, xp, 0.0)), minlength=m)
    v = np.bincount(ix(fp), weights=ov * ov, minlength=m)
    so = np.bincount(ix(fp), weights=ov, minlength=m)
    # var of sum o_n (c_hat - x_n) on a carrier: sigma^2 (sum o^2 + (sum o)^2 / k), c_hat from k samples
    z = d / (sigma * np.sqrt(np.maximum(v + so * so / np.maximum(k, 1.0), 1e-30)))
    search = search_nats(ns, tari, pw, delim_freedom, nb, rtcal, has_tr, tari_span)
    ev = -_t_log_sf(z, np.maximum(k - 1.0, 1.0)) - search
    ev = np.where(missing | (k < 4) | (v <= 0), np.nan, ev)
    out[np.array(sel)] = ev
    if detail:
        return out, {"sel": sel, "c": c, "sigma": sigma, "n_carrier": k, "z": z, "search": search,
                     "n_pulse": np.bincount(ix(fp), minlength=m), "carrier_idx": n_c, "carrier_span": sc,
                     "carrier_used": w, "pulse_idx": n_p, "pulse_overlap": ov}
    return out
