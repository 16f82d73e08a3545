"""Channel simulator primitives for tests, demos and benchmarks (complex baseband, numpy).

Composition of a monostatic capture (each step is one function below)::

    tx   = carrier_amplitude * envelope            # reader ASK envelope (real, 0..1)
    rx   = leakage * tx                            # carrier leakage: a large complex DC
    rx  += h * tag_wave * tx                       # backscatter: tag waveform through channel h
    rx   = apply_cfo(rx, rate, cfo, drift)         # bistatic emitter offset / LO error
    rx  *= exp(1j * wiener_phase_noise(...))       # oscillator phase noise
    rx  += awgn(n, noise_sigma(P_mod, samples_per_bit, ebn0_db), rng) + dc_offset
    raw  = quantize_ci16(rx, full_scale)

Conventions: ``rate`` in samples/s, frequencies in Hz, time 0 at sample 0. Eb/N0 is defined on
the *modulated* component: with per-sample power ``P`` of ``h * tag_wave`` (its mean removed)
and ``samples_per_bit`` samples per bit, Eb = P * samples_per_bit and the complex noise
variance per sample is N0 (unit bandwidth = sample rate): sigma^2 = P * spb / 10^(EbN0/10).
"""

import json
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np


def noise_sigma(signal_power: float, samples_per_bit: float, ebn0_db: float) -> float:
    """Per-sample complex-noise standard deviation that gives ``ebn0_db``.

    ``signal_power``: mean |s|^2 per sample of the modulated component (DC removed).
    Returns sigma with E|n|^2 = sigma^2 (real and imaginary parts each sigma^2 / 2).
    """
    if signal_power < 0 or samples_per_bit <= 0:
        raise ValueError("signal_power must be >= 0 and samples_per_bit > 0")
    return float(np.sqrt(signal_power * samples_per_bit / 10.0 ** (ebn0_db / 10.0)))


def modulated_power(s: np.ndarray) -> float:
    """Mean power of ``s`` after removing its mean (the part that carries information)."""
    s = np.asarray(s)
    return float(np.mean(np.abs(s - s.mean()) ** 2)) if s.size else 0.0


def awgn(n: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """``n`` samples of circular complex Gaussian noise with E|n|^2 = sigma^2 (complex64)."""
    out = rng.standard_normal(2 * n, dtype=np.float32).view(np.complex64)
    out *= np.float32(sigma / np.sqrt(2.0))
    return out


def apply_cfo(x: np.ndarray, rate: float, cfo_hz: float, drift_hz_per_s: float = 0.0,
              phase0: float = 0.0, t0_s: float = 0.0) -> np.ndarray:
    """Multiply ``x`` by exp(j(phase0 + 2 pi (cfo t + drift t^2 / 2))), t = t0_s + k / rate.

    The instantaneous offset is ``cfo_hz + drift_hz_per_s * t``. Phase is computed in float64
    from the absolute time, so consecutive blocks (with matching ``t0_s``) are continuous.
    """
    t = t0_s + np.arange(len(x), dtype=np.float64) / rate
    ph = phase0 + 2 * np.pi * (cfo_hz * t + 0.5 * drift_hz_per_s * t * t)
    return (np.asarray(x) * np.exp(1j * ph)).astype(np.complex64)


def wiener_phase_noise(n: int, rate: float, linewidth_hz: float, rng: np.random.Generator,
                       phase0: float = 0.0) -> np.ndarray:
    """Wiener (random-walk) phase in radians for an oscillator of 3-dB ``linewidth_hz``.

    Increments are N(0, 2 pi linewidth / rate) per sample (Lorentzian spectrum of that width).
    """
    if linewidth_hz <= 0:
        return np.full(n, phase0, dtype=np.float64)
    steps = rng.standard_normal(n) * np.sqrt(2 * np.pi * linewidth_hz / rate)
    return phase0 + np.cumsum(steps)


def quantize_ci16(x: np.ndarray, full_scale: float = 1.0) -> np.ndarray:
    """Quantize to interleaved int16 I/Q (shape (n, 2)), +-full_scale -> +-32768 (clipped to int16), the inverse of the usual / 32768.

    Returns the int16 pairs; ``drivers.datatypes`` converts back to complex64 (/ 32768).
    """
    x = np.asarray(x) / full_scale * 32768.0
    iq = np.empty((len(x), 2), dtype=np.float64)
    iq[:, 0] = x.real
    iq[:, 1] = x.imag
    np.clip(np.rint(iq, out=iq), -32768, 32767, out=iq)
    return iq.astype(np.int16)


def dequantize_ci16(iq: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quantize_ci16` with full_scale 1: int16 pairs -> complex64 (/ 32768)."""
    iq = np.asarray(iq, dtype=np.float32).reshape(-1, 2) / np.float32(32768.0)
    return iq.view(np.complex64).ravel() if iq.flags.c_contiguous else (iq[:, 0] + 1j * iq[:, 1]).astype(np.complex64)


def tag_channel(distance_m: float, freq_hz: float, amplitude: float, theta: float = 0.0) -> complex:
    """Monostatic backscatter channel h = amplitude * exp(j (theta - 4 pi d / lambda)).

    This is the receiver-phase convention of the Gen2 records ("-": phase falls with range).
    """
    lam = 299792458.0 / freq_hz
    return complex(amplitude * np.exp(1j * (theta - 4 * np.pi * distance_m / lam)))


def write_truth(base_path, truth: Dict[str, Any]) -> Path:
    """Write ``BASE.truth.json`` (numpy values converted) and return its path."""
    from sdr_reader.records import _plain  # plain-JSON conversion shared with the sinks

    p = Path(str(base_path) + ".truth.json")
    p.write_text(json.dumps(_plain(truth), indent=1, sort_keys=True))
    return p


def read_truth(base_path) -> Optional[Dict[str, Any]]:
    """Read ``BASE.truth.json`` if it exists (accepts the .sigmf-meta/.sigmf-data path too)."""
    s = str(base_path)
    for suffix in (".sigmf-meta", ".sigmf-data", ".truth.json"):
        if s.endswith(suffix):
            s = s[: -len(suffix)]
    p = Path(s + ".truth.json")
    return json.loads(p.read_text()) if p.exists() else None
