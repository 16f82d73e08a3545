"""Gen2 tag-reply detection and decoding from a window of carrier-removed IQ.

Entry point: :func:`decode_reply`. Input is the complex baseband that follows a reader
command (index 0 = the command's end), with the carrier leakage measured before the reply
already subtracted, at any sample rate (fractional samples per chip are fine), plus the link
parameters taken from the Query (encoding, TRext, nominal BLF, RTcal).

Algorithm (all loops are over grid candidates, chips or bits, never over samples):

1. **Integrate-and-dump primitive.** The window is boxcar-decimated by ``D`` (only when
   more than 24 samples per chip remain; the block upstream already decimated the stream)
   and its cumulative sum, interpolated linearly, gives the
   integral of x between any two fractional sample positions; a chip's matched-filter output
   is the difference at its two edges (``chip_integrals``).
2. **Presence detection + coarse search.** The pilot+preamble template is correlated over a
   grid of reply starts (step 1/6 chip) covering T1's full range plus margin and BLF over
   +-``blf_range`` (default +-22 %, step <= 0.25 / template chips), then refined on a finer
   local grid. The statistic ``S = |sum c_k z_k|^2 / (sum c_k^2 var(z))`` is exponential
   with mean 1 per candidate under noise alone, so the threshold ``ln(N_candidates / pfa)``
   bounds the per-window false-alarm probability by ``pfa`` (union bound; default 1e-3).
3. **Coherent sequence detection.** h and the residual DC d are fitted on the template; the
   half-symbol statistics ``Re((H - ell d sum q) conj h)`` feed the FM0 / Miller Viterbi
   decoder (``viterbi.py``). Decoding grows in segments (8, 16, 32, ... bits): after each
   segment the reply start and BLF are re-estimated from the whole known-so-far waveform
   (decision-directed early/on/late correlations of the front and back halves of the span,
   whose triangle peaks give the timing at two points, hence start and BLF; one
   correlation evaluation per pass) and h, d are refitted, so timing is tracked through the
   frame and a BLF error of several percent costs nothing.
4. **Final refit.** Timing, BLF and (d, h) are refitted over the complete frame (pilot,
   preamble, data, dummy), the Viterbi pass is repeated with the refit channel, h and d come
   from a least-squares fit of the exact waveform model on block means of about 6 blocks
   per chip (``_sample_level_fit``),
   and the frame's bits are parsed: RN16, or PC (+ XPC_W1/W2 when XI/XEB are set) + EPC of
   the length given in the PC + CRC-16.
5. **Validity.** A frame-level test (the mean decision-directed "eye" over all half-symbols,
   in noise standard deviations, must exceed a threshold that noise alone reaches with
   probability < 1e-4 given stage 2) rejects noise that slipped past step 2. A collision is
   flagged when the residual power after the refit exceeds the noise measured before the
   reply both significantly and by more than 20 % of the tag's own power (an
   interferer within about 7 dB of the tag). Only a CRC-passing, non-collided, complete frame
   yields ``epc``; an RN16 is reported only when detected, complete and not collided.

Positions are fractional *input* sample indices relative to the window's first sample.
"""

from dataclasses import dataclass, field
from typing import Optional, Sequence, Tuple

import numpy as np

from ..crc import bits_to_int, crc16_gen2_ok
from . import tag_encoding as te
from .channel_fit import (ChannelFit, block_sum_noise_var, fir_fit_residual_var, fit_channel, phase_rad,
                          robust_noise_var, rssi_dbfs, snr_db)
from .viterbi import viterbi_decode
from ..native import candidate as native_candidate
from ..native import primitive as native_primitive

#: (DR, BLF upper bound Hz, FT) rows of the Gen2 tag BLF tolerance table (phy-reference.md s.2)
_FT_TABLE_DR8 = ((107e3, 0.04), (160e3, 0.07), (256e3, 0.10), (320e3, 0.12), (465e3, 0.19))
_FT_TABLE_DR643 = ((107e3, 0.05), (160e3, 0.07), (256e3, 0.10), (320e3, 0.12), (640e3, 0.22))

SAMPLES_PER_CHIP_TARGET = 24.0
#: a residual above the noise by this fraction of |h|^2 flags a collision (a second reply
#: within about 7 dB of the tag; model mismatch at very high SNR stays below it)
COLLISION_REL = 0.2


def blf_tolerance(blf_hz: float, dr: Optional[float] = None) -> float:
    """Gen2 tag BLF tolerance FT (fraction) for a nominal BLF and divide ratio (8 or 64/3)."""
    table = _FT_TABLE_DR643 if (dr is not None and dr > 10) else _FT_TABLE_DR8
    for upper, ft in table:
        if blf_hz <= upper:
            return ft
    return table[-1][1]


@dataclass(frozen=True)
class LinkParams:
    """Tag link parameters from the Query: ``encoding`` "FM0"/"M2"/"M4"/"M8", ``trext``,
    nominal ``blf_hz`` = DR / TRcal, and ``rtcal_s`` (None: unknown, T1 uses 10/BLF only)."""

    encoding: str
    trext: bool
    blf_hz: float
    rtcal_s: Optional[float] = None
    dr: Optional[float] = None

    def t1_nominal_s(self) -> float:
        """Nominal T1 = max(RTcal, 10 Tpri) in seconds."""
        return max(self.rtcal_s or 0.0, 10.0 / self.blf_hz)


def t1_search_range_s(link: LinkParams, ft: float = 0.22, margin: float = 0.1) -> Tuple[float, float]:
    """Reply-start search range (seconds after the command end): T1 = max(RTcal, 10 Tpri)
    x (1 +- ft) +- 2 us, widened by ``margin`` x nominal T1 on both sides."""
    t1 = link.t1_nominal_s()
    lo = t1 * (1 - ft) - 2e-6 - margin * t1
    hi = t1 * (1 + ft) + 2e-6 + margin * t1
    return max(lo, 0.0), hi


