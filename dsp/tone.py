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

from .indexing import ix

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
    ``X`` is a spectrum array or a :class:`PrunedSpectrum` (one read of five bins).
    """
    n = len(X)
    v = np.asarray(X[np.arange(k - 2, k + 3) % n], dtype=np.complex128)
    a = np.abs(v[1:4]) ** 2
    j = 2
    if a[0] > a[1] or a[2] > a[1]:
        j = 1 if a[0] > a[2] else 3
    k = k + (j - 2)
    xm1, x0, xp1 = complex(v[j - 1]), complex(v[j]), complex(v[j + 1])
    d = candan_delta(xm1, x0, xp1, n)
    scallop = (np.pi * d / np.sin(np.pi * d)) ** 2 if d != 0 else 1.0
    return k + d, float(abs(x0) ** 2 * scallop)


def _dirichlet(u: np.ndarray, n: int) -> np.ndarray:
    """``sum_{t<n} exp(-2 pi j u t / n)`` at real bin offsets ``u``: the DFT of a unit tone
    ``exp(+2 pi j f t / n)`` at bin ``k`` is ``D(k - f)`` (value ``n`` at ``u = 0``)."""
    u = np.asarray(u, dtype=np.float64)
    den = np.sin(np.pi * u / n)
    tiny = np.abs(den) < 1e-12
    ratio = np.where(tiny, float(n), np.sin(np.pi * u) / np.where(tiny, 1.0, den))
    return np.exp(-1j * np.pi * u * (n - 1) / n) * ratio


def _ml_metric(j: np.ndarray, v: np.ndarray, n: int, f: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Concentrated LS metric ``J`` and amplitude ``a`` of the line model, for lines ``i`` with
    bins ``j[i]`` (float), values ``v[i]`` and candidate positions ``f[i, c]`` (bins)."""
    d = _dirichlet(j[:, None, :] - f[:, :, None], n)                 # (lines, candidates, bins)
    c = np.einsum("icj,ij->ic", d.conj(), v)
    e = np.einsum("icj,icj->ic", d.real, d.real) + np.einsum("icj,icj->ic", d.imag, d.imag)
    return np.abs(c) ** 2 / e, c / e


def refine_lines_ml(X: np.ndarray, ks: Sequence[int], half_width: int = 4,
                    iterations: int = 3) -> Tuple[np.ndarray, np.ndarray]:
    """Maximum-likelihood positions (bins, like :func:`refine_line`) and powers of the lines
    near the integer bins ``ks``, all lines fitted together (vectorized).

    Model per line: ``X[j] = a D(j - f) + noise`` on the ``2 half_width + 1`` bins around it,
    ``D`` the rectangular window's exact (Dirichlet) response and the noise white across bins
    (as for white noise in time), so least squares is ML on these bins: ``a`` is solved in
    closed form and the concentrated metric ``J(f) = |sum conj(D(j - f)) X[j]|^2 / sum |D(j -
    f)|^2`` is maximized by Newton steps (central differences, the three points in one
    evaluation; steps clipped to 0.25 bin, kept only when J does not decrease) from the Candan
    estimate, which is already close. Bins far from a line carry little information, so 9
    bins give nearly the full-record ML accuracy (~1.05x the CRB against Candan's ~1.5x).
    Power: ``|a|^2 N^2``, the scale of :func:`refine_line`. A line keeps its Candan values when
    one of its bins is not finite or the fit wanders more than 0.75 bin (interference).
    """
    n = len(X)
    cand = [refine_line(X, int(k)) for k in ks]
    pos = np.array([c[0] for c in cand], dtype=np.float64)
    pw = np.array([c[1] for c in cand], dtype=np.float64)
    if not len(pos):
        return pos, pw
    off = np.arange(-half_width, half_width + 1)
    k0 = np.round(pos).astype(np.int64)
    jj = k0[:, None] + off[None, :]
    v = np.asarray(X[(jj % n).ravel()], dtype=np.complex128).reshape(jj.shape)
    ok = np.all(np.isfinite(v), axis=1)
    v[~ok] = 0.0
    j = jj.astype(np.float64)
    h = 1e-3
    cols = np.array([-h, 0.0, h])
    f = pos.copy()
    jv, av = _ml_metric(j, v, n, f[:, None] + cols[None, :])
    active = ok.copy()
    for _ in range(iterations):
        c2 = (jv[:, 2] - 2 * jv[:, 1] + jv[:, 0]) / (h * h)
        active &= c2 < 0
        if not active.any():
            break
        step = np.where(active, np.clip(-(jv[:, 2] - jv[:, 0]) / (2 * h) / np.where(c2 < 0, c2, -1.0), -0.25, 0.25), 0.0)
        jn, an = _ml_metric(j, v, n, (f + step)[:, None] + cols[None, :])
        take = active & (jn[:, 1] >= jv[:, 1])
        f = np.where(take, f + step, f)
        jv = np.where(take[:, None], jn, jv)
        av = np.where(take[:, None], an, av)
        active = take & (np.abs(step) >= 1e-5)
    good = ok & (np.abs(f - pos) <= 0.75)
    return np.where(good, f, pos), np.where(good, np.abs(av[:, 1]) ** 2 * float(n) ** 2, pw)


