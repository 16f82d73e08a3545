"""Frequency shift (NCO mixer) with exact phase continuity across chunks.

Convention: :class:`FrequencyShift` multiplies sample ``n`` (local index, counted from the
last reset) by ``exp(+1j * phi(n))`` with::

    phi(n) = phase0 + 2*pi * f * n / rate          (f in Hz, rate in samples/s)

so a positive ``f`` moves the spectrum *up* by ``f`` Hz; to bring a component at ``+f0``
down to DC use ``f = -f0``. :meth:`FrequencyShift.set_frequency` changes ``f`` between
chunks without a phase jump: the phase keeps accumulating from the sample where the change
takes effect (the next input sample).

Phase is kept *exactly*: ``f / rate`` is held as a Fraction (floats are converted through
their shortest repr, so 250e3 / 2e6 is exactly 1/8), and the phase, in cycles, of every
1024-sample block (aligned to the last reset or frequency change) is computed with exact
rational arithmetic reduced modulo one cycle. So there is no drift over arbitrarily long
streams, and any chunking applies the same rotation to every sample (outputs agree to the
last bit or two: numpy's complex multiply uses fused multiply-adds in its SIMD body and not
in its scalar edges, so a sample's rounding can depend on where a chunk starts). Within a block the rotation comes
from a table ``exp(2j*pi*f/rate*i)``, ``i < 1024``, computed once per frequency in float64.
Cost: two complex multiplies per sample, no per-sample transcendental functions.

complex64 in -> complex64 out (complex128 keeps double); real input is promoted to complex.
"""

import math
from fractions import Fraction
from typing import Optional, Union

import numpy as np

Number = Union[int, float, Fraction]

#: Samples per rotation-table block.
NCO_BLOCK = 1024


def _fraction(v: Number, what: str) -> Fraction:
    if isinstance(v, Fraction):
        return v
    if isinstance(v, (int, np.integer)):
        return Fraction(int(v))
    f = float(v)
    if not math.isfinite(f):
        raise ValueError(f"{what} must be finite (got {v!r})")
    return Fraction(repr(f))


class FrequencyShift:
    """Streaming mixer by ``exp(+1j*(phase0 + 2*pi*shift_hz*n/rate))`` (see module docstring).

    ``shift_hz``: frequency shift in Hz (any sign, |f| may exceed rate/2: it aliases).
    ``rate``: sample rate in samples/s (> 0). ``phase0``: phase in radians at local sample 0.
    """

    def __init__(self, shift_hz: Number, rate: Number, phase0: float = 0.0):
        r = _fraction(rate, "sample rate")
        if r <= 0:
            raise ValueError(f"sample rate must be positive (got {rate!r})")
        self.rate = r
        self._phase0 = float(phase0)
        if not math.isfinite(self._phase0):
            raise ValueError("phase0 must be finite")
        self._init_shift = shift_hz
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to local sample 0 with ``phase0`` and the constructor's frequency."""
        self._n = 0  # local index of the next sample
        self._anchor_n = 0  # sample where the current frequency took effect
        self._anchor_cyc = Fraction(repr(self._phase0 / (2 * math.pi))) % 1  # phase there, cycles
        self._set(self._init_shift)

    def _set(self, shift_hz: Number) -> None:
        self.shift_hz = _fraction(shift_hz, "frequency shift")
        self._fr = self.shift_hz / self.rate  # cycles per sample, exact
        i = np.arange(NCO_BLOCK, dtype=np.float64)
        cyc = (float(self._fr % 1) * i) % 1.0
        self._table = np.exp(2j * np.pi * cyc)

    def set_frequency(self, shift_hz: Number) -> None:
        """Change the shift from the next input sample on, keeping the phase continuous."""
        self._anchor_cyc = self.phase_cycles(self._n)
        self._anchor_n = self._n
        self._set(shift_hz)

    @property
    def position(self) -> int:
        """Local index of the next input sample."""
        return self._n

    def seek(self, n: int) -> None:
        """Make the next input sample local index ``n`` (skipping or repeating samples):
        its phase is the one the current frequency gives at ``n``, so a mixer tied to
        absolute indices stays coherent across lost samples."""
        self._n = int(n)

    def phase_cycles(self, n: Optional[int] = None) -> Fraction:
        """Exact phase (cycles, in [0, 1)) applied at local sample ``n`` (default: next)."""
        n = self._n if n is None else int(n)
        return (self._anchor_cyc + self._fr * (n - self._anchor_n)) % 1

    @property
    def phase(self) -> float:
        """Phase in radians, in [0, 2*pi), that the next input sample will be rotated by."""
        return 2 * math.pi * float(self.phase_cycles())

    # ------------------------------------------------------------------ work
    def process(self, x) -> np.ndarray:
        """Rotate the next samples; same length as ``x``."""
        x = np.asarray(x)
        if x.ndim != 1:
            raise ValueError(f"expected a 1-D sample array, got shape {x.shape}")
        single = x.dtype in (np.dtype(np.complex64), np.dtype(np.float32), np.dtype(np.float16))
        out_dt = np.dtype(np.complex64 if single else np.complex128)
        n = len(x)
        y = np.empty(n, dtype=out_dt)
        if n == 0:
            return y
        Bk = NCO_BLOCK
        n0 = self._n - self._anchor_n  # offset from the anchor
        k0, k1 = n0 // Bk, (n0 + n - 1) // Bk  # table blocks touched
        # exact block phases in integer arithmetic (loop over blocks: one per 1024 samples)
        a = (self._anchor_cyc + self._fr * (k0 * Bk)) % 1
        st = (self._fr * Bk) % 1
        q = a.denominator * st.denominator // math.gcd(a.denominator, st.denominator)
        ai, si = a.numerator * (q // a.denominator), st.numerator * (q // st.denominator)
        starts = np.array([((ai + b * si) % q) / q for b in range(k1 - k0 + 1)], dtype=np.float64)
        rot = np.exp(2j * np.pi * starts).astype(out_dt)
        table = self._table.astype(out_dt)
        # pad to whole blocks in a view-friendly way: process head, middle, tail
        pos = 0  # position in x
        off = n0 - k0 * Bk  # offset inside the first block
        b = 0
        while pos < n:
            if off == 0 and n - pos >= Bk:
                nb = (n - pos) // Bk
                Y = y[pos : pos + nb * Bk].reshape(nb, Bk)
                np.multiply(x[pos : pos + nb * Bk].reshape(nb, Bk), table[None, :], out=Y)
                Y *= rot[b : b + nb, None]
                pos += nb * Bk
                b += nb
                continue
            h = min(Bk - off, n - pos)
            seg = y[pos : pos + h]
            np.multiply(x[pos : pos + h], table[off : off + h], out=seg)
            seg *= rot[b]
            pos += h
            off = 0
            b += 1
        self._n += n
        return y