# --------------------------------------------------------------------------- result
@dataclass
class ReplyDecode:
    """Outcome of :func:`decode_reply` (positions in input samples from the window start).

    ``status``: "ok" (complete frame decoded), "no_reply", "truncated" (window ended inside
    the reply) or "rejected" (stage-2 test failed). ``valid`` is True only for a complete,
    detected, non-collided frame that passes its CRC (EPC) or an RN16 that passes the tests.
    """

    status: str
    kind: str
    encoding: str
    trext: bool
    detect_stat: float = float("nan")
    detect_threshold: float = float("nan")
    start: float = float("nan")          # preamble's first chip (pilot excluded)
    reply_start: float = float("nan")    # first chip of the reply (pilot included)
    end: float = float("nan")            # one past the dummy bit
    blf_hz: float = float("nan")
    h: complex = complex("nan")
    d: complex = complex("nan")
    noise_var: float = float("nan")      # per input sample
    eye: float = float("nan")
    eye_threshold: float = float("nan")
    residual_ratio: float = float("nan")
    collided: bool = False
    bits: Optional[np.ndarray] = None    # payload bits (dummy excluded)
    rn16: Optional[str] = None
    pc: Optional[str] = None
    xpc: Optional[str] = None
    epc: Optional[str] = None
    crc_ok: Optional[bool] = None
    n_samples: float = float("nan")      # samples spanned by the frame (for the CRB)
    data: Optional[str] = None           # Read reply: the memory words read (hex), header 0
    error_code: Optional[int] = None     # Read reply: the tag's error code, header 1

    @property
    def valid(self) -> bool:
        if self.status != "ok" or self.collided:
            return False
        if self.kind == "epc":
            return bool(self.crc_ok) and self.epc is not None
        if self.kind == "read":
            return bool(self.crc_ok) and self.rn16 is not None
        return self.rn16 is not None

    @property
    def phase_rad(self) -> float:
        return phase_rad(self.h) if np.isfinite(abs(self.h)) else float("nan")

    @property
    def rssi_dbfs(self) -> float:
        return rssi_dbfs(self.h) if np.isfinite(abs(self.h)) else float("nan")

    @property
    def snr_db(self) -> float:
        return snr_db(self.h, self.noise_var) if np.isfinite(abs(self.h)) else float("nan")


# --------------------------------------------------------------------------- primitive
class Primitive:
    """Integral of a sampled signal between fractional sample positions.

    ``x`` (input rate) is boxcar-decimated by ``decim``; ``value(u)`` is the sum of x over
    [0, u) samples, exact at multiples of ``decim`` and linear in between. ``limit`` is the
    last position covered (``len(x)`` rounded down to a multiple of ``decim``). With a
    ``mask`` (1 = usable sample, 0 = e.g. inside a reader command's carrier dip) the masked
    samples are left out and ``lengths`` gives each chip's usable length.
    """

    def __init__(self, x: np.ndarray, decim: int, mask: Optional[np.ndarray] = None):
        d = max(int(decim), 1)
        n = len(x) // d
        xx = np.asarray(x[: n * d], dtype=np.complex64)
        self.masked = mask is not None
        if self.masked:
            m = np.asarray(mask[: n * d], dtype=np.float32)
            xx = xx * m
            my = m.reshape(n, d).sum(axis=1, dtype=np.float64)
            self.my = np.concatenate((my, [0.0]))
            self.mc = np.concatenate(([0.0], np.cumsum(my)))
        y = xx.reshape(n, d).sum(axis=1, dtype=np.complex128)
        self.decim = d
        self.n = n
        self.y = np.concatenate((y, [0j]))
        self.c = np.concatenate(([0j], np.cumsum(y)))
        self.limit = float(n * d)
        # the compiled kernels' view of the window (None: numpy only); value(), the template
        # correlation, the timing refit and the compiled candidate (given mc, my and the mask)
        # hold for a masked window too (its c, y leave the masked samples out); the per-call
        # fit kernels (native_fits) do not (they would weigh chips by their usable lengths)
        self.native = native_primitive.window128(self.c, self.y, self.n, self.decim)
        self.native_fits = None if self.masked else self.native

    def value(self, u: np.ndarray) -> np.ndarray:
        if self.native is not None:
            got = native_primitive.value128(self.native, u)
            if got is not None:
                return got
        v = np.asarray(u, dtype=np.float64) / self.decim      # a new array: clipped in place
        np.maximum(v, 0.0, out=v)
        np.minimum(v, float(self.n), out=v)
        i = v.astype(np.int64)
        return self.c[i] + (v - i) * self.y[i]

    def template_corr(self, taus: np.ndarray, ells: np.ndarray, idx: np.ndarray, w: np.ndarray) -> np.ndarray:
        """(F, T) ``sum_e w[e] value(taus[t] + ells[f] idx[e])``: a template's zero-sum edge
        weights ``w`` at edges ``idx`` (chips) correlated over starts ``taus`` and chip lengths
        ``ells`` (input samples)."""
        if self.native is not None:
            got = native_primitive.template_corr128(self.native, taus, ells, idx, w)
            if got is not None:
                return got
        u = np.asarray(taus)[None, :, None] + np.asarray(ells)[:, None, None] * np.asarray(idx)[None, None, :]
        return _wsum(self.value(u), w)

    def chip_integrals(self, start: float, ell: float, k0: int, k: int) -> np.ndarray:
        """Integrals over chips k0 .. k0+k-1 of length ``ell`` samples starting at ``start``."""
        edges = start + ell * (k0 + np.arange(k + 1))
        return np.diff(self.value(edges))

    def lengths(self, start: float, ell: float, k0: int, k: int):
        """Usable length (samples) of each chip: ``ell`` without a mask, else an array."""
        if not self.masked:
            return ell
        edges = start + ell * (k0 + np.arange(k + 1))
        v = np.clip(edges / self.decim, 0.0, float(self.n))
        i = v.astype(np.int64)
        return np.diff(self.mc[i] + (v - i) * self.my[i])


