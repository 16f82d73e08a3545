"""Tone-frequency estimation with sub-bin accuracy, for frequency-coded backscatter tags.

Conventions
-----------
* Complex baseband ``x[n]``, ``n = 0 .. N-1``, sample rate ``rate`` (samples/s); frequencies in
  Hz, positive above the SDR centre. A spectrum here is ``X = fft(x)`` with *no* window
  (rectangular) and *no* zero padding; bin ``k`` is frequency ``k * rate / N`` (negative
  frequencies at ``k < 0`` wrap to ``N + k``).
* A square-wave load modulation at F around a carrier at offset ``c`` (the CFO) puts lines at
  ``c +- k F`` for odd ``k`` with amplitudes ``1/k`` of the fundamental. Each line's frequency
  is estimated separately (coarse bin + Candan's bias-corrected Jacobsen interpolation), and
  the pair at ``+-k`` gives ``F_k = (f_up - f_lo) / (2 k)``, in which ``c`` cancels exactly
  (also a CFO drift common to both lines). ``F`` is the inverse-variance weighted mean of the
  usable ``F_k`` (weight ``k^2 * SNR_k``: the ``k``-th pair has ``1/k^2`` of the power but a
  ``k`` times larger frequency lever).
* SNR of a line: ``|A|^2 / sigma^2`` per sample (complex noise variance ``sigma^2``); in the
  FFT the line's bin holds ``|A N|^2`` and noise bins ``N sigma^2`` on average.
"""

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np
import scipy.fft as _fft

# --------------------------------------------------------------------------- bounds


def crb_tone_hz(snr: float, n: int, rate: float) -> float:
    """Cramer-Rao bound (standard deviation, Hz) for the frequency of one complex tone.

    ``snr`` = |A|^2 / sigma^2 per sample (linear), ``n`` samples at ``rate``; amplitude and
    phase unknown: var = 6 rate^2 / ((2 pi)^2 snr n (n^2 - 1)).
    """
    return float(np.sqrt(6.0 * rate ** 2 / ((2 * np.pi) ** 2 * snr * n * (n * n - 1.0))))


def crb_subcarrier_hz(snr_fundamental: float, n: int, rate: float, harmonics: Sequence[int] = (1,)) -> float:
    """CRB (std, Hz) for F from the line pairs ``c +- k F`` (``c`` unknown), square-wave powers.

    ``snr_fundamental`` is the SNR of *one* fundamental sideband; the k-th pair has SNR
    ``snr / k^2`` per line. Each line contributes Fisher information ``k^2 I(snr_k)`` on F; the
    symmetric pairs decouple F from c, so the informations add.
    """
    info = 0.0
    for k in harmonics:
        snr_k = snr_fundamental / (k * k)
        info += 2 * k * k / crb_tone_hz(snr_k, n, rate) ** 2
    return float(1.0 / np.sqrt(info))


# --------------------------------------------------------------------------- interpolation


def spectrum(x: np.ndarray, overwrite: bool = False) -> np.ndarray:
    """Unwindowed FFT of ``x`` (complex64 in -> complex64 out); ``overwrite`` lets the FFT
    reuse ``x``'s memory (its content is undefined afterwards)."""
    return _fft.fft(np.asarray(x), overwrite_x=overwrite)


def candan_delta(xm1: complex, x0: complex, xp1: complex, n: int) -> float:
    """Fractional-bin offset in (-0.5, 0.5] of a tone from three adjacent bins (rectangular window).

    Jacobsen's estimator with Candan's (2011) bias correction ``tan(pi/N)/(pi/N)``.
    """
    den = 2 * x0 - xm1 - xp1
    if den == 0:
        return 0.0
    d = float(np.real((xm1 - xp1) / den))
    d *= np.tan(np.pi / n) / (np.pi / n)
    return float(np.clip(d, -0.5, 0.5))


def peak_bin(p: np.ndarray, lo: int, hi: int) -> int:
    """Index (absolute, may be negative or >= N: taken modulo N) of the largest ``p`` in [lo, hi]."""
    n = len(p)
    idx = np.arange(lo, hi + 1)
    return int(idx[int(np.argmax(p[idx % n]))])


