"""Channel, leakage and noise estimates for a backscatter reply; phase/RSSI/SNR conventions.

Signal model over one reply, after the carrier leakage measured before the reply has been
subtracted (x in full-scale units, ``|x| = 1`` is a full-scale complex sinusoid)::

    x(t) = d + h * b(t) + n(t)

``b`` is the tag's +-1 waveform (``dsp.gen2.tag_encoding``), ``h`` the complex backscatter
channel ("+1" state minus the mean of the two states), ``d`` the residual DC during the reply
(the difference between the tag's idle state and the mean of its two modulated states, plus
any leakage drift) and ``n`` white complex noise of variance ``sigma^2`` per sample.

Chip-level form used here: ``z_k`` = integral (sum of samples) of ``x`` over chip ``k`` of
length ``ell`` samples, so ``z_k = ell * (d + h c_k) + noise``. The least-squares fit of
``(d, h)`` over all chips of a frame is unbiased with ``var(h) = sigma^2 / sum_k ell (c_k - mean c)^2``,
i.e. the phase error variance reaches the Cramer-Rao bound ``1 / (2 N SNR)`` for N samples.

Phase convention: ``phase = arg(h)`` wrapped to [0, 2 pi) (records.py "-" convention).
RSSI: ``10 log10 |h|^2`` dBFS. SNR: ``|h|^2 / sigma^2`` per input sample.
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np

LN2 = float(np.log(2.0))


@dataclass(frozen=True)
class ChannelFit:
    """Least-squares channel fit over a frame.

    ``h``: complex channel per input sample; ``d``: residual DC per sample;
    ``residual_var``: mean |z_k - ell (d + h c_k)|^2 per chip integral (same units as chip
    integrals); ``n_chips``: chips used; ``ell``: samples per chip.
    """

    h: complex
    d: complex
    residual_var: float
    n_chips: int
    ell: float


def fit_channel(z: np.ndarray, chips: np.ndarray, ell) -> ChannelFit:
    """LS fit of ``z_k = ell_k (d + h c_k)`` over chips ``c`` (+-1); see module docstring.

    ``ell``: samples per chip, a scalar or one usable length per chip (masked samples left
    out); chips with no usable samples carry no weight.
    """
    z = np.asarray(z, dtype=np.complex128)
    c = np.asarray(chips, dtype=np.float64)
    n = z.size
    if n < 2 or c.size != n:
        raise ValueError("fit_channel needs >= 2 chips and one statistic per chip")
    if np.ndim(ell) == 0:
        el = float(ell)
        cm = c.mean()
        cc = c - cm
        den = float((cc * cc).sum())
        if den <= 0:
            h = 0j
            d = complex(z.mean() / el)
        else:
            h = complex((cc * z).sum() / (el * den))
            d = complex(z.mean() / el - h * cm)
        r = z - el * (d + h * c)
        mean_ell = el
    else:
        lk = np.asarray(ell, dtype=np.float64)
        # normal equations of min sum |z - l d - l c h|^2 in (d, h)
        s11 = float((lk * lk).sum())
        s12 = float((lk * lk * c).sum())
        s22 = float((lk * lk * c * c).sum())
        b1 = complex((lk * z).sum())
        b2 = complex((lk * c * z).sum())
        det = s11 * s22 - s12 * s12
        if det <= 1e-12 * max(s11 * s22, 1e-300):
            h = 0j
            d = b1 / s11 if s11 > 0 else 0j
        else:
            d = (s22 * b1 - s12 * b2) / det
            h = (s11 * b2 - s12 * b1) / det
        r = z - lk * (d + h * c)
        mean_ell = float(lk.mean()) if lk.size else 0.0
    rv = float((r.real ** 2 + r.imag ** 2).sum() / max(n - 2, 1))
    return ChannelFit(h=complex(h), d=complex(d), residual_var=rv, n_chips=n, ell=mean_ell)


def robust_noise_var(x: np.ndarray) -> float:
    """Complex noise variance of ``x`` around its median (median |x - med|^2 / ln 2).

    For circular Gaussian noise |n|^2 is exponential, whose median is ln2 times its mean; the
    median ignores a few outliers (a command tail, a spike). Returns NaN for fewer than 8 samples.
    """
    x = np.asarray(x)
    if x.size < 8:
        return float("nan")
    med = _median(x.real) + 1j * _median(x.imag)
    d = x - med
    return float(_median(d.real * d.real + d.imag * d.imag) / LN2)


def _median(a: np.ndarray) -> float:
    """``np.median`` of a 1-D real array through one ``np.partition`` (same value, less overhead)."""
    n = a.size
    k = n // 2
    if n % 2:
        return float(np.partition(a, k)[k])
    p = np.partition(a, (k - 1, k))
    return 0.5 * (float(p[k - 1]) + float(p[k]))


def block_sum_noise_var(x: np.ndarray, length: float) -> float:
    """Robust variance of sums of ``length`` consecutive samples of the noise record ``x``.

    This is the noise variance of one chip integral of that length, and stays right for
    coloured noise (e.g. a capture already boxcar-filtered before decimation). Non-integer
    lengths are interpolated between floor and ceil. NaN when ``x`` is shorter than 4 lengths.
    """
    x = np.asarray(x, dtype=np.complex128)
    L0 = int(np.floor(length))
    if L0 < 1 or x.size < 4 * (L0 + 1):
        return float("nan")
    cs = np.concatenate(([0j], np.cumsum(x - x.mean())))
    out = []
    for L in (L0, L0 + 1):
        s = cs[L:] - cs[:-L]
        out.append(robust_noise_var(s))
    w = length - L0
    return float((1 - w) * out[0] + w * out[1])


def phase_rad(h: complex) -> float:
    """arg(h) wrapped to [0, 2 pi)."""
    p = float(np.angle(h)) % (2 * np.pi)
    return 0.0 if p >= 2 * np.pi else p


def rssi_dbfs(h: complex) -> float:
    """10 log10 |h|^2 relative to a full-scale complex sinusoid (-inf dB for h = 0 -> NaN)."""
    p = abs(h) ** 2
    return float(10 * np.log10(p)) if p > 0 else float("nan")


def snr_db(h: complex, noise_var: Optional[float]) -> float:
    """Per-sample SNR |h|^2 / sigma^2 in dB (NaN when the noise variance is unknown)."""
    if noise_var is None or not np.isfinite(noise_var) or noise_var <= 0:
        return float("nan")
    return float(10 * np.log10(abs(h) ** 2 / noise_var)) if abs(h) > 0 else float("nan")


def phase_crb(n_samples: float, snr_linear: float) -> float:
    """Cramer-Rao bound on the phase-error variance (rad^2): 1 / (2 N SNR)."""
    return 1.0 / (2.0 * n_samples * snr_linear)


def circular_mean(phases) -> float:
    """Circular mean of angles in radians, wrapped to [0, 2 pi) (NaN for an empty input)."""
    p = np.asarray(list(phases), dtype=np.float64)
    if p.size == 0:
        return float("nan")
    return phase_rad(complex(np.exp(1j * p).sum()))


def fir_fit_residual_var(x: np.ndarray, w: np.ndarray, half_taps: int) -> float:
    """Residual variance per sample of ``x ~ d + sum_k g_k w[n - k]``, k = -half_taps..half_taps.

    A short FIR channel absorbs the receiver's own band-limiting (e.g. a capture that was
    boxcar-filtered before decimation) and residual timing error, so what is left is noise
    plus anything the tag's waveform cannot explain (a second tag: the collision test).
    Means are removed first (the constant term); the Gram matrix of the shifted waveforms is
    taken as Toeplitz from the waveform's autocorrelation (edge terms of ``half_taps``
    samples out of N are ignored), so the cost is O(N half_taps). Degrees of freedom are
    accounted for (divides by N - 2 half_taps - 2).
    """
    x = np.asarray(x, dtype=np.complex128)
    w = np.asarray(w, dtype=np.float64)
    L = max(int(half_taps), 0)
    n = x.size
    p = 2 * L + 2
    if n <= p + 4:
        return float("nan")
    xc = x - x.mean()
    wc = w - w.mean()
    r = np.array([(wc[k:] * wc[:n - k]).sum() for k in range(2 * L + 1)])
    g = r[np.abs(np.arange(2 * L + 1)[:, None] - np.arange(2 * L + 1)[None, :])]
    # b_k = sum_n x[n] w[n - k] for k = -L..L
    b = np.array([(xc[k:] * wc[:n - k]).sum() if k >= 0 else (xc[:n + k] * wc[-k:]).sum()
                  for k in range(-L, L + 1)])
    try:
        coef = np.linalg.solve(g + 1e-12 * max(g[0, 0], 1e-300) * np.eye(2 * L + 1), b)
    except np.linalg.LinAlgError:
        return float("nan")
    rss = float((xc.real ** 2 + xc.imag ** 2).sum() - np.real(np.vdot(b, coef)))
    return max(rss, 0.0) / (n - p)