def _wsum(p: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``p @ w`` over the last axis without BLAS (whose thread pool thrashes on a shared,
    loaded machine and made this 20x slower than one core)."""
    return np.einsum("...k,k->...", p, w.astype(p.dtype, copy=False))


def _edge_weights(chips: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """sum_k c_k (P(u_{k+1}) - P(u_k)) = sum_k w_k P(u_k): returns (edge indices, w) with w != 0."""
    c = np.asarray(chips, dtype=np.float64)
    w = np.concatenate(([-c[0]], c[:-1] - c[1:], [c[-1]]))
    nz = np.nonzero(w)[0]
    return nz, w[nz]


# --------------------------------------------------------------------------- decoder
class _Frame:
    """Decoding state of one reply candidate (see module docstring, steps 3-5)."""

    def __init__(self, prim: Primitive, link: LinkParams, rate: float, start: float, blf: float,
                 sigma_z2_per_sample: float):
        self.prim = prim
        self.rate = float(rate)
        self.enc = link.encoding
        self.trext = link.trext
        self.m = te.miller_m(link.encoding)
        self.q = te.half_symbol_pattern(link.encoding).astype(np.float64)
        self.start = start          # reply start (first template chip), samples
        self.blf = blf
        self.tmpl_levels, self.tmpl_chips, self.n_pilot_chips = template(link)
        self.kt = len(self.tmpl_chips)
        self.s2 = sigma_z2_per_sample     # chip-integral noise variance per sample of chip length
        self.fit: Optional[ChannelFit] = None
        self.levels = np.zeros(0, dtype=np.int8)   # decided data half-symbol levels
        self.bits = np.zeros(0, dtype=np.uint8)
        self._chips_of = None                       # the levels array self._chips was made of
        self._chips = None

    def ell(self, blf: Optional[float] = None) -> float:
        return self.rate / (2.0 * (blf if blf is not None else self.blf))

    def chips_all(self) -> np.ndarray:
        """Template and decided chips (float64); kept while ``levels`` is the same array (the
        decoder replaces it, never edits it in place)."""
        if self._chips_of is not self.levels:
            self._chips = np.concatenate((self.tmpl_chips, te.levels_to_chips(self.enc, self.levels)))
            self._chips_of = self.levels
        return self._chips

    def end_pos(self, n_chips: int) -> float:
        return self.start + self.ell() * n_chips

    # -- estimation
    def refit_channel(self) -> None:
        c = self.chips_all()
        win = self.prim.native_fits
        if win is not None:
            got = native_primitive.frame_refit(win, self.start, self.ell(), c)
            if got is not None:
                self.fit = ChannelFit(h=got[0], d=got[1], residual_var=got[2], n_chips=len(c), ell=self.ell())
                return
        z = self.prim.chip_integrals(self.start, self.ell(), 0, len(c))
        self.fit = fit_channel(z, c, self.prim.lengths(self.start, self.ell(), 0, len(c)))

    def refine_timing(self, rounds: int = 2) -> None:
        """Decision-directed timing and BLF update from early/on/late correlations.

        With the decided chips ``c`` (mean removed) the correlation ``C(tau) = sum c'_k z_k``
        of a rectangular-chip reply shifted by ``tau`` is a symmetric triangle around the true
        offset (slope set by the chip transitions). For the front and the back half of the
        span, ``C`` is evaluated at offsets ``-delta, 0, +delta`` (projected on the phase of
        ``C(0)``) and the exact triangle-peak formula
        ``tau = delta (C+ - C-) / (2 (C0 - min(C+, C-)))`` (clipped to +-delta) gives each
        half's offset; their mean moves the centre, their difference over the halves'
        distance scales the chip length (BLF). ``rounds`` passes with delta = ell/3, ell/6.
        One correlation evaluation (6 x edges points) per pass.
        """
        c = self.chips_all()
        k = len(c)
        kf = k // 2
        if kf < 2 or k - kf < 2:
            return
        # the compiled refine reads the primitive's values only, so it holds for a masked
        # window too (native, not native_fits)
        win = self.prim.native
        if win is not None:
            got = native_primitive.frame_refine(win, c, self.start, self.blf, self.rate, rounds)
            if got is not None:
                self.start, self.blf = got
                return
        # each half mean-removed on its own: its weights sum to zero, so neither the DC nor
        # the primitive's absolute value enters (a correlation of chips, not of edges)
        idx_f, w_f = _edge_weights(c[:kf] - c[:kf].mean())
        idx_b, w_b = _edge_weights(c[kf:] - c[kf:].mean())
        ell = self.ell()
        r = np.concatenate((idx_f, kf + idx_b)) - k / 2.0        # edge positions from the centre, chips
        ne = len(idx_f)
        W = np.zeros((len(r), 2))
        W[:ne, 0] = w_f
        W[ne:, 1] = w_b
        r_f = kf / 2.0 - k / 2.0                                 # centres of the halves, chips
        r_b = kf + (k - kf) / 2.0 - k / 2.0
        centre = self.start + ell * k / 2.0
        delta = ell / 3.0
        offs = np.array([-1.0, 0.0, 1.0])
        for _ in range(rounds):
            u = centre + ell * r[None, :] + delta * offs[:, None]       # (3, E)
            C = np.einsum("ie,ej->ij", self.prim.value(u), W)          # (3, 2) complex, no BLAS
            ref = C[1] / np.maximum(np.abs(C[1]), 1e-300)
            cm = (C * np.conj(ref)).real                                # (3, 2)
            cmin = np.minimum(cm[0], cm[2])
            den = 2.0 * (cm[1] - cmin)
            tau = np.where(den > 0, delta * (cm[2] - cm[0]) / np.where(den > 0, den, 1.0), 0.0)
            tau = np.clip(tau, -delta, delta)
            # edges at centre + s * ell * r: offsets tau_f at r_f, tau_b at r_b
            s = 1.0 + (tau[1] - tau[0]) / (ell * (r_b - r_f))
            s = min(max(s, 0.9), 1.1)
            centre = centre + tau[0] - (s - 1.0) * ell * r_f
            ell = ell * s
            delta /= 2.0
        self.blf = self.rate / (2.0 * ell)
        self.start = centre - ell * k / 2.0

    def chip_slip(self) -> int:
        """-1, 0 or +1: the whole-chip shift of the frame's start whose decision-directed
        correlation ``|sum (c_k - mean c) z_k|`` over the decided chips is largest.

        Miller's subcarrier makes a frame shifted by one chip look like the same frame with
        inverted chips except at the data transitions, so the search can lock one chip off
        and the (polarity-free) Miller code still decodes the same bits, with h rotated by
        pi and the start 1/(2 BLF) off. The correct alignment matches the transitions too and
        has the larger correlation. Always 0 for FM0 (a one-chip shift breaks FM0 frames).
        """
        if self.m == 1:
            return 0
        c = self.chips_all()
        cc = c - c.mean()
        idx, w = _edge_weights(cc)
        ell = self.ell()
        u = self.start + ell * (np.arange(-1, 2)[:, None] + idx[None, :])
        corr = np.abs(_wsum(self.prim.value(u), w))
        k = int(np.argmax(corr))
        return k - 1 if corr[k] > corr[1] else 0

    # -- detection
    def half_stats(self, n_bits: int) -> Tuple[np.ndarray, np.ndarray]:
        """Viterbi inputs (a, b) for the first ``n_bits`` data bits."""
        ell = self.ell()
        m = self.m
        win = self.prim.native_fits
        if win is not None:
            got = native_primitive.frame_half_stats(win, self.start, ell, self.kt, m, n_bits, self.q, self.fit.d,
                                                    self.fit.h)
            if got is not None:
                return got
        z = self.prim.chip_integrals(self.start, ell, self.kt, 2 * m * n_bits)
        z = z - self.prim.lengths(self.start, ell, self.kt, 2 * m * n_bits) * self.fit.d
        hs = (z.reshape(-1, m) * self.q).sum(axis=1)
        y = (hs * np.conj(self.fit.h)).real
        return y[0::2], y[1::2]

    def decode(self, n_bits: int, final: bool) -> None:
        a, b = self.half_stats(n_bits)
        bits, levels, _ = viterbi_decode(a, b, self.enc, last_bit_one=final)
        self.bits = bits
        self.levels = levels

    def needed_end(self, n_bits: int) -> float:
        return self.end_pos(self.kt + 2 * self.m * n_bits) + 2.0 * self.prim.decim

    def grow(self, n_bits: int, final: bool, seg: int) -> int:
        """Decode ``n_bits`` data bits, refining timing/channel on doubling segments from ``seg``."""
        while True:
            nb = min(n_bits, seg)
            self.decode(nb, final and nb == n_bits)
            if nb == n_bits:
                return seg
            start0, blf0 = self.start, self.blf
            self.refine_timing()
            self.refit_channel()
            # when the refit barely moved the timing, the remaining drift over the whole frame
            # is far below a chip: decode the rest at once (saves passes at high SNR)
            n_left = 2 * self.m * (n_bits - nb)
            moved = abs(self.start - start0) / self.ell() + abs(self.blf / blf0 - 1.0) * n_left
            seg = n_bits if moved < 0.03 else seg * 2

    def stats(self) -> Tuple[float, float]:
        """(eye in noise std, residual power ratio) over the whole frame (template + data)."""
        ell = self.ell()
        m = self.m
        lv = np.concatenate((self.tmpl_levels, self.levels)).astype(np.float64)
        z = self.prim.chip_integrals(self.start, ell, 0, len(lv) * m)
        lk = self.prim.lengths(self.start, ell, 0, len(lv) * m)
        z = z - lk * self.fit.d
        hs = (z.reshape(-1, m) * self.q).sum(axis=1)
        if self.prim.masked:
            ell = float(np.mean(lk))
        h = self.fit.h
        if abs(h) == 0:
            return 0.0, float("inf")
        y = (hs * np.conj(h) / abs(h)).real
        sig_h = np.sqrt(m * self.s2 * ell / 2.0)
        eye = float(np.mean(lv * y) / sig_h)
        ratio = self.fit.residual_var / (self.s2 * ell)
        return eye, float(ratio)


@dataclass(frozen=True)
class NoiseStats:
    """Noise reference of a reply window, measured once per noise record.

    ``var``: per-sample complex noise variance (robust, see ``robust_noise_var``);
    ``block_var``: variance of sums of ``block_len`` consecutive samples (NaN if unmeasured);
    ``n``: samples behind the estimates. Pool several records with :func:`pool_noise_stats`.
    """

    var: float
    block_var: float
    block_len: float
    n: int


def noise_stats(noise: np.ndarray, ell0: float) -> NoiseStats:
    """:class:`NoiseStats` of one noise-only record for chips of ``ell0`` samples."""
    if noise is None or len(noise) < 16:
        return NoiseStats(float("nan"), float("nan"), float(ell0), 0 if noise is None else len(noise))
    return NoiseStats(robust_noise_var(noise), block_sum_noise_var(noise, ell0), float(ell0), len(noise))


def pool_noise_stats(stats: Sequence[NoiseStats]) -> NoiseStats:
    """Sample-weighted mean of per-record estimates (records with NaN left out)."""
    ok = [s for s in stats if s.n >= 16 and np.isfinite(s.var)]
    if not ok:
        return NoiseStats(float("nan"), float("nan"), float("nan"), 0)
    n = sum(s.n for s in ok)
    var = sum(s.var * s.n for s in ok) / n
    okb = [s for s in ok if np.isfinite(s.block_var)]
    nb = sum(s.n for s in okb)
    bv = sum(s.block_var * s.n for s in okb) / nb if nb else float("nan")
    return NoiseStats(float(var), float(bv), ok[0].block_len, int(n))


def _noise_estimates(ns: NoiseStats, ell0: float) -> Tuple[float, float]:
    """(per-sample noise variance, chip-integral variance per sample of chip length).

    The second is ``kappa * sigma^2`` where ``kappa`` is the noise colouring factor measured
    from block sums of one chip length, when the record holds at least 100 chips; kappa is
    taken as 1 unless it differs from 1 by more than 1.5 dB (the estimate's own scatter for
    white noise), e.g. for pre-filtered captures.
    """
    if ns.n < 16 or not np.isfinite(ns.var):
        return float("nan"), float("nan")
    s2 = ns.var
    bs = ns.block_var
    kappa = 1.0
    if np.isfinite(bs) and s2 > 0 and ns.n >= 100 * ell0:
        k = bs / (ns.block_len * s2)
        if abs(10 * np.log10(max(k, 1e-12))) > 1.5:
            kappa = k
    return s2, kappa * s2


def _eye_threshold(n_half: int) -> float:
    """Stage-2 threshold: the decision-directed eye of pure noise is about 0.85 with a
    spread of about 0.65 / sqrt(n); 1.0 + 4.5 * 0.65 / sqrt(n) keeps noise below it with
    probability < 1e-4 (measured in benchmarks/gen2_false_reads.py)."""
    return 1.0 + 4.5 * 0.65 / np.sqrt(max(n_half, 1))


def _collided(ratio: float, h: complex, s2: float, n_frame: float, n_noise: int) -> bool:
    """Residual power ``ratio`` (per sample, relative to the pre-reply noise ``s2``) reveals a
    second reply when it is significant (beyond 4 standard deviations of both variance
    estimates) and the excess exceeds 20 % of the tag's own power |h|^2."""
    if not np.isfinite(ratio):
        return False
    excess = (ratio - 1.0) * s2
    significant = ratio > 1.0 + 4.0 * np.sqrt(1.0 / max(n_frame, 1.0)) + 4.0 * 1.3 / np.sqrt(max(n_noise, 1))
    return bool(significant and excess > COLLISION_REL * abs(h) ** 2)


#: the final fit runs on block means of about this many blocks per chip (the waveform model
#: is block-averaged the same way, so the fit stays exact; the cost falls by the block length)
FINE_BLOCKS_PER_CHIP = 6.0


def _sample_level_fit(x: np.ndarray, rate: float, fr: "_Frame",
                      mask: Optional[np.ndarray] = None) -> Optional[ChannelFit]:
    """Final LS fit of x = d + h b(t) over the frame's samples (exact waveform model with the
    estimated start and BLF, no chip-integral smear at the frame's timing).

    The samples are averaged in blocks of ``D = floor(ell / FINE_BLOCKS_PER_CHIP)`` (>= 1)
    and the model waveform is averaged over the same blocks, so the LS estimates of h and d
    are those of the input-rate fit up to the within-block information (negligible for
    D << ell). ``residual_var`` is returned per *input* sample (block-mean residual x D,
    exact for white noise). Masked samples: a block counts only when all its samples are usable.
    """
    chips = fr.chips_all()
    i0 = max(int(np.floor(fr.start)), 0)
    i1 = min(int(np.ceil(fr.end_pos(len(chips)))), len(x))
    D = max(int(fr.ell() // FINE_BLOCKS_PER_CHIP), 1)
    nb = (i1 - i0) // D
    if nb < 4:
        return None
    seg = np.asarray(x[i0:i0 + nb * D], dtype=np.complex64).reshape(nb, D).mean(axis=1, dtype=np.complex128)
    wv = te.chips_to_waveform(chips, rate / D, fr.blf, nb, t0_s=(fr.start - i0) / rate)
    if mask is not None:
        keep = np.asarray(mask[i0:i0 + nb * D]).reshape(nb, D).min(axis=1) > 0
        seg, wv = seg[keep], wv[keep]
        if seg.size < 4:
            return None
    fit = fit_channel(seg, wv, 1.0)
    # the collision test uses the residual of a short FIR fit (front-end band-limiting and
    # residual timing error are not a second tag); phase and RSSI use the single-tap h
    half = int(min(np.ceil(fr.ell() / D / 2.0), 16))
    rv = fir_fit_residual_var(seg, wv, half)
    rv = rv * D if np.isfinite(rv) else fit.residual_var * D
    return ChannelFit(h=fit.h, d=fit.d, residual_var=rv, n_chips=fit.n_chips, ell=1.0)


def _epc_frame_bits(bits: np.ndarray, max_words: int) -> Tuple[int, int]:
    """(payload bits incl. CRC, XPC words) of an ACK reply from its first decoded bits:
    PC bits 0-4 = EPC length L in words, bit 6 = XI (XPC_W1 follows), XPC_W1's MSB = XEB."""
    n_words = min(bits_to_int(bits[:5]), max_words)
    n_x = 0
    if bits[6]:
        n_x = 2 if (len(bits) > 16 and bits[16]) else 1
    return 16 + 16 * n_x + 16 * n_words + 16, n_x


#: a Read reply with the header bit set: header + 8-bit error code + handle + CRC-16
READ_ERROR_BITS = 1 + 8 + 16 + 16


def read_frame_bits(bits: np.ndarray, n_words: int) -> int:
    """Payload bits (CRC included) of a reply to Read from its first decoded bit: header 0 ->
    1 + 16 ``n_words`` (the WordCount asked) + 16 (handle) + 16 (CRC-16); header 1 (an error
    reply) -> :data:`READ_ERROR_BITS`. The CRC-16 covers everything before it."""
    return READ_ERROR_BITS if bits[0] else 1 + 16 * int(n_words) + 32


def _hex(bits: np.ndarray) -> str:
    n = len(bits)
    return format(bits_to_int(bits), "0{}X".format((n + 3) // 4)) if n else ""


def decode_reply(x: np.ndarray, rate: float, link: LinkParams, kind: str = "rn16",
                 search_s: Optional[Tuple[float, float]] = None,
                 noise: Optional[np.ndarray] = None, pfa: float = 1e-3,
                 blf_range: float = 0.22, max_epc_words: int = 31,
                 max_candidates: int = 4, mask: Optional[np.ndarray] = None,
                 noise_ref: Optional[NoiseStats] = None, read_words: int = 0,
                 search_blf: Optional[Tuple[float, float]] = None) -> ReplyDecode:
    """Detect and decode one tag reply in ``x`` (see module docstring).

    ``x``: complex IQ at ``rate`` samples/s, index 0 = end of the command, carrier leakage
    removed. ``kind``: "rn16" (after Query/QueryRep/QueryAdjust) or "epc" (after ACK:
    PC + [XPC] + EPC + CRC-16) or "rn16crc" (after Req_RN: 16 bits + CRC-16) or "read"
    (after Read: header bit, ``read_words`` memory words (the command's WordCount, >= 1) or an
    8-bit error code, the handle, CRC-16; ``data``/``error_code`` and ``rn16`` = the handle).
    ``search_s``: (earliest, latest) reply start in seconds after ``x[0]``; default T1's full
    range plus margin (:func:`t1_search_range_s`). ``noise``: noise-only samples at the same
    rate and scale (e.g. the gap before the reply), used for the thresholds, the SNR and the
    collision test; by default the part of ``x`` before the earliest reply start.
    ``pfa``: per-window false-alarm bound of the presence detector. ``blf_range``: BLF search
    half-width (fraction of the nominal BLF). ``max_candidates``: distinct correlation peaks
    (timing/BLF hypotheses) decoded when the strongest does not give a valid frame.
    ``mask``: optional 0/1 per sample of ``x``; samples at 0 (e.g. inside the carrier dips of
    a reader command that overlaps the reply) are left out of every statistic and fit.
    ``noise_ref``: precomputed :class:`NoiseStats` (e.g. pooled over the gaps of previous
    windows, each measured once); when given, ``noise`` is not used. ``search_blf``: (lowest,
    highest) BLF in Hz of the template search instead of the nominal +-``blf_range`` (the
    same grid step; e.g. around a reply already located, decoded again through a command).
    The detection threshold follows the grid's size, so a narrower search has a lower one.
    """
    if kind not in ("rn16", "epc", "rn16crc", "read"):
        raise ValueError(f"kind must be 'rn16', 'epc', 'rn16crc' or 'read', got {kind!r}")
    if kind == "read" and not 1 <= int(read_words) <= 255:
        raise ValueError(f"a Read reply needs the command's WordCount (1-255), got {read_words!r}")
    rate = float(rate)
    out = ReplyDecode(status="no_reply", kind=kind, encoding=link.encoding, trext=link.trext)
    ell0 = rate / (2.0 * link.blf_hz)
    if search_s is None:
        search_s = t1_search_range_s(link)
    u_lo, u_hi = search_s[0] * rate, search_s[1] * rate
    if noise_ref is None:
        if noise is None:
            noise = x[: max(int(u_lo) - 1, 0)]
        noise_ref = noise_stats(noise, ell0)
    s2, s2c = _noise_estimates(noise_ref, ell0)
    if not np.isfinite(s2c) or s2c <= 0:
        raise ValueError("decode_reply needs >= 16 noise-only samples (pass noise= or a window "
                         "that starts well before the reply)")
    out.noise_var = s2
    decim = max(int(ell0 // SAMPLES_PER_CHIP_TARGET), 1)
    prim = Primitive(x, decim, mask)
    cands, threshold, best_stat = _search(prim, rate, link, u_lo, u_hi, s2c, pfa, blf_range,
                                          max_candidates, search_blf)
    out.detect_stat = best_stat
    out.detect_threshold = threshold
    if best_stat < threshold or not cands:
        out.status = "truncated" if cands is None else "no_reply"
        return out
    best: Optional[ReplyDecode] = None
    for stat, start, blf in cands:
        r = _decode_candidate(x, rate, prim, link, kind, stat, start, blf, s2, s2c, noise_ref.n,
                              max_epc_words, mask, read_words)
        r.detect_stat, r.detect_threshold = best_stat, threshold
        if r.valid and (kind != "rn16" or r.eye > RN16_ACCEPT_EYE * r.eye_threshold):
            return r
        if best is None or _rank(r) > _rank(best):
            best = r
    return best


#: an RN16 (no CRC) candidate is accepted at once when its eye exceeds this many times the
#: eye threshold; else every candidate is decoded and the best kept. 1.5 would decode a third
#: of the candidates at 8 dB but gets fewer RN16s right, mostly in two-tag slots
#: (``benchmarks/gen2_rn16_eye.py --accept 2,1.5``)
RN16_ACCEPT_EYE = 2.0


def _rank(r: ReplyDecode) -> Tuple[int, float]:
    order = {"ok": 3, "rejected": 2, "truncated": 1, "no_reply": 0}
    return (int(r.valid), order.get(r.status, 0), r.eye if np.isfinite(r.eye) else -1.0)


def blf_step(kt: int) -> float:
    """Relative BLF step of the template search (``_search``, ``batch.batch_search``) for a
    template of ``kt`` chips: the template's last chip moves by a quarter chip per step (at
    most 2 %)."""
    return min(0.02, 0.25 / kt)


def template(link: LinkParams) -> Tuple[np.ndarray, np.ndarray, int]:
    """The link's reply template (pilot, if any, and preamble): (half-symbol levels int8,
    chips float64, pilot chips)."""
    pil = te.pilot_levels(link.encoding, link.trext)
    lv = np.concatenate((pil, te.preamble_levels(link.encoding))).astype(np.int8)
    return lv, te.levels_to_chips(link.encoding, lv).astype(np.float64), len(pil) * te.miller_m(link.encoding)


def template_blf_step(link: LinkParams) -> float:
    """:func:`blf_step` of the link's template."""
    return blf_step(len(template(link)[1]))


def _search(prim: Primitive, rate: float, link: LinkParams, u_lo: float, u_hi: float,
            s2c: float, pfa: float, blf_range: float, max_candidates: int,
            search_blf: Optional[Tuple[float, float]] = None):
    """Step 2: template correlation over (BLF, start); returns (candidates, threshold, best).
    The BLF grid: the nominal BLF times 1 + k step, |k step| <= ``blf_range`` (or the steps
    inside ``search_blf``, Hz, at least the one nearest its middle).

    Candidates are ``(stat, start, blf)`` for up to ``max_candidates`` distinct peaks (more
    than half a chip or one BLF step apart) with at least half the strongest statistic, each
    refined on a local grid; ``None`` when the window is too short for any template.
    """
    chips = template(link)[1]
    c = chips - chips.mean()
    kt = len(c)
    ec = float((c * c).sum())
    idx, w = _edge_weights(c)
    ell0 = rate / (2.0 * link.blf_hz)
    step_f = blf_step(kt)
    if search_blf is None:
        nf = int(np.ceil(blf_range / step_f))
        rels = np.arange(-nf, nf + 1) * step_f
    else:
        k_lo = int(np.ceil((search_blf[0] / link.blf_hz - 1.0) / step_f))
        k_hi = int(np.floor((search_blf[1] / link.blf_hz - 1.0) / step_f))
        if k_hi < k_lo:
            k_lo = k_hi = int(round((0.5 * (search_blf[0] + search_blf[1]) / link.blf_hz - 1.0) / step_f))
        rels = np.arange(k_lo, k_hi + 1) * step_f
    blfs = link.blf_hz * (1.0 + rels)
    ells = rate / (2.0 * blfs)
    step_t = ell0 / 6.0
    taus = np.arange(u_lo, u_hi + step_t / 2, step_t)
    taus = taus[taus + kt * ells.min() <= prim.limit]
    if taus.size == 0:
        return None, float("inf"), float("nan")
    stat = np.empty((len(blfs), len(taus)))
    chunk = max(1, int(2_000_000 // max(len(taus) * len(idx), 1)))
    for f0 in range(0, len(blfs), chunk):
        el = ells[f0:f0 + chunk]
        corr = prim.template_corr(taus, el, idx, w)
        stat[f0:f0 + chunk] = np.abs(corr) ** 2 / (ec * s2c * el[:, None])
    threshold = float(np.log(stat.size / pfa))
    work = stat.copy()
    top = float(work.max())
    dts = np.linspace(-step_t, step_t, 9)
    dfs = np.linspace(-step_f, step_f, 9)
    peaks = []
    for _ in range(max_candidates):
        fi, ti = np.unravel_index(int(np.argmax(work)), work.shape)
        peak = float(work[fi, ti])
        if peak < 0.5 * top or peak < 0.7 * threshold:
            break
        work[max(fi - 1, 0):fi + 2, max(ti - 3, 0):ti + 4] = -1.0
        peaks.append((int(fi), int(ti)))

    def refine(p):
        fi, ti = p
        bl2 = blfs[fi] * (1.0 + dfs)
        el2 = rate / (2.0 * bl2)
        s = np.abs(prim.template_corr(taus[ti] + dts, el2, idx, w)) ** 2 / (ec * s2c * el2[:, None])
        a, b = np.unravel_index(int(np.argmax(s)), s.shape)
        return float(s[a, b]), float(taus[ti] + dts[b]), float(bl2[a])

    cands = _LazyCandidates(peaks, refine)
    best = cands[0][0] if peaks else top
    return cands, threshold, best


class _LazyCandidates:
    """Search peaks in decreasing coarse statistic, each refined on its local 9 x 9 grid only
    when first accessed (a window whose first candidate decodes refines just that one)."""

    def __init__(self, peaks, refine):
        self._peaks = peaks
        self._refine = refine
        self._done = {}

    def __len__(self):
        return len(self._peaks)

    def __getitem__(self, i):
        if i not in self._done:
            self._done[i] = self._refine(self._peaks[i])
        return self._done[i]

    def __iter__(self):
        for i in range(len(self._peaks)):
            yield self[i]


def _decode_candidate(x: np.ndarray, rate: float, prim: Primitive, link: LinkParams, kind: str,
                      stat: float, start: float, blf: float, s2: float, s2c: float, n_noise: int,
                      max_epc_words: int, mask: Optional[np.ndarray] = None,
                      read_words: int = 0) -> ReplyDecode:
    """Steps 3-5 for one timing/BLF hypothesis (steps 3-4 by the compiled kernel when it
    takes the window: no Read, masked or not, see :func:`_native_candidate`)."""
    out = ReplyDecode(status="no_reply", kind=kind, encoding=link.encoding, trext=link.trext,
                      noise_var=s2)
    # first decision-directed segment: the template's BLF error std falls as 1/sqrt(stat),
    # so the span decodable before a timing refit grows as sqrt(stat) (8 bits at stat 20)
    seg = int(8 * 2 ** np.floor(np.log2(max(1.0, np.sqrt(max(stat, 1.0) / 20.0)))))
    if prim.native is not None:
        got = _native_candidate(x, rate, prim, link, kind, start, blf, s2c, seg, max_epc_words, mask)
        if got is not None:
            fr, fine, eye, n_total, n_x, truncated = got
            if truncated:
                return _truncated_result(out, fr, eye)
            return _candidate_result(out, fr, fine, eye, n_total, n_x, kind, s2, n_noise)
    fr = _Frame(prim, link, rate, start, blf, s2c)
    fr.refit_channel()
    n_x = 0
    n_total = {"rn16crc": 32, "read": 9}.get(kind, 16)   # read: header + error code first
    sized = kind in ("epc", "read")         # frame length known only from its first bits
    if prim.limit < fr.needed_end(n_total):
        return _truncated(out, fr)
    seg = fr.grow(n_total, final=not sized, seg=seg)
    if kind == "read":
        n_total = read_frame_bits(fr.bits, read_words)
        if prim.limit < fr.needed_end(n_total + 1):
            return _truncated(out, fr)
        fr.grow(n_total, final=True, seg=seg)
    elif kind == "epc":
        if fr.bits[6]:  # XI: XPC_W1 follows the PC
            if prim.limit < fr.needed_end(32):
                return _truncated(out, fr)
            seg = fr.grow(32, final=False, seg=seg)
        n_total, n_x = _epc_frame_bits(fr.bits, max_epc_words)
        if prim.limit < fr.needed_end(n_total + 1):
            return _truncated(out, fr)
        fr.grow(n_total, final=True, seg=seg)
    else:
        if prim.limit < fr.needed_end(n_total + 1):
            return _truncated(out, fr)
        fr.decode(n_total + 1, final=True)

    # ---- step 4: whole-frame refit, repeat detection (an EPC frame's length follows its PC)
    for _ in range(3):
        fr.refine_timing()
        fr.refit_channel()
        prev = fr.bits.copy()
        fr.decode(n_total + 1, final=True)
        if sized:
            if kind == "epc":
                n_new, n_x_new = _epc_frame_bits(fr.bits, max_epc_words)
            else:
                n_new, n_x_new = read_frame_bits(fr.bits, read_words), 0
            if n_new != n_total and prim.limit >= fr.needed_end(n_new + 1):
                n_total, n_x = n_new, n_x_new
                fr.decode(n_total + 1, final=True)
                continue
        if np.array_equal(prev, fr.bits):
            break
    slip = fr.chip_slip()
    if slip != 0:
        # locked one chip off (Miller: the polarity-free code then decodes the same bits
        # with inverted levels, h off by pi): move to the right alignment and decode again;
        # if only the first decision passed its CRC, keep those (verified) bits with the
        # levels they have at the right alignment
        old_bits = fr.bits.copy()
        fr.start += slip * fr.ell()
        fr.refit_channel()
        fr.decode(n_total + 1, final=True)
        if kind != "rn16" and not crc16_gen2_ok(fr.bits[:n_total]) and crc16_gen2_ok(old_bits[:n_total]):
            fr.bits = old_bits
            fr.levels = te.data_levels(fr.enc, old_bits).astype(np.int8)
        fr.refine_timing()
    fr.refit_channel()
    fine = _sample_level_fit(x, rate, fr, mask)
    eye, _ = fr.stats()
    return _candidate_result(out, fr, fine, eye, n_total, n_x, kind, s2, n_noise)


def _native_candidate(x: np.ndarray, rate: float, prim: Primitive, link: LinkParams, kind: str, start: float,
                      blf: float, s2c: float, seg: int, max_epc_words: int, mask: Optional[np.ndarray] = None):
    """Steps 3-4 of :func:`_decode_candidate` by the compiled kernel (``dsp.native.candidate``:
    the same schedule and formulas): ``(frame, sample-level fit or None, eye, n_total, n_x,
    truncated)`` (truncated: the window ends inside the frame, ``frame.bits`` are the bits
    that fit or None), or None when the kernel leaves the hypothesis to the Python code (no
    library, a Read, an XPC)."""
    if kind not in native_candidate.KINDS:
        return None
    fr = _Frame(prim, link, rate, start, blf, s2c)
    masked = (prim.mc, prim.my, np.asarray(mask)) if prim.masked else None
    got = native_candidate.decode(prim.native, prim.limit, x, rate, kind, fr.m, fr.tmpl_chips, fr.tmpl_levels,
                                  int(te.preamble_levels(fr.enc)[-1]), start, blf, seg, s2c, max_epc_words, masked)
    if got is None:
        return None
    fr.start, fr.blf, fr.bits, fr.levels = got.start, got.blf, got.bits, got.levels
    n_chips = fr.kt + fr.m * len(fr.levels)
    # the chip-level fit's residual is not used past the refits (the fine fit's is)
    fr.fit = ChannelFit(h=got.h, d=got.d, residual_var=float("nan"), n_chips=n_chips, ell=fr.ell())
    fine = None if got.fine_h is None else ChannelFit(h=got.fine_h, d=got.fine_d, residual_var=got.fine_rv,
                                                      n_chips=got.n_blocks, ell=1.0)
    if got.truncated:
        fr.levels = got.levels
        fr.bits = got.bits if len(got.bits) else None
    return fr, fine, got.eye, got.n_total, got.n_x, got.truncated


def _candidate_result(out: ReplyDecode, fr: _Frame, fine: Optional[ChannelFit], eye: float, n_total: int,
                      n_x: int, kind: str, s2: float, n_noise: int) -> ReplyDecode:
    """Step 5 of :func:`_decode_candidate`: validity (eye, collision, CRC) and payload of the
    decoded frame ``fr`` (its sample-level fit ``fine``, its ``eye``)."""
    ratio = fine.residual_var / s2 if fine is not None else float("nan")
    if fine is not None:
        fr.fit = ChannelFit(h=fine.h, d=fine.d, residual_var=fine.residual_var * fr.ell(),
                            n_chips=fr.fit.n_chips, ell=fr.ell())
    n_half = len(fr.tmpl_levels) + len(fr.levels)
    out.eye = eye
    out.eye_threshold = float(_eye_threshold(n_half))
    out.residual_ratio = ratio
    _fill_geometry(out, fr)
    out.collided = _collided(ratio, fr.fit.h, s2, out.n_samples, n_noise)
    if eye < out.eye_threshold:
        out.status = "rejected"
        return out
    out.status = "ok"
    bits = fr.bits[:n_total].copy()
    out.bits = bits
    if kind == "rn16":
        if not out.collided:
            out.rn16 = _hex(bits)
    elif kind == "rn16crc":
        out.crc_ok = bool(crc16_gen2_ok(bits))
        if out.crc_ok and not out.collided:
            out.rn16 = _hex(bits[:16])
    elif kind == "read":
        out.crc_ok = bool(crc16_gen2_ok(bits))
        if out.crc_ok and not out.collided:
            out.rn16 = _hex(bits[n_total - 32:n_total - 16])
            if bits[0]:
                out.error_code = bits_to_int(bits[1:9])
            else:
                out.data = _hex(bits[1:n_total - 32])
    else:
        out.pc = _hex(bits[:16])
        if n_x:
            out.xpc = _hex(bits[16:16 + 16 * n_x])
        out.crc_ok = bool(crc16_gen2_ok(bits))
        if out.crc_ok and not out.collided:
            out.epc = _hex(bits[16 + 16 * n_x:n_total - 16])
    return out


def _fill_geometry(out: ReplyDecode, fr: _Frame) -> None:
    out.reply_start = fr.start
    out.start = fr.start + fr.ell() * fr.n_pilot_chips
    n_chips = fr.kt + len(fr.levels) * fr.m
    out.end = fr.end_pos(n_chips)
    out.n_samples = fr.ell() * n_chips
    out.blf_hz = fr.blf
    if fr.fit is not None:
        out.h = fr.fit.h
        out.d = fr.fit.d


def _truncated(out: ReplyDecode, fr: _Frame) -> ReplyDecode:
    """The window ends inside the reply: decode the whole data bits that fit (partial
    ``bits``, channel refitted over them) and return status "truncated" (never valid)."""
    prim = fr.prim
    per_bit = 2 * fr.m * fr.ell()
    n_avail = int(np.floor((prim.limit - 2.0 * prim.decim - fr.end_pos(fr.kt)) / per_bit))
    bits_fit = False
    if n_avail >= 1:
        fr.grow(n_avail, final=False, seg=8)
        fr.refine_timing()
        fr.refit_channel()
        fr.decode(n_avail, final=False)
        fr.refit_channel()
        bits_fit = True
    eye = fr.stats()[0] if fr.fit is not None else None
    if not bits_fit:
        fr.bits = None
    return _truncated_result(out, fr, eye)


def _truncated_result(out: ReplyDecode, fr: _Frame, eye: Optional[float]) -> ReplyDecode:
    """``out`` as status "truncated" (never valid) from the partial frame ``fr`` (``fr.bits``:
    the whole bits that fit, None when none did) and its eye (None without a channel fit)."""
    if fr.bits is not None:
        out.bits = fr.bits.copy()
    _fill_geometry(out, fr)
    if eye is not None:
        out.eye = eye
        out.eye_threshold = float(_eye_threshold(len(fr.tmpl_levels) + len(fr.levels)))
    out.status = "truncated"
    return out