def refine_line(X: np.ndarray, k: int) -> Tuple[float, float]:
    """Sub-bin position (bins, signed like ``k``) and peak power near integer bin ``k``.

    ``k`` is first moved to the larger neighbour if that neighbour is larger (local max). The
    power is the line's ``|A N|^2`` estimate: the peak bin corrected for the rectangular
    window's scalloping at the interpolated offset, ``|X[k]|^2 (pi d / sin(pi d))^2``.
    """
    n = len(X)
    a = np.abs(X[[(k - 1) % n, k % n, (k + 1) % n]]) ** 2
    if a[0] > a[1] or a[2] > a[1]:
        k = k - 1 if a[0] > a[2] else k + 1
    xm1, x0, xp1 = X[(k - 1) % n], X[k % n], X[(k + 1) % n]
    d = candan_delta(complex(xm1), complex(x0), complex(xp1), n)
    scallop = (np.pi * d / np.sin(np.pi * d)) ** 2 if d != 0 else 1.0
    return k + d, float(abs(x0) ** 2 * scallop)


def estimate_tone(x: np.ndarray, rate: float, f_lo: float, f_hi: float, X: Optional[np.ndarray] = None) -> float:
    """Frequency (Hz) of the strongest tone in [f_lo, f_hi] Hz (interpolated FFT, Candan)."""
    n = len(x) if X is None else len(X)
    if X is None:
        X = spectrum(x)
    p = np.abs(X) ** 2
    df = rate / n
    k = peak_bin(p, int(np.floor(f_lo / df)), int(np.ceil(f_hi / df)))
    pos, _ = refine_line(X, k)
    return pos * df


def refine_tone_ml(x: np.ndarray, rate: float, f0: float, iterations: int = 6) -> float:
    """Maximum-likelihood refinement of one tone's frequency (Hz) from a start ``f0`` within
    about half a bin: damped Newton steps on the periodogram ``|sum x[n] exp(-j 2 pi f n / rate)|^2``
    with backtracking (each step must increase it). Costs a few length-N dot products per
    iteration: for short records and reference figures, not the streaming path.
    """
    x = np.asarray(x, np.complex128)
    n = np.arange(len(x), dtype=np.float64) - (len(x) - 1) / 2.0  # centred: better conditioned
    w = -2j * np.pi * n / rate
    bin_hz = rate / len(x)

    def per(f):
        return abs(np.sum(x * np.exp(w * f))) ** 2

    f = float(f0)
    pf = per(f)
    for _ in range(iterations):
        e = x * np.exp(w * f)
        s0, s1, s2 = e.sum(), (w * e).sum(), (w * w * e).sum()
        g = 2 * np.real(np.conj(s0) * s1)
        h = 2 * (abs(s1) ** 2 + np.real(np.conj(s0) * s2))
        step = -g / h if h < 0 else np.sign(g) * 0.1 * bin_hz
        step = float(np.clip(step, -0.5 * bin_hz, 0.5 * bin_hz))
        for _ in range(12):
            pn = per(f + step)
            if pn >= pf:
                break
            step *= 0.5
        else:
            break
        f, pf = f + step, pn
        if abs(step) < 1e-7 * bin_hz:
            break
    return f


# --------------------------------------------------------------------------- noise floor


def noise_floor(p: np.ndarray, lo: int, hi: int) -> float:
    """Mean noise power per bin in [lo, hi] (bins modulo N): median / ln 2 (robust to lines)."""
    n = len(p)
    idx = np.arange(lo, hi + 1) % n
    return float(np.median(p[idx]) / np.log(2.0))


# --------------------------------------------------------------------------- carrier


@dataclass(frozen=True)
class CarrierPeak:
    """Carrier found in a spectrum: ``offset_hz`` (CFO), ``snr_db`` (peak bin over the noise
    floor), ``power_dbfs`` (10 log10 of |A|^2, full-scale complex tone = 0 dBFS), ``found``
    (above the threshold within the search range) and ``outside`` (a stronger carrier-like
    peak lies outside the search range)."""

    offset_hz: float
    snr_db: float
    power_dbfs: float
    found: bool
    outside: bool = False