def refine_line_ml(X: np.ndarray, k: int, half_width: int = 4, iterations: int = 3) -> Tuple[float, float]:
    """One line of :func:`refine_lines_ml`: (position in bins, power)."""
    p, w = refine_lines_ml(X, [k], half_width, iterations)
    return float(p[0]), float(w[0])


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


# --------------------------------------------------------------------------- pruned spectrum

#: polyphase branch counts tried, in order of preference (first-stage FFTs of length N / L)
PRUNED_BRANCHES = (8, 10, 16, 5, 4, 20, 2)


def pruned_branches(n: int, min_len: int = 1024) -> int:
    """Branch count L for :class:`PrunedSpectrum` of length ``n``: the first of
    :data:`PRUNED_BRANCHES` dividing ``n`` with ``n / L >= min_len``, else 1 (a plain FFT)."""
    for b in PRUNED_BRANCHES:
        if n % b == 0 and n // b >= min_len:
            return b
    return 1


class PrunedSpectrum:
    """The length-N DFT of ``x`` (no window, no padding), computed only at the bins read.

    Four-step (Cooley-Tukey) split ``N = M L`` with ``n = s + L r``: the first stage is the
    ``L`` M-point FFTs of the polyphase branches ``x[s::L]`` (one strided 2-D FFT, cheaper than
    one N-point FFT); bin ``k = k1 + M k2`` is then ``G[k] = sum_s w_L^(s k2) w_N^(s k1)
    Z_s[k1]`` (``w_N = exp(-2 pi j / N)``), evaluated for the requested bins only (``2 L``
    complex multiply-adds per bin, tables cached per size). Exact: the same DFT as
    ``spectrum(x)`` to float32 rounding.

    ``shift`` (integer bins): the object is the spectrum of ``x[n] exp(-2 pi j shift n / N)``,
    i.e. ``self[k] = G[k + shift]`` -- a frequency shift by a whole number of bins done by
    indexing instead of a full-rate NCO pass. Indexing takes an int (-> complex) or an integer
    array / list / slice (-> complex64 array); indices are taken modulo N. ``len()`` is N, so the
    kernels of this module accept it wherever they take a spectrum array. :meth:`full` builds
    the whole (shifted) spectrum when needed (second stage for all bins: one twiddle multiply
    and M L-point FFTs).
    """

    def __init__(self, x: np.ndarray, shift: int = 0, branches: Optional[int] = None, overwrite: bool = False):
        x = np.asarray(x)
        n = len(x)
        self.n = n
        self.shift = int(shift)
        self.branches = pruned_branches(n) if branches is None else int(branches)
        if self.branches < 1 or n % self.branches:
            raise ValueError(f"branches must divide the length {n} (got {self.branches})")
        self.m = n // self.branches
        if self.branches == 1:
            self._z = _fft.fft(x, overwrite_x=overwrite)
        else:
            self._z = _fft.fft(x.reshape(self.m, self.branches), axis=0, overwrite_x=overwrite)
        self._full: Optional[np.ndarray] = None
        self._dense: Optional[np.ndarray] = None

    def __len__(self) -> int:
        return self.n

    def bins(self, k) -> np.ndarray:
        """DFT values at integer bins ``k`` (array-like, any sign; modulo N): complex64 from
        the four-step tables (complex128 sums), complex128 for a plain FFT."""
        k = (np.asarray(k, dtype=np.int64) + self.shift) % self.n
        if self._full is not None:
            return self._full[(k - self.shift) % self.n]
        if self.branches == 1:
            return self._z[k]
        if k.ndim != 1:
            return self.bins(k.ravel() - self.shift).reshape(k.shape)
        tw, fl = _four_step_tables(self.m, self.branches)
        m = self.m
        if len(k) > 2:
            d = int(k[1] - k[0])
            lo = int(k[0])
            hi = lo + d * (len(k) - 1)
            if d > 0 and lo // m == hi // m and k[-1] == hi and np.array_equal(k, np.arange(lo, hi + 1, d)):
                return self._block_run(lo, hi + 1, d)
        k1 = k % m
        rows = np.take(self._z, ix(k1), axis=0)
        rows *= np.take(tw, ix(k1), axis=0)
        return np.einsum("ij,ij->i", rows, np.take(fl, ix(k // m), axis=0))

    def _block_run(self, lo: int, hi: int, step: int = 1) -> np.ndarray:
        """Unshifted bins ``lo, lo + step, ... < hi`` with ``0 <= lo < hi <= N`` inside one
        block of M bins (``lo // M == (hi - 1) // M``): slices instead of gathers."""
        tw, fl = _four_step_tables(self.m, self.branches)
        a, b = lo % self.m, (hi - 1) % self.m + 1
        rows = self._z[a:b:step] * tw[a:b:step]
        f = fl[lo // self.m]
        acc = rows[:, 0].copy()                    # (f[0] = 1; no BLAS: its threads cost more here)
        for s in range(1, self.branches):
            acc += rows[:, s] * f[s]
        return acc

    def run(self, lo: int, hi: int) -> np.ndarray:
        """Bins ``lo .. hi`` inclusive (``hi - lo < N``; any sign, modulo N) as one array."""
        lo, hi = int(lo), int(hi)
        if hi < lo:
            return np.zeros(0, np.complex64)
        if self._full is not None or self.branches == 1:
            return self.bins(np.arange(lo, hi + 1))
        a = (lo + self.shift) % self.n
        e = a + (hi - lo) + 1                      # exclusive end, may pass N
        parts = []
        while a < e:
            stop = min(e, (a // self.m + 1) * self.m)   # end of this block of M bins (or of the run)
            if a >= self.n:
                parts.append(self._block_run(a - self.n, stop - self.n))
            else:
                parts.append(self._block_run(a, min(stop, self.n)))
                if stop > self.n:                        # (cannot happen: N is a multiple of M)
                    stop = self.n
            a = stop
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def __getitem__(self, k):
        if isinstance(k, slice):
            k = np.arange(self.n)[k]
        if np.ndim(k) == 0:
            return complex(self.bins(np.asarray([k]))[0])
        return self.bins(k)

    def dense(self, runs: Sequence[Tuple[int, ...]]) -> np.ndarray:
        """A length-N complex64 array holding this spectrum's bins over the given runs and NaN
        elsewhere (or bins filled by earlier calls on this object): a plain array for kernels
        that index a spectrum many times. A run is ``(lo, hi)`` (inclusive, shifted index, any
        sign, modulo N) or ``(lo, hi, step)`` (every ``step``-th bin from ``lo``)."""
        if self._full is not None or self.branches == 1:
            return self.full()
        if self._dense is None:
            self._dense = np.full(self.n, np.nan, dtype=np.complex64)
        for r in runs:
            lo, hi = int(r[0]), int(r[1])
            step = int(r[2]) if len(r) > 2 else 1
            if hi < lo:
                continue
            if step == 1:
                v = self.run(lo, hi)
                i = lo % self.n
                j = min(self.n, i + len(v))
                self._dense[i:j] = v[:j - i]
                if j - i < len(v):
                    self._dense[:len(v) - (j - i)] = v[j - i:]
            else:
                k = np.arange(lo, hi + 1, step)
                self._dense[k % self.n] = self.bins(k)
        return self._dense

    def quiet_outside(self, ex: int, limit: float, max_exact_rows: Optional[int] = None) -> bool:
        """Whether every bin ``k`` with ``ex <= k <= N - ex`` (shifted index: all but the
        ``|k| < ex`` zone around DC) has ``|X[k]|^2 <= limit``.

        Screens the polyphase rows first: ``|X[k1 + M k2]|^2 <= L sum_s |Z_s[k1]|^2`` for every
        k2 (tight for a single line), so rows whose bound is at most ``limit`` need no second stage; the few rows that
        fail it (a strong line's own row, e.g. the carrier's) get their ``L`` bins exactly.
        More than ``max_exact_rows`` (default M / 16) failing rows: the whole spectrum is made.
        """
        n = self.n
        ex = int(ex)
        if self.branches == 1 or self._full is not None:
            p = np.abs(self.full()[ex:n - ex + 1])
            return not len(p) or float(np.max(p)) ** 2 <= limit
        zf = self._z.view(np.float32)
        bound = self.branches * np.einsum("ij,ij->i", zf, zf)      # L sum_s |Z_s|^2 (Cauchy-Schwarz)
        rows = np.flatnonzero(bound > limit)
        if max_exact_rows is None:
            max_exact_rows = max(16, self.m // 16)
        if len(rows) > max_exact_rows:
            p = np.abs(self.full()[ex:n - ex + 1])
            return not len(p) or float(np.max(p)) ** 2 <= limit
        if not len(rows):
            return True
        tw, _ = _four_step_tables(self.m, self.branches)
        g = _fft.fft(self._z[rows] * tw[rows], axis=1)             # bins rows + M k2 (unshifted)
        k = (rows[:, None] + self.m * np.arange(self.branches)[None, :] - self.shift) % n
        outside = (k >= ex) & (k <= n - ex)
        pw = g.real.astype(np.float64) ** 2 + g.imag.astype(np.float64) ** 2
        return bool(np.all(pw[outside] <= limit))

    def full(self) -> np.ndarray:
        """The whole shifted spectrum as a complex64 array of length N (cached)."""
        if self._full is None:
            if self.branches == 1:
                g = self._z
            else:
                tw, _ = _four_step_tables(self.m, self.branches)
                g = _fft.fft(self._z * tw, axis=1, overwrite_x=True).T.ravel()   # [k1, k2] is bin k1 + M k2
            self._full = np.roll(g, -self.shift) if self.shift else g
        return self._full


_TABLES: dict = {}


def _four_step_tables(m: int, branches: int) -> Tuple[np.ndarray, np.ndarray]:
    """Twiddles ``exp(-2 pi j s k1 / (M L))`` (M x L) and the L-point DFT matrix (complex64),
    cached for the last two sizes."""
    key = (m, branches)
    t = _TABLES.get(key)
    if t is None:
        n = m * branches
        s = np.arange(branches, dtype=np.int64)
        ph = (np.arange(m, dtype=np.int64)[:, None] * s[None, :]) % n     # exact integer phase
        tw = np.exp(-2j * np.pi * (ph / n)).astype(np.complex64)
        fl = np.exp(-2j * np.pi * ((s[:, None] * s[None, :]) % branches) / branches).astype(np.complex64)
        if len(_TABLES) >= 2:
            _TABLES.pop(next(iter(_TABLES)))
        t = _TABLES[key] = (tw, fl)
    return t


# --------------------------------------------------------------------------- carrier derotation


@dataclass(frozen=True)
class Derotation:
    """Result of :func:`derotate_carrier`: ``applied`` (the per-block carrier phase was
    removed), ``step_rad`` (the carrier's mean phase advance per block after the NCO shift,
    before derotation; 0.0 when not applied), ``shift_bins`` (integer part of the NCO shift,
    in bins of the window: pass it to :class:`PrunedSpectrum`)."""

    applied: bool
    step_rad: float
    shift_bins: int


def derotate_carrier(x: np.ndarray, rate: float, block: int, freq_hz: float = 0.0,
                     min_block_snr_db: float = 20.0) -> Derotation:
    """Shift a carrier at ``freq_hz`` to DC and strip its phase noise, in place, in one pass.

    Equivalent (see below for the phase error) to ``x *= exp(-j 2 pi f n /
    rate)`` (``n`` = 0 .. N-1 from the window start) followed by
    :func:`remove_carrier_phase`, but with a single full-rate multiply: the block means of the
    shifted signal come from one matrix-vector product with the block's phasor (the shifted
    signal is never formed), the shift is split into a whole number of bins ``k_int =
    round(f N / rate)`` -- returned, for the spectrum to apply by indexing -- and a fraction of
    a bin (|.| <= 1/2 bin) applied as a constant phase per sub-block of ``sub`` samples (the
    largest of 16, 8, 4, 2, 1 dividing ``block``; its phase at the sub-block centre) together
    with the block's derotation phasor. The phase error is at most ``pi sub / (2 N)`` rad
    (5e-5 rad for N = 5e5, sub = 16): spurs of the carrier at multiples of ``rate / sub``
    about 90 dB below it. Afterwards the DFT of ``x`` at bin ``k + k_int`` is the
    DFT of the shifted, derotated window at bin ``k``.

    The derotation rule, its detection threshold and the last partial block are those of
    :func:`remove_carrier_phase`. When it is not applied (weak carrier, or fewer than two
    blocks), only the NCO shift is applied. Phase sign: a carrier at
    ``+freq_hz`` (``exp(+j 2 pi f n / rate)``) ends at DC.
    """
    n = len(x)
    block = int(block)
    nb = n // block
    omega = 2 * np.pi * float(freq_hz) / float(rate)
    k_int = int(round(float(freq_hz) * n / float(rate)))
    omega_r = omega - 2 * np.pi * k_int / n
    if nb < 2:   # too short for block phases: the fractional shift alone, sample by sample
        x *= np.exp(-1j * omega_r * np.arange(n, dtype=np.float64)).astype(np.complex64)
        return Derotation(False, 0.0, k_int)
    body = x[:nb * block].reshape(nb, block)
    if omega == 0.0:
        sums = body.sum(axis=1)
    else:
        # sum_j x[b, j] exp(-j omega j) as two real dot products over the float32 view
        # (x_re cos + x_im sin, x_im cos - x_re sin): einsum's float32 kernel, no BLAS threads
        ph = omega * np.arange(block, dtype=np.float64)
        c, sn = np.cos(ph).astype(np.float32), np.sin(ph).astype(np.float32)
        w_re = np.empty(2 * block, np.float32)
        w_im = np.empty(2 * block, np.float32)
        w_re[0::2], w_re[1::2] = c, sn
        w_im[0::2], w_im[1::2] = -sn, c
        bf = body.view(np.float32)
        sums = np.einsum("ij,j->i", bf, w_re).astype(np.float64) + 1j * np.einsum("ij,j->i", bf, w_im)
        sums = sums * np.exp(-1j * omega * block * np.arange(nb, dtype=np.float64))
    means = sums / block                                    # complex128 when shifted
    pc = float(np.mean(means.real ** 2 + means.imag ** 2))
    xf = x.view(np.float32)
    ptot = float(np.einsum("i,i->", xf, xf)) / n
    rest = max(ptot - pc, 1e-30) / block
    applied = pc >= rest * 10 ** (min_block_snr_db / 10)
    # fractional shift: constant over sub-blocks of `sub` samples (phase error <= |omega_r| sub / 2)
    sub = next(d for d in (16, 8, 4, 2, 1) if block % d == 0)
    per = block // sub
    # v[b, i]: phase of sub-block i of block b (centre b block + i sub + (sub - 1) / 2)
    vb = np.exp(-1j * omega_r * (block * np.arange(nb, dtype=np.float64) + (sub - 1) / 2.0))
    vi = np.exp(-1j * omega_r * sub * np.arange(per, dtype=np.float64))
    step = 0.0
    if applied:
        step = float(np.angle(np.sum(means[1:] * np.conj(means[:-1]))))
        mag = np.abs(means)
        mag[mag == 0] = 1.0
        vb = vb * np.conj(means / mag)
    v = (vb.astype(np.complex64)[:, None] * vi.astype(np.complex64)[None, :]).reshape(nb * per, 1)
    x[:nb * block].reshape(nb * per, sub)[...] *= v
    if nb * block < n:
        tail = np.arange(nb * block, n, dtype=np.float64)
        u_last = np.conj(means[-1] / abs(means[-1])) if applied and means[-1] != 0 else 1.0
        x[nb * block:] *= (np.exp(-1j * omega_r * tail) * u_last).astype(np.complex64)
    return Derotation(bool(applied), step, k_int)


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
                        harmonic_min_snr_db: float = 10.0, noise: Optional[float] = None,
                        ml: bool = False) -> SubcarrierEstimate:
    """Estimate F in [f_lo, f_hi] Hz from the spectrum ``X`` of a window with carrier at ``cfo_hz``.

    The coarse search sums the powers of every line ``cfo +- k F`` (``k`` in ``harmonics``,
    lines beyond Nyquist dropped) over candidate bins; each line is then refined (Candan) and
    the pairs combined (see the module docstring). ``noise``: noise power per bin (default: the
    robust floor over the fundamental search intervals). ``min_snr_db`` applies to the
    fundamental pair's mean line SNR; a harmonic pair enters only when both its lines pass
    ``harmonic_min_snr_db``. Only the bins in the search intervals are read (cost independent
    of N apart from the FFT the caller made). ``ml``: refine each line with
    :func:`refine_lines_ml` (ML on the 9 bins around it) instead of Candan's interpolation.
    ``X`` may be a :class:`PrunedSpectrum`: then only the bins read are computed.
    """
    def refine(spec, kk):
        return ml_lines[kk] if ml else refine_line(spec, kk)
    n = len(X)
    df = rate / n
    c_bin = cfo_hz / df
    m_lo, m_hi = int(np.floor(f_lo / df)), int(np.ceil(f_hi / df))
    half = n // 2 - 2
    usable = [k for k in harmonics if abs(c_bin) + k * m_hi < half]
    if 1 not in usable:
        usable = [1] + list(usable)
    c0 = int(round(c_bin))
    gap = max(64, (m_hi - m_lo) // 2)
    span = max(256, m_hi - m_lo)
    pruned = X if isinstance(X, PrunedSpectrum) else None
    if pruned is not None:
        # the bins the coarse search reads (every k-th bin of the k-th harmonic's interval)
        X = pruned.dense([r for k in usable for r in ((c0 + k * m_lo, c0 + k * m_hi, k),
                                                      (c0 - k * m_hi, c0 - k * m_lo, k))])
    m = _joint_coarse(X, c0, m_lo, m_hi, usable)
    if pruned is not None:
        # then the lines' neighbourhoods (refine_line reads +-3 at most, refine_line_ml +-5)
        # and the noise references
        w = 6 if ml else 3
        runs = [r for k in usable for r in ((c0 + k * m - w, c0 + k * m + w), (c0 - k * m - w, c0 - k * m + w))]
        if noise is None:
            a0, a1 = m + gap, m + gap + span - 1
            b0, b1 = max(m - gap - span, 1), max(m - gap, 2) - 1
            runs += [(c0 + a0, c0 + a1), (c0 + b0, c0 + b1), (c0 - a1, c0 - a0), (c0 - b1, c0 - b0)]
        X = pruned.dense(runs)
    if noise is None:
        # reference bins beside the fundamental lines, more than `gap` bins from them (the
        # rectangular window's sidelobes of a strong line would raise a median taken close by)
        ref = np.concatenate([np.arange(m + gap, m + gap + span), np.arange(max(m - gap - span, 1), max(m - gap, 2))])
        noise = float(np.median(np.concatenate([_pw(X, c0 + ref), _pw(X, c0 - ref)])) / np.log(2.0))
    noise = max(noise, 1e-30)
    if ml:   # every line of the tag in one vectorized fit
        kl = [c0 + s_ * k * m for k in usable for s_ in (1, -1)]
        pl_, wl_ = refine_lines_ml(X, kl)
        ml_lines = {kk: (float(a_), float(b_)) for kk, a_, b_ in zip(kl, pl_, wl_)}
    used, fks, wts = [], [], []
    fund = None
    for k in usable:
        up, pu = refine(X, c0 + k * m)
        lo, pl = refine(X, c0 - k * m)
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
