"""Square-wave load switching: Fourier lines, band-limited synthesis, power bookkeeping.

A tag switching its load at 50 % duty between two reflection states produces, around the
carrier, the +-1 square wave ``s(x) = sign(sin x)`` of its subcarrier phase ``x(t)``:

    s(x) = sum over odd k of c_k exp(j k x),   c_k = 2 / (j pi k)   (k = +-1, +-3, ...)

so the line at ``+k F`` has coefficient ``-2j/(pi k)`` and the one at ``-k F`` ``+2j/(pi k)``.
Each fundamental line carries (2/pi)^2 = 40.5 % of the square wave's power, the two
together 81 %; all harmonics k >= 3 the remaining 19 %.

Phases are in radians, frequencies in Hz, ``k`` signed odd integers (the sign is the side
of the carrier). Nothing here knows about packets or protocols.
"""

from typing import Iterable, List, Sequence, Tuple

import numpy as np


def line_coefficient(k: int) -> complex:
    """Fourier coefficient of ``exp(j k x)`` in ``sign(sin x)`` (0 for even ``k``)."""
    k = int(k)
    if k % 2 == 0:
        return 0j
    return 2.0 / (1j * np.pi * k)


def line_power_fraction(k: int) -> float:
    """Fraction of the square wave's power in the single line ``k`` (both signs counted apart)."""
    return float(abs(line_coefficient(k)) ** 2)


def power_fraction(lines: Iterable[int]) -> float:
    """Fraction of the square wave's power carried by the signed lines ``lines``."""
    return float(sum(line_power_fraction(k) for k in set(int(k) for k in lines)))


def odd_lines(max_harmonic: int) -> List[int]:
    """Signed odd lines +-1, +-3, ..., +-max_harmonic."""
    out = []
    for k in range(1, int(max_harmonic) + 1, 2):
        out += [k, -k]
    return out


def lines_in_band(freqs_hz: Sequence[float], offset_hz: float, max_abs_hz: float,
                  max_harmonic: int = 15) -> List[int]:
    """Signed lines k whose frequencies ``offset_hz + k f`` stay within ``+-max_abs_hz`` for every
    subcarrier frequency ``f`` in ``freqs_hz`` (e.g. both tones of an FSK pair)."""
    out = []
    for k in odd_lines(max_harmonic):
        if all(abs(offset_hz + k * float(f)) <= max_abs_hz for f in freqs_hz):
            out.append(k)
    return out


def square_wave(phase: np.ndarray) -> np.ndarray:
    """The ideal (not band-limited) +-1 square wave ``sign(sin phase)`` (float32; 0 maps to +1)."""
    s = np.sin(np.asarray(phase, dtype=np.float64))
    return np.where(s >= 0, 1.0, -1.0).astype(np.float32)


def bandlimited_square(phase: np.ndarray, lines: Iterable[int]) -> np.ndarray:
    """Complex sum of the square wave's lines ``k`` in ``lines`` at subcarrier phase ``phase``.

    With all lines +-1..+-K this converges to ``sign(sin phase)``; a subset models what an
    SDR's anti-alias filter passes when the carrier is offset (lines on one side fall out).
    Returns complex64.
    """
    ph = np.asarray(phase, dtype=np.float64)
    out = np.zeros(ph.shape, dtype=np.complex128)
    for k in sorted(set(int(k) for k in lines)):
        c = line_coefficient(k)
        if c != 0:
            out += c * np.exp(1j * k * ph)
    return out.astype(np.complex64)


def line_frequencies(f_hz: float, lines: Iterable[int], offset_hz: float = 0.0) -> List[Tuple[int, float]]:
    """(k, offset_hz + k f_hz) for each signed line ``k``."""
    return [(int(k), offset_hz + int(k) * float(f_hz)) for k in lines]