def find_carrier(X: np.ndarray, rate: float, search_hz: float, min_snr_db: float = 25.0) -> CarrierPeak:
    """Strongest line within +-``search_hz`` of DC (interpolated), with a detection decision."""
    n = len(X)
    p = np.abs(X) ** 2
    df = rate / n
    kmax = int(min(np.floor(search_hz / df), n // 2 - 2))
    k = peak_bin(p, -kmax, kmax)
    pos, pk = refine_line(X, k)
    floor = float(np.median(p) / np.log(2.0)) + 1e-30
    snr_db = 10 * np.log10(pk / floor + 1e-30)
    outside = False
    if 2 * kmax + 1 < n:
        kk = int(np.argmax(p))
        kk = kk - n if kk > n // 2 else kk
        if abs(kk) > kmax and p[kk % n] > 4 * pk and 10 * np.log10(p[kk % n] / floor) >= min_snr_db:
            outside = True
    power_dbfs = 10 * np.log10(pk / float(n) ** 2 + 1e-300)
    return CarrierPeak(pos * df, float(snr_db), float(power_dbfs), bool(snr_db >= min_snr_db and not outside), outside)


# --------------------------------------------------------------------------- subcarrier


@dataclass(frozen=True)
class SubcarrierEstimate:
    """Estimate of a square-wave subcarrier F from the line pairs around a carrier.

    ``frequency_hz``: F; ``std_hz``: predicted standard deviation (CRB at the measured SNR,
    NaN when not detected); ``snr_db``: SNR of the fundamental pair (mean of its two lines,
    peak bin over noise bin, i.e. ``|A|^2 N / sigma^2``); ``power_dbfs``: fundamental pair's
    total power (dBFS); ``detected``: the fundamental pair passed ``min_snr_db``;
    ``harmonics_used``: the k whose pairs entered the estimate; ``cfo_hz``: carrier offset
    implied by the fundamental pair, (f_up + f_lo) / 2."""

    frequency_hz: float
    std_hz: float
    snr_db: float
    power_dbfs: float
    detected: bool
    harmonics_used: Tuple[int, ...]
    cfo_hz: float


def _pw(X: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """|X[idx]|^2 in float64 for bin indices taken modulo len(X)."""
    v = X[np.mod(idx, len(X))]
    return v.real.astype(np.float64) ** 2 + v.imag.astype(np.float64) ** 2


def band_noise(X: np.ndarray, lo: int, hi: int) -> float:
    """Mean noise power per bin over bins [lo, hi] (modulo N): median / ln 2, robust to lines."""
    return float(np.median(_pw(X, np.arange(lo, hi + 1))) / np.log(2.0))


def _joint_coarse(X: np.ndarray, c0: int, m_lo: int, m_hi: int, harmonics: Sequence[int]) -> int:
    """Integer F-bin m in [m_lo, m_hi] maximizing the summed power of the lines c0 +- k m."""
    m = np.arange(m_lo, m_hi + 1)
    score = np.zeros(len(m))
    for k in harmonics:  # equal weights: the ML metric for independent complex amplitudes
        score += _pw(X, c0 + k * m) + _pw(X, c0 - k * m)
    return int(m[int(np.argmax(score))])


def estimate_subcarrier(X: np.ndarray, rate: float, cfo_hz: float, f_lo: float, f_hi: float,
                        harmonics: Sequence[int] = (1, 3), min_snr_db: float = 12.0,
                        harmonic_min_snr_db: float = 10.0, noise: Optional[float] = None) -> SubcarrierEstimate:
    """Estimate F in [f_lo, f_hi] Hz from the spectrum ``X`` of a window with carrier at ``cfo_hz``.

    The coarse search sums the powers of every line ``cfo +- k F`` (``k`` in ``harmonics``,
    lines beyond Nyquist dropped) over candidate bins; each line is then refined (Candan) and
    the pairs combined (see the module docstring). ``noise``: noise power per bin (default: the
    robust floor over the fundamental search intervals). ``min_snr_db`` applies to the
    fundamental pair's mean line SNR; a harmonic pair enters only when both its lines pass
    ``harmonic_min_snr_db``. Only the bins in the search intervals are read (cost independent
    of N apart from the FFT the caller made).
    """
    n = len(X)
    df = rate / n
    c_bin = cfo_hz / df
    m_lo, m_hi = int(np.floor(f_lo / df)), int(np.ceil(f_hi / df))
    half = n // 2 - 2
    usable = [k for k in harmonics if abs(c_bin) + k * m_hi < half]
    if 1 not in usable:
        usable = [1] + list(usable)
    c0 = int(round(c_bin))
    m = _joint_coarse(X, c0, m_lo, m_hi, usable)
    if noise is None:
        # reference bins beside the fundamental lines, more than `gap` bins from them (the
        # rectangular window's sidelobes of a strong line would raise a median taken close by)
        gap = max(64, (m_hi - m_lo) // 2)
        span = max(256, m_hi - m_lo)
        ref = np.concatenate([np.arange(m + gap, m + gap + span), np.arange(max(m - gap - span, 1), max(m - gap, 2))])
        noise = float(np.median(np.concatenate([_pw(X, c0 + ref), _pw(X, c0 - ref)])) / np.log(2.0))
    noise = max(noise, 1e-30)
    used, fks, wts = [], [], []
    fund = None
    for k in usable:
        up, pu = refine_line(X, c0 + k * m)
        lo, pl = refine_line(X, c0 - k * m)
        snr_u, snr_l = pu / noise, pl / noise
        if k == 1:
            fund = (up, lo, pu, pl, snr_u, snr_l)
        elif min(snr_u, snr_l) < 10 ** (harmonic_min_snr_db / 10):
            continue
        fk = (up - lo) * df / (2 * k)
        snr_pair = 2.0 / (1.0 / max(snr_u, 1e-12) + 1.0 / max(snr_l, 1e-12))  # harmonic mean of the two
        used.append(k)
        fks.append(fk)
        wts.append(k * k * snr_pair)
    up, lo, pu, pl, snr_u, snr_l = fund
    snr_f = 0.5 * (snr_u + snr_l)
    detected = bool(snr_f >= 10 ** (min_snr_db / 10))
    if not detected:
        used, fks, wts = [1], [fks[0]], [wts[0]]
    wts = np.asarray(wts)
    f_est = float(np.sum(wts * np.asarray(fks)) / np.sum(wts))
    # predicted std: per-sample line SNR = bin SNR / N
    snr_line = max(snr_f - 1.0, 1e-12) / n
    std = crb_subcarrier_hz(snr_line, n, rate, used) if detected else float("nan")
    power = (pu + pl) / float(n) ** 2
    return SubcarrierEstimate(f_est, std, float(10 * np.log10(max(snr_f, 1e-30))),
                              float(10 * np.log10(max(power, 1e-300))), detected, tuple(used),
                              float((up + lo) * df / 2))


# --------------------------------------------------------------------------- carrier phase


def remove_carrier_phase(x: np.ndarray, block: int, min_block_snr_db: float = 20.0) -> Tuple[bool, float]:
    """Strip a strong DC carrier's phase noise from ``x`` (in place), block by block.

    ``x`` has its carrier at (or within a few Hz of) DC. Each run of ``block`` samples is
    multiplied by the conjugate unit phasor of its own mean (the last partial run uses the
    previous block's), so sidebands riding on the carrier lose the carrier's phase noise and
    residual frequency error (up to about ``rate / (2 block)``). The boxcar mean passes
    subcarriers at ``f`` with gain ``|sinc(f block / rate)|``, small for f >> rate / block.

    Applied only when the carrier's power in a block mean is at least ``min_block_snr_db``
    above the rest's contribution (``(mean|x|^2 - P_c) / block``), so the phase estimates are
    good (error ~ 1 / sqrt(2 SNR) rad) and a capture with no strong carrier is left alone
    (derotating noise by its own phase would fabricate a DC line).

    Returns ``(applied, step_rad)``: whether ``x`` was changed, and the carrier's mean phase
    advance per block before the change (``step_rad * rate / (2 pi block)`` is its residual
    frequency in Hz; 0.0 when not applied).
    """
    n = len(x)
    nb = n // block
    if nb < 2:
        return False, 0.0
    body = x[:nb * block].reshape(nb, block)
    means = body.sum(axis=1) / np.float32(block)     # (no BLAS: its threading costs here)
    pc = float(np.einsum("i,i->", means.view(np.float32), means.view(np.float32))) / nb
    xf = x.view(np.float32)
    ptot = float(np.einsum("i,i->", xf, xf)) / n
    rest = max(ptot - pc, 1e-30) / block
    if pc < rest * 10 ** (min_block_snr_db / 10):
        return False, 0.0
    step = float(np.angle(np.sum(means[1:] * np.conj(means[:-1]))))
    mag = np.abs(means)
    mag[mag == 0] = 1.0
    u = np.conj(means / mag).astype(np.complex64)
    body *= u[:, None]
    if nb * block < n:
        x[nb * block:] *= u[-1]
    return True, step
