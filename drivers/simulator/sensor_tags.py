"""Square-wave load-switching tag models for the simulator (FSK and constant-frequency tags).

A backscatter sensor tag switches its antenna load at 50 % duty; seen around the carrier
(complex baseband, carrier at DC before any CFO is applied) that is ``h * s(x(t))`` with
``s`` the +-1 square wave of the subcarrier phase ``x(t)`` and ``h`` the complex channel
(its magnitude is the *modulation amplitude*; ``|h|^2`` is the tag's total modulation power,
what Eb is computed from). The SDR's anti-alias filter passes only the lines that land in
band, so the models synthesize the square wave as a sum of its Fourier lines
(:func:`dsp.squarewave.bandlimited_square`) chosen by :func:`band_lines`.

API (all phases in radians, frequencies in Hz, times in s, indices = sample numbers of the
capture, 0-based):

* :func:`fsk_phase` -- phase-continuous FSK phase track of one packet, exact per bit
  (F0 for bit 0, F1 for bit 1), tag clock error ``clock_error`` scaling subcarriers and bit
  rate together; returns ``(first_index, phase)``.
* :func:`tone_phase` -- constant-frequency square wave phase (analog/555 tags), with clock
  error; continuous when called for consecutive blocks with ``start_index``.
* :func:`band_lines` -- signed harmonic orders whose lines ``cfo + k f`` stay within
  ``band * rate / 2`` ... i.e. ``|cfo + k f| <= band_hz``.
* :func:`square_baseband` -- ``h * sum of lines`` for a phase track (complex64).
* :func:`add_fsk_packet` / :func:`add_square_tag` -- add a tag's contribution into a
  complex buffer in place, returning what was added (for truth/power bookkeeping).
"""

from typing import Iterable, List, Optional, Sequence, Tuple

import numpy as np

from dsp.squarewave import bandlimited_square, lines_in_band


def fsk_phase(bits: Sequence[int], rate: float, f0_hz: float, f1_hz: float, bit_rate: float,
              clock_error: float = 0.0, start_s: float = 0.0, phase0: float = 0.0) -> Tuple[int, np.ndarray]:
    """Phase track of a phase-continuous FSK packet starting at ``start_s``.

    Bit ``i`` lasts ``1 / (bit_rate (1 + clock_error))`` and runs at ``f_b (1 + clock_error)``.
    Returns ``(first_index, phase)`` for samples ``first_index = ceil(start_s rate)`` up to
    the last sample before the packet's end; the phase at the packet start is ``phase0``.
    """
    b = np.asarray(bits, dtype=np.int64)
    scale = 1.0 + clock_error
    T = 1.0 / (bit_rate * scale)
    f = np.where(b == 1, f1_hz, f0_hz) * scale
    cyc_start = np.concatenate([[0.0], np.cumsum(f * T)])       # cycles at each bit start
    first = int(np.ceil(start_s * rate - 1e-9))
    last = int(np.ceil((start_s + len(b) * T) * rate - 1e-9))    # exclusive
    t = np.arange(first, last, dtype=np.float64) / rate - start_s
    i = np.clip((t / T).astype(np.int64), 0, len(b) - 1)
    cycles = cyc_start[i] + f[i] * (t - i * T)
    return first, phase0 + 2 * np.pi * cycles


def tone_phase(n: int, rate: float, freq_hz: float, clock_error: float = 0.0, start_index: int = 0,
               phase0: float = 0.0) -> np.ndarray:
    """Phase of a constant square wave at ``freq_hz (1 + clock_error)`` for samples
    ``start_index .. start_index + n - 1`` (phase ``phase0`` at index 0)."""
    k = np.arange(start_index, start_index + n, dtype=np.float64)
    return phase0 + 2 * np.pi * freq_hz * (1 + clock_error) * k / rate


def band_lines(freqs_hz: Iterable[float], cfo_hz: float, band_hz: float, max_harmonic: int = 15) -> List[int]:
    """Signed odd harmonic orders k with ``|cfo_hz + k f| <= band_hz`` for every f in ``freqs_hz``."""
    return lines_in_band(list(freqs_hz), cfo_hz, band_hz, max_harmonic)


def square_baseband(phase: np.ndarray, h: complex, lines: Iterable[int]) -> np.ndarray:
    """``h * sum_k c_k exp(j k phase)`` over ``lines`` (complex64)."""
    return (np.complex64(h) * bandlimited_square(phase, lines)).astype(np.complex64)


def add_fsk_packet(buf: np.ndarray, rate: float, bits: Sequence[int], f0_hz: float, f1_hz: float,
                   bit_rate: float, start_s: float, h: complex, clock_error: float = 0.0,
                   lines: Optional[Iterable[int]] = None, phase0: float = 0.0) -> Tuple[int, int]:
    """Add one FSK packet into ``buf`` (complex, carrier at DC) in place.

    ``lines``: signed harmonic orders to synthesize (default +-1, +-3). Returns
    ``(first_index, n)`` of the samples written (clipped to the buffer).
    """
    lines = list(lines) if lines is not None else [1, -1, 3, -3]
    first, ph = fsk_phase(bits, rate, f0_hz, f1_hz, bit_rate, clock_error, start_s, phase0)
    a, b = max(first, 0), min(first + len(ph), len(buf))
    if b <= a:
        return a, 0
    buf[a:b] += square_baseband(ph[a - first:b - first], h, lines)
    return a, b - a


def add_square_tag(buf: np.ndarray, rate: float, freq_hz: float, h: complex, clock_error: float = 0.0,
                   lines: Optional[Iterable[int]] = None, start_index: int = 0, phase0: float = 0.0) -> None:
    """Add a constant-frequency square-wave tag (e.g. a 555 analog tag) into ``buf`` in place;
    ``start_index`` is the capture index of ``buf[0]`` (phase-continuous across blocks)."""
    lines = list(lines) if lines is not None else [1, -1, 3, -3]
    ph = tone_phase(len(buf), rate, freq_hz, clock_error, start_index, phase0)
    buf += square_baseband(ph, h, lines)
