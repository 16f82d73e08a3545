"""Thin runtime blocks over the ``dsp`` streaming kernels.

Each block is a :class:`~sdr_reader.runtime.SyncBlock`: the framework assigns absolute
output indices and rescaled time anchors from ``ratio``; the block only runs its kernel.

Index and time conventions after a rate change by ``ratio = up/down``: output index ``k``
corresponds to input position ``k * down / up`` (for a decimator, input ``k*down``), and its
``time_s`` is that input position's time. The kernels are aligned to this grid: on the first
chunk and after every discontinuity (``lost_before > 0``, which resets the kernel) the kernel
phase is set from the chunk's absolute start index, so output ``k`` is the filter output
whose newest input is input ``k*down`` (FIR group delay ``(ntaps - 1) / 2`` input samples is
*not* removed: compensate in the consumer if it matters).

Blocks: :class:`FirFilter`, :class:`Decimator` (polyphase), :class:`Resampler` (rational),
:class:`BoxcarDecimator`, :class:`DCRemover`, :class:`FrequencyShift`, :class:`Magnitude`.
Stream dtypes: ``dtype`` (default complex64) in; out as documented per block.
"""

from fractions import Fraction
from typing import Dict, Optional

import numpy as np

from dsp import dc as _dc
from dsp import envelope as _env
from dsp import filters as _filt
from dsp import nco as _nco

from .runtime import Chunk, Stream, SyncBlock


def _out_dtype(in_dtype, complex_taps: bool = False) -> np.dtype:
    """Output dtype of a linear kernel on ``in_dtype`` (the kernels' promotion rule)."""
    d = np.dtype(in_dtype)
    if not np.issubdtype(d, np.inexact):
        d = np.dtype(np.float64)
    return np.result_type(d, np.complex64 if complex_taps else np.float32)


class _KernelBlock(SyncBlock):
    """SyncBlock whose ``work`` is ``kernel.process`` and ``reset_state`` ``kernel.reset``."""

    def __init__(self, kernel, in_dtype, out_dtype, ratio: Fraction = Fraction(1)):
        self.inputs = {"in": Stream(np.dtype(in_dtype))}
        self.outputs = {"out": Stream(np.dtype(out_dtype))}
        self.ratio = Fraction(ratio)
        super().__init__()
        self.kernel = kernel

    def work(self, x: np.ndarray) -> np.ndarray:
        return self.kernel.process(x)

    def reset_state(self) -> None:
        self.kernel.reset()


