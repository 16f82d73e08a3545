"""Magnitude, power, moving average and envelope with carried state.

Conventions
-----------
* :class:`MovingAverage` is the *trailing* mean over ``length`` samples with zero history:
  ``y[n] = (1/length) * sum_{j=0}^{length-1} x[n - j]`` (``x[k] = 0`` for ``k < 0`` after
  a reset), i.e. ``scipy.signal.lfilter(ones(length) / length, 1, x)``; group delay
  ``(length - 1) / 2`` samples. ``normalize=False`` gives the moving sum.
* Dtypes: float32/complex64 keep single precision (computed in double, rounded once),
  float64/complex128 keep double; integer input gives an exact int64 moving sum, or a
  float64 mean.
* :class:`Envelope` is ``|x|`` (complex64 -> float32) followed by an optional moving average.

Each chunk's running sum is computed with one ``cumsum`` over (history + chunk) in double
precision, restarted every chunk, so rounding does not accumulate over a long stream.
"""

from typing import Optional

import numpy as np

from .filters import FirFilter


def magnitude(x) -> np.ndarray:
    """``|x|``; complex64 -> float32, complex128 -> float64, real -> absolute value."""
    return np.abs(np.asarray(x))


def power(x) -> np.ndarray:
    """``|x|**2`` (instantaneous power, same real precision as ``x``)."""
    x = np.asarray(x)
    if np.iscomplexobj(x):
        return x.real * x.real + x.imag * x.imag
    return x * x


def _single(dtype: np.dtype) -> bool:
    return np.dtype(dtype) in (np.dtype(np.float32), np.dtype(np.complex64), np.dtype(np.float16))


#: Moving averages up to this length use the FIR engine under ``method="auto"``.
FIR_MAX_LENGTH = 32


class MovingAverage:
    """Streaming trailing moving average (or sum) over ``length`` samples.

    ``method``: ``"cumsum"`` (double-precision running sum per chunk; exact for integers;
    cost independent of ``length``), ``"fir"`` (``dsp.filters.FirFilter`` with equal taps:
    faster for short lengths, single-precision accumulation) or ``"auto"``: ``"fir"`` for
    float input and ``length <= FIR_MAX_LENGTH``, else ``"cumsum"`` (decided on the first
    chunk after a reset).
    """

    def __init__(self, length: int, normalize: bool = True, method: str = "auto"):
        self.length = int(length)
        if self.length < 1:
            raise ValueError(f"moving-average length must be >= 1 (got {length})")
        if method not in ("auto", "cumsum", "fir"):
            raise ValueError(f"unknown moving-average method {method!r}")
        self.normalize = bool(normalize)
        self._method = method
        self.reset()

    def reset(self) -> None:
        """Forget the last ``length - 1`` inputs (zeros again)."""
        self._hist: Optional[np.ndarray] = None
        self._fir = None
        self.method = None if self._method == "auto" else self._method

    def process(self, x) -> np.ndarray:
        """Average the next samples; returns one output per input."""
        x = np.asarray(x)
        if x.ndim != 1:
            raise ValueError(f"expected a 1-D sample array, got shape {x.shape}")
        if self.method is None:
            short = self.length <= FIR_MAX_LENGTH and np.issubdtype(x.dtype, np.inexact)
            self.method = "fir" if short else "cumsum"
        if self.method == "fir":
            if self._fir is None:
                g = 1.0 / self.length if self.normalize else 1.0
                self._fir = FirFilter(np.full(self.length, g), method="gemm")
            return self._fir.process(x)
        integer = np.issubdtype(x.dtype, np.integer) or x.dtype == np.bool_
        if integer:
            acc = np.dtype(np.int64)
        else:
            acc = np.dtype(np.complex128 if np.iscomplexobj(x) else np.float64)
        W = self.length
        if self._hist is None:
            self._hist = np.zeros(W - 1, dtype=acc)
        acc = np.result_type(acc, self._hist.dtype)  # mixed dtypes across chunks: widen
        integer = acc == np.dtype(np.int64)
        if integer:
            out = np.dtype(np.float64) if self.normalize else acc
        elif _single(x.dtype):
            out = np.dtype(np.complex64 if acc.kind == "c" else np.float32)
        else:
            out = acc
        hist = self._hist.astype(acc, copy=False)
        buf = np.concatenate([hist, x.astype(acc, copy=False)])
        c = np.empty(len(buf) + 1, dtype=acc)
        c[0] = 0
        np.cumsum(buf, out=c[1:])
        s = c[W:] - c[: len(x)]
        self._hist = buf[len(buf) - (W - 1) :].copy() if W > 1 else buf[:0].copy()
        if self.normalize:
            s = s / W
        return s.astype(out, copy=False)


class Envelope:
    """``|x|`` smoothed by a trailing moving average of ``smooth`` samples (1 = no smoothing).

    Output sample ``n`` is the mean of ``|x|`` over inputs ``n - smooth + 1 .. n`` (group
    delay ``(smooth - 1) / 2``); complex64 in -> float32 out.
    """

    def __init__(self, smooth: int = 1):
        self.smooth = int(smooth)
        if self.smooth < 1:
            raise ValueError(f"envelope smoothing must be >= 1 sample (got {smooth})")
        self._ma = MovingAverage(self.smooth) if self.smooth > 1 else None

    def reset(self) -> None:
        if self._ma is not None:
            self._ma.reset()

    def process(self, x) -> np.ndarray:
        m = magnitude(x)
        if np.issubdtype(m.dtype, np.integer):
            m = m.astype(np.float64)
        return m if self._ma is None else self._ma.process(m)
