"""Carrier handling for backscatter receivers: acquisition, tracking, NCO shift, DC removal.

Conventions
-----------
* Complex baseband at ``rate`` samples/s (float or Fraction); frequencies in Hz relative to
  the SDR's centre, positive = above the centre. Time/indices are sample counts from the
  first sample a kernel object saw (index 0), unless a function says otherwise.
* Phase sign: a carrier at offset ``f`` is ``A exp(+j 2 pi f n / rate)``; shifting it out
  multiplies by ``exp(-j phi[n])`` with ``phi[n] = phi0 + 2 pi sum f / rate`` (the NCO phase),
  so the shifted carrier sits at DC.
* Monostatic: the reader's own carrier leaks in at DC (``cfo_hz = 0``); bistatic: an
  independent emitter appears anywhere within ``search_hz`` (default +-250 kHz) and drifts
  slowly (tens of Hz/s).

Public API
----------
* :func:`acquire_carrier` (one block -> :class:`CarrierEstimate` with ``status`` ``"ok"``,
  ``"no_carrier"`` or ``"out_of_range"``).
* :class:`Nco` -- phase-continuous mixer whose frequency may change between calls.
* :class:`CarrierTracker` -- streaming: acquire on the first ``acquire_samples``, then a
  frequency-locked loop on block means updated on a fixed absolute grid (chunk-invariant),
  shifting the carrier to DC; reports ``cfo_hz`` and ``status``.
* :class:`DcRemover` -- streaming removal of a strong carrier at DC and its slow drift
  (leakage) that leaves subcarriers at >= a few kHz intact; zero latency, chunk-invariant.

Everything is vectorized; loops run over blocks (>= hundreds of samples), never samples.
"""

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from .indexing import ix
from .nco import FrequencyShift

STATUS_OK = "ok"
STATUS_NO_CARRIER = "no_carrier"
STATUS_OUT_OF_RANGE = "out_of_range"
STATUS_PENDING = "pending"


# --------------------------------------------------------------------------- acquisition
@dataclass(frozen=True)
class CarrierEstimate:
    """Result of :func:`acquire_carrier`.

    ``status``: "ok" | "no_carrier" | "out_of_range". ``freq_hz``: the carrier offset from
    the centre (Hz; NaN unless ok). ``power_dbfs``: power of the in-range peak line in dBFS
    (full-scale complex sinusoid = 0 dBFS). ``snr_db``: that line's peak-bin power over the
    median bin power (the noise floor in one FFT bin of ``bin_hz``). ``strongest_hz``: the
    strongest line in the whole observed band (used to report an out-of-range carrier),
    ``strongest_dbfs`` its power. ``bin_hz``: FFT resolution used.
    """

    status: str
    freq_hz: float
    power_dbfs: float
    snr_db: float
    strongest_hz: float
    strongest_dbfs: float
    bin_hz: float

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK

    def message(self) -> str:
        """One line for a warning record or a log."""
        if self.status == STATUS_OK:
            return f"carrier at {self.freq_hz:+.1f} Hz, {self.power_dbfs:.1f} dBFS, {self.snr_db:.1f} dB above the floor"
        if self.status == STATUS_OUT_OF_RANGE:
            return (f"strongest line at {self.strongest_hz:+.0f} Hz ({self.strongest_dbfs:.1f} dBFS) is outside the "
                    f"carrier search range; no carrier found inside it")
        return f"no carrier: no line within the search range is {self.snr_db:.1f} dB above the noise floor (need more)"


def _parabolic_offset(ym: float, y0: float, yp: float) -> float:
    """Vertex offset (bins, in [-0.5, 0.5]) of the parabola through three log-magnitudes."""
    den = ym - 2.0 * y0 + yp
    if den >= 0 or not np.isfinite(den):
        return 0.0
    return float(np.clip(0.5 * (ym - yp) / den, -0.5, 0.5))