class _RateChangeBlock(_KernelBlock):
    """A rate-changing kernel with a ``phase``: aligned to absolute indices on (re)start."""

    def __init__(self, kernel, in_dtype, out_dtype, up: int, down: int):
        super().__init__(kernel, in_dtype, out_dtype, Fraction(up, down))
        self._up, self._down = int(up), int(down)
        self._phase = 0

    def _phase_for(self, start: int) -> int:
        """Upsampled offset of the first output ``ceil(start*up/down)`` from input ``start``."""
        first = -((-start * self._up) // self._down)
        return first * self._down - start * self._up

    def on_restart(self, chunk: Chunk) -> None:
        self._phase = self._phase_for(chunk.start)
        self.kernel.reset(self._phase)

    def reset_state(self) -> None:
        self.kernel.reset(self._phase)


class FirFilter(_KernelBlock):
    """Full-rate FIR (``lfilter(taps, 1, x)`` per contiguous run): ``dtype`` in, same out
    (complex out for complex taps). ``method``: see :class:`dsp.filters.FirFilter`."""

    def __init__(self, taps, dtype=np.complex64, method: str = "auto"):
        k = _filt.FirFilter(taps, method=method)
        super().__init__(k, dtype, _out_dtype(dtype, k._rs.taps_complex))


class Resampler(_RateChangeBlock):
    """Rational resampler by ``up/down`` with polyphase ``taps`` (default
    :func:`dsp.filters.lowpass_taps`, DC gain ``up``); ratio ``up/down``."""

    def __init__(self, up: int, down: int, taps=None, dtype=np.complex64):
        if taps is None:
            taps = _filt.lowpass_taps(down, up=up)
        k = _filt.Resampler(taps, up, down)
        super().__init__(k, dtype, _out_dtype(dtype, k.taps_complex), up, down)


class Decimator(_RateChangeBlock):
    """Polyphase FIR decimator by ``down`` (ratio ``1/down``). ``taps`` default
    :func:`dsp.filters.lowpass_taps` (``8*down`` taps, unity DC gain, passband 0.8 of the
    output Nyquist). Output ``k`` = sum_j taps[j] * x[k*down - j] (absolute indices)."""

    def __init__(self, down: int, taps=None, dtype=np.complex64):
        if taps is None:
            taps = _filt.lowpass_taps(down)
        k = _filt.Decimator(taps, down)
        super().__init__(k, dtype, _out_dtype(dtype, k.taps_complex), 1, down)


class BoxcarDecimator(_RateChangeBlock):
    """Integrate-and-dump by ``down`` (ratio ``1/down``): output ``k`` is the sum (``mean``:
    the mean) of inputs ``k*down - down + 1 .. k*down``. Float/complex keep their dtype;
    integer input gives int64 sums (float64 means)."""

    def __init__(self, down: int, mean: bool = False, dtype=np.complex64):
        d = np.dtype(dtype)
        if np.issubdtype(d, np.inexact):
            out = d
        else:
            out = np.dtype(np.float64 if mean else np.int64)
        super().__init__(_filt.BoxcarDecimator(down, mean=mean), d, out, 1, down)


class DCRemover(_KernelBlock):
    """Removes a slowly varying DC (carrier leakage): :class:`dsp.dc.DCTracker` with
    ``time_constant_s`` seconds (converted with the input rate when the graph starts) over
    blocks of ``block`` samples. Same dtype out. ``dc`` is the current estimate."""

    def __init__(self, time_constant_s: float = 1e-3, block: int = 1024, dtype=np.complex64):
        if not time_constant_s > 0:
            raise ValueError(f"DC time constant must be positive seconds (got {time_constant_s})")
        self.time_constant_s = float(time_constant_s)
        self.block_samples = int(block)
        d = np.dtype(dtype)
        super().__init__(None, d, d if np.issubdtype(d, np.inexact) else np.dtype(np.float64))

    def start(self, rates):
        out = super().start(rates)
        rate = rates.get("in")
        if rate is None:
            raise ValueError(f"{self.name}: input rate unknown")
        tau = _dc.time_constant_samples(self.time_constant_s, float(rate))
        self.kernel = _dc.DCTracker(tau, block=self.block_samples)
        return out

    @property
    def dc(self) -> Optional[complex]:
        return None if self.kernel is None else self.kernel.dc


class FrequencyShift(_KernelBlock):
    """Multiplies absolute input sample ``i`` by ``exp(+1j*(phase0 + 2*pi*shift_hz*i/rate))``
    (a positive shift moves the spectrum up). The phase is tied to the absolute index, so it
    stays coherent across lost samples; :meth:`set_frequency` retunes from the next sample
    on without a phase jump. complex64 out for single-precision input."""

    def __init__(self, shift_hz: float, phase0: float = 0.0, dtype=np.complex64):
        self.shift_hz = shift_hz
        self.phase0 = float(phase0)
        d = np.dtype(dtype)
        single = d in (np.dtype(np.complex64), np.dtype(np.float32))
        super().__init__(None, d, np.complex64 if single else np.complex128)

    def start(self, rates: Dict[str, Optional[Fraction]]):
        out = super().start(rates)
        rate = rates.get("in")
        if rate is None:
            raise ValueError(f"{self.name}: input rate unknown")
        self.kernel = _nco.FrequencyShift(self.shift_hz, rate, phase0=self.phase0)
        return out

    def set_frequency(self, shift_hz: float) -> None:
        """New shift (Hz) from the next input sample on, phase-continuous."""
        self.shift_hz = shift_hz
        if self.kernel is not None:
            self.kernel.set_frequency(shift_hz)

    def process(self, port: str, chunk: Chunk) -> None:
        if self.kernel.position != chunk.start:
            self.kernel.seek(chunk.start)  # first chunk, or after lost samples
        super().process(port, chunk)

    def reset_state(self) -> None:
        """Nothing to forget: the phase follows the absolute sample index."""


class Magnitude(_KernelBlock):
    """``|x|`` (complex64 -> float32), optionally smoothed by a trailing moving average of
    ``smooth`` samples (:class:`dsp.envelope.Envelope`)."""

    def __init__(self, smooth: int = 1, dtype=np.complex64):
        d = np.dtype(dtype)
        real = np.dtype(np.float32) if d in (np.dtype(np.complex64), np.dtype(np.float32)) else np.dtype(np.float64)
        super().__init__(_env.Envelope(smooth), d, real)