def acquire_carrier(x: np.ndarray, rate: float, search_hz: float = 250e3, min_snr_db: float = 20.0,
                    out_of_range_margin_db: float = 6.0, nfft: Optional[int] = None) -> CarrierEstimate:
    """Find the carrier in ``x`` (complex baseband) within ``+-search_hz`` of the centre.

    Method: Hann-windowed FFT of the first ``nfft`` samples (default: the largest power of two
    <= len(x), at most 2**18), strongest bin within the search range, parabolic interpolation
    on the log magnitude, then a phase-difference refinement between the two halves of the
    block (accurate to a small fraction of a bin for a strong carrier).

    Status: ``"no_carrier"`` when the in-range peak is less than ``min_snr_db`` above the
    median bin; ``"out_of_range"`` when the strongest line of the whole band lies outside the
    range and is more than ``out_of_range_margin_db`` stronger than the in-range peak.
    """
    x = np.asarray(x)
    rate = float(rate)
    if nfft is None:
        nfft = 1 << int(np.floor(np.log2(max(len(x), 16))))
        nfft = min(nfft, 1 << 18)
    if len(x) < nfft or nfft < 16:
        raise ValueError(f"acquire_carrier needs at least {max(nfft, 16)} samples (got {len(x)})")
    seg = x[:nfft].astype(np.complex64, copy=False)
    win = np.hanning(nfft).astype(np.float32)
    spec = np.fft.fftshift(np.fft.fft(seg * win))
    pw = (spec.real.astype(np.float64) ** 2 + spec.imag.astype(np.float64) ** 2)
    freqs = (np.arange(nfft) - nfft // 2) * (rate / nfft)
    bin_hz = rate / nfft
    floor = float(np.median(pw)) + 1e-300
    gain = float(np.sum(win)) ** 2  # a full-scale tone of amplitude 1 -> peak power gain
    inr = np.abs(freqs) <= search_hz
    if not inr.any():
        inr = np.abs(freqs) <= bin_hz
    k_in = int(np.flatnonzero(inr)[np.argmax(pw[inr])])
    k_all = int(np.argmax(pw))
    p_in, p_all = float(pw[k_in]), float(pw[k_all])
    snr = 10 * np.log10(p_in / floor)
    dbfs_in = 10 * np.log10(p_in / gain + 1e-300)
    dbfs_all = 10 * np.log10(p_all / gain + 1e-300)
    f_all = float(freqs[k_all])
    if not inr[k_all] and 10 * np.log10(p_all / (p_in + 1e-300)) > out_of_range_margin_db:
        return CarrierEstimate(STATUS_OUT_OF_RANGE, float("nan"), dbfs_in, snr, f_all, dbfs_all, bin_hz)
    if snr < min_snr_db:
        return CarrierEstimate(STATUS_NO_CARRIER, float("nan"), dbfs_in, snr, f_all, dbfs_all, bin_hz)
    lm = np.log(pw[max(k_in - 1, 0)] + 1e-300)
    l0 = np.log(pw[k_in] + 1e-300)
    lp = np.log(pw[min(k_in + 1, nfft - 1)] + 1e-300)
    f0 = float(freqs[k_in]) + _parabolic_offset(lm, l0, lp) * bin_hz
    f = refine_frequency(seg, rate, f0)
    if abs(f - f0) > bin_hz:  # refinement wandered (weak/modulated line): keep the coarse value
        f = f0
    return CarrierEstimate(STATUS_OK, f, dbfs_in, snr, f_all, dbfs_all, bin_hz)


def refine_frequency(x: np.ndarray, rate: float, f0: float) -> float:
    """Refine a tone's frequency estimate ``f0`` (Hz) by the phase advance between halves.

    The tone is demodulated by ``f0``, each half of ``x`` is averaged (Hann-weighted), and
    the phase difference of the two averages over the half-length gives the residual.
    Unambiguous for residuals below ``rate / len(x)`` (one FFT bin of the whole block).
    """
    n = len(x) // 2 * 2
    if n < 4:
        return float(f0)
    h = n // 2
    t = np.arange(n, dtype=np.float64)
    d = np.asarray(x[:n], dtype=np.complex128) * np.exp(-2j * np.pi * f0 * t / float(rate))
    w = np.hanning(h)
    a = np.sum(d[:h] * w)
    b = np.sum(d[h:] * w)
    if a == 0 or b == 0:
        return float(f0)
    dphi = np.angle(b * np.conj(a))
    return float(f0 + dphi / (2 * np.pi * h / float(rate)))


# --------------------------------------------------------------------------- NCO
def phasor(n: int, step: float, phase0: float = 0.0, block: int = 1024) -> np.ndarray:
    """``exp(j (phase0 + step k))`` for k = 0..n-1 as complex64 (step in rad/sample).

    Computed as an outer product of two short exponentials (float64 phases), so its cost is
    one complex multiply per sample and its phase error stays ~1e-7 rad-relative.
    """
    if n <= 0:
        return np.zeros(0, dtype=np.complex64)
    nb = -(-n // block)
    coarse = np.exp(1j * (phase0 + step * block * np.arange(nb, dtype=np.float64))).astype(np.complex64)
    fine = np.exp(1j * step * np.arange(block, dtype=np.float64)).astype(np.complex64)
    return (coarse[:, None] * fine[None, :]).ravel()[:n]


class Nco:
    """Phase-continuous mixer: ``y = x * exp(-j phi)`` with ``phi`` advancing by 2 pi f / rate.

    ``mix(x, freq_hz)`` shifts a line at ``+freq_hz`` to DC; the frequency may change between
    calls and the phase stays continuous. ``phase`` is the NCO phase (rad, in [0, 2 pi)) at
    the next sample. One implementation with :class:`dsp.nco.FrequencyShift` (this is that
    mixer at ``-freq_hz``: exact rational phase, no drift over long streams; outputs agree
    with the former float-phase mixer to ~1e-6, tests/test_carrier.py).
    """

    def __init__(self, rate: float, phase0: float = 0.0):
        self.rate = float(rate)
        self.reset(phase0)

    def mix(self, x: np.ndarray, freq_hz: float) -> np.ndarray:
        f = -float(freq_hz)
        if f != self._f:
            self._fs.set_frequency(f)
            self._f = f
        return self._fs.process(np.asarray(x, dtype=np.complex64))

    @property
    def phase(self) -> float:
        return float((-self._fs.phase) % (2 * np.pi))

    def reset(self, phase0: float = 0.0) -> None:
        self._f = 0.0
        self._fs = FrequencyShift(0.0, self.rate, -float(phase0))


def shift_frequency(x: np.ndarray, rate: float, freq_hz: float, phase0: float = 0.0) -> np.ndarray:
    """One-shot: multiply ``x`` by ``exp(-j (phase0 + 2 pi freq_hz n / rate))`` (line at +f -> DC)."""
    return Nco(rate, phase0).mix(x, freq_hz)


# --------------------------------------------------------------------------- tracking
class CarrierTracker:
    """Streaming carrier acquisition + frequency tracking + NCO shift to DC.

    Parameters: ``rate`` (samples/s); ``mode`` "auto"/"bistatic" (acquire within
    ``+-search_hz``) or "monostatic" (carrier at DC: no acquisition, CFO 0, no tracking);
    ``acquire_samples`` (default ~65 ms or 2**14..2**18 samples); ``track_block`` samples per
    loop update (default ~16 ms) and ``mean_block`` samples per carrier phasor (default
    rate/4000, i.e. 0.25 ms, whose sinc response puts subcarriers >= 4 kHz near its nulls);
    ``loop_gain`` of the first-order frequency loop.

    ``process(x)`` returns the shifted samples. During acquisition it holds samples and
    returns an empty array; once acquired the held samples come out first, so output
    sample k is always input sample k (count them). When acquisition fails (no carrier /
    out of range) the samples pass through unshifted and ``status`` says why.
    Updates happen on a grid of ``track_block`` samples counted from the first input, so
    the output does not depend on how the input is chunked.

    ``cfo_hz``: current NCO frequency (Hz); ``drift_hz_per_s``: smoothed drift estimate;
    ``estimate``: the acquisition's :class:`CarrierEstimate` (None in monostatic mode).
    """

    def __init__(self, rate: float, mode: str = "auto", search_hz: float = 250e3, min_snr_db: float = 20.0,
                 acquire_samples: Optional[int] = None, track_block: Optional[int] = None,
                 mean_block: Optional[int] = None, loop_gain: float = 0.5):
        if mode not in ("auto", "bistatic", "monostatic"):
            raise ValueError(f"mode must be auto, bistatic or monostatic (got {mode!r})")
        self.rate = float(rate)
        self.mode = mode
        self.search_hz = float(search_hz)
        self.min_snr_db = float(min_snr_db)
        if acquire_samples is None:
            acquire_samples = int(np.clip(1 << int(round(np.log2(self.rate * 0.065))), 1 << 14, 1 << 18))
        self.acquire_samples = int(acquire_samples)
        self.mean_block = int(mean_block or max(8, int(round(self.rate / 4000.0))))
        tb = int(track_block or round(self.rate * 0.016))
        self.track_block = max(self.mean_block * 4, tb // self.mean_block * self.mean_block)
        self.loop_gain = float(loop_gain)
        self.reset()

    def reset(self) -> None:
        """Forget everything (call after a discontinuity): re-acquire on the next samples."""
        self.nco = Nco(self.rate)
        self.cfo_hz = 0.0
        self.drift_hz_per_s = 0.0
        self.estimate: Optional[CarrierEstimate] = None
        self._held = []
        self._held_n = 0
        self._tail = np.zeros(0, dtype=np.complex64)  # partial track block (already shifted)
        self._carrier_ref = None  # carrier power at acquisition (per-sample)
        self.status = STATUS_OK if self.mode == "monostatic" else STATUS_PENDING
        self.updates = 0

    @property
    def tracking(self) -> bool:
        return self.status == STATUS_OK and self.mode != "monostatic"

    def process(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.complex64)
        if self.status == STATUS_PENDING:
            self._held.append(x)
            self._held_n += len(x)
            if self._held_n < self.acquire_samples:
                return np.zeros(0, dtype=np.complex64)
            x = np.concatenate(self._held)
            self._held, self._held_n = [], 0
            est = acquire_carrier(x, self.rate, self.search_hz, self.min_snr_db, nfft=self.acquire_samples)
            self.estimate = est
            self.status = est.status
            if est.ok:
                self.cfo_hz = est.freq_hz
                self._carrier_ref = 10 ** (est.power_dbfs / 10.0)
        if self.status != STATUS_OK:
            return x
        if self.mode == "monostatic":
            return x
        return self._track(x)

    def flush(self) -> np.ndarray:
        """End of stream: return samples still held for acquisition (acquiring on what there is)."""
        if self.status != STATUS_PENDING or not self._held_n:
            return np.zeros(0, dtype=np.complex64)
        self.acquire_samples = max(16, 1 << int(np.floor(np.log2(self._held_n))))
        if self._held_n < 16:
            x = np.concatenate(self._held)
            self._held, self._held_n = [], 0
            self.status = STATUS_NO_CARRIER
            return x
        return self.process(np.zeros(0, dtype=np.complex64))

    def _track(self, x: np.ndarray) -> np.ndarray:
        """Shift on the absolute grid of track blocks, updating the loop after each full block."""
        out = []
        pos = 0
        T = self.track_block
        while pos < len(x):
            need = T - len(self._tail)
            seg = x[pos:pos + need]
            pos += len(seg)
            y = self.nco.mix(seg, self.cfo_hz)
            out.append(y)
            if len(self._tail) + len(y) < T:
                self._tail = np.concatenate([self._tail, y])
                break
            blk = np.concatenate([self._tail, y]) if len(self._tail) else y
            self._tail = np.zeros(0, dtype=np.complex64)
            self._update(blk)
        return np.concatenate(out) if out else np.zeros(0, dtype=np.complex64)

    def _update(self, blk: np.ndarray) -> None:
        """One loop step from a full track block of shifted samples."""
        M = self.mean_block
        p = blk[: len(blk) // M * M].reshape(-1, M).mean(axis=1)
        power = float(np.mean(np.abs(p) ** 2))
        if self._carrier_ref is not None and power < self._carrier_ref * 0.01:
            return  # carrier faded by > 20 dB: hold the frequency
        c = np.sum(p[1:] * np.conj(p[:-1]))
        if c == 0:
            return
        err = float(np.angle(c)) * self.rate / (2 * np.pi * M)
        step = self.loop_gain * err
        self.cfo_hz += step
        dt = len(blk) / self.rate
        self.drift_hz_per_s += 0.1 * (step / dt - self.drift_hz_per_s)
        self.updates += 1


# --------------------------------------------------------------------------- DC removal
class DcRemover:
    """Remove a strong carrier at DC (monostatic leakage) and its slow drift.

    The carrier is estimated as the mean of consecutive blocks of ``block`` samples (default
    1 ms at ``rate``), aligned to the first input sample. A sample in block b gets the linear
    extrapolation of the two previous block means subtracted (``order=1``; ``order=0``
    subtracts the previous mean): zero latency, chunk-invariant, and a subcarrier at F only
    leaks into the estimate with the boxcar's response ~ 1/(pi F block/rate) (<= -24 dB at
    5 kHz with 1 ms blocks) and that leak lands near DC, not at F. Block 0 uses the running
    mean so far; block 1 the first mean.

    For a carrier drifting in phase at w rad/s the residual is ~ A (1.5 w block/rate)^2 / 2
    with ``order=1`` (about -40 dB for 10 Hz with 1 ms blocks).

    Not :class:`dsp.dc.DCTracker`: that one subtracts a one-pole IIR of the block means
    (time constant ``tau``; a DC drifting at ``v`` leaves ``v (tau + 1.5 block)``), this one
    the linear extrapolation of the last two means (a linear drift leaves ~0, a step is
    followed within two blocks); tests/test_carrier.py shows the difference, so the two stay.
    """

    def __init__(self, rate: float, block: Optional[int] = None, order: int = 1):
        if order not in (0, 1):
            raise ValueError("order must be 0 or 1")
        self.block = int(block or max(4, int(round(float(rate) * 1e-3))))
        self.order = order
        self.reset()

    def reset(self) -> None:
        self._pos = 0
        self._acc = 0j          # sum of the current partial block
        self._hist: Tuple[Optional[complex], Optional[complex]] = (None, None)  # (mu_{b-2}, mu_{b-1})

    def process(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.complex64)
        n = len(x)
        if n == 0:
            return x.copy()
        M = self.block
        o0 = self._pos % M
        first = min(n, M - o0)
        starts = np.concatenate([[0], np.arange(first, n, M)]).astype(np.int64)
        sums = np.add.reduceat(x.astype(np.complex128), ix(starts))
        ends = np.append(starts[1:], n)
        lens = ends - starts
        seg_off = np.zeros(len(starts), dtype=np.int64)
        seg_off[0] = o0
        complete = (seg_off + lens) == M
        seg_sums = sums.copy()
        seg_sums[0] += self._acc
        m2, m1 = self._hist
        prev1 = np.empty(len(starts), dtype=np.complex128)
        prev2 = np.empty(len(starts), dtype=np.complex128)
        have1 = np.zeros(len(starts), dtype=bool)
        have2 = np.zeros(len(starts), dtype=bool)
        for i in range(len(starts)):  # loop over blocks (>= 4 samples each, typically 1 ms)
            have1[i], have2[i] = m1 is not None, m2 is not None
            prev1[i] = m1 if m1 is not None else 0
            prev2[i] = m2 if m2 is not None else 0
            if complete[i]:
                m2, m1 = m1, seg_sums[i] / M
        # per-sample estimate
        seg_idx = np.repeat(np.arange(len(starts)), ix(lens))
        off = (o0 + np.arange(n)) % M
        est = np.empty(n, dtype=np.complex128)
        h1 = have1[seg_idx]
        h2 = have2[seg_idx]
        both = h1 & h2 if self.order == 1 else np.zeros(n, dtype=bool)
        only1 = h1 & ~both
        none = ~h1
        if both.any():
            d = (M + off[both] - (M - 1) / 2.0) / M
            p1 = prev1[seg_idx[both]]
            est[both] = p1 + (p1 - prev2[seg_idx[both]]) * d
        if only1.any():
            est[only1] = prev1[seg_idx[only1]]
        if none.any():  # still inside block 0: running mean up to and including each sample
            k = np.flatnonzero(none)
            cs = np.cumsum(x[k].astype(np.complex128)) + self._acc
            est[k] = cs / (off[k] + 1)
        # carry
        self._hist = (m2, m1)
        self._acc = 0j if complete[-1] else complex(seg_sums[-1])
        self._pos += n
        return (x - est).astype(np.complex64)
