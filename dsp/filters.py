"""Streaming FIR filters, polyphase decimators/resamplers and boxcar decimators.

All kernels are small state objects: ``process(x) -> y`` consumes the next samples of a
stream and returns every output sample whose newest input has arrived; ``reset()`` forgets
the carried history (as after a discontinuity). Feeding a stream in any chunking gives the
same concatenated output as feeding it whole (see ``tests/chunking.py``).

Conventions
-----------
* Causal, zero history: before the first input (after a reset) the input is taken as 0.
* :class:`Resampler` (and its special cases :class:`FirFilter`, ``up = down = 1``, and
  :class:`Decimator`, ``up = 1``) computes, for local output ``n = 0, 1, ...`` (counted
  from the reset) at *upsampled position* ``t = n*down + phase``::

      y[n] = sum_k h[t - k*up] * x[k]           (x[k] = 0 for k < 0)

  exactly ``scipy.signal.upfirdn(h, x, up, down)`` for ``phase = 0``, truncated to its
  causal part: output ``n`` is produced once input ``floor(t / up)`` has arrived, so after
  ``N`` inputs there are ``ceil((N*up - phase) / down)`` outputs. With ``up = down = 1``
  this is ``scipy.signal.lfilter(h, 1, x)``. Taps are applied as given (no gain of ``up``
  is added; :func:`lowpass_taps` designs taps with the right gain).
* ``phase`` (``0 <= phase < down``, in upsampled samples) aligns output 0 with input
  ``phase / up``: a stream whose first sample has absolute index ``i0`` and whose outputs
  should sit on absolute output indices ``n`` with ``n*down/up`` an input index uses
  ``phase = ceil(i0*up/down)*down - i0*up`` (what ``sdr_reader.blocks`` does).
* Dtypes: complex64 in -> complex64 out, float32 -> float32, float64/complex128 keep double
  precision; integer input is filtered in float64. Complex taps make the output complex.
  Single-precision inputs are accumulated in single precision (relative error ~1e-6 of the
  output's scale).

Implementation: outputs are computed in blocks of ``block`` output groups by one matrix
product per overlapping input block (a block-Toeplitz form of the polyphase filter, run by
BLAS), so a 25-tap decimate-by-5 runs at several hundred MS/s on one core, against ~70 MS/s
for ``upfirdn`` and ~30 MS/s for ``lfilter``. Complex data are viewed as interleaved
(re, im) reals so one real GEMM does a complex x real (or complex x complex) product with
no copies. Outputs at chunk edges that do not fill a block are computed by a direct
vectorised dot product. Long full-rate FIRs (``method="fft"``, chosen automatically for
more than :data:`FFT_MIN_TAPS` taps) use overlap-add convolution with carried history.

No per-sample Python loops: Python loops run over tap blocks (a handful per chunk) only.
"""

from fractions import Fraction
from typing import Dict, Optional, Tuple

import numpy as np
from scipy import signal

#: Full-rate FIRs with more taps than this use FFT convolution under ``method="auto"``.
FFT_MIN_TAPS = 128

#: Multiply-adds per BLAS call in the GEMM engine: OpenBLAS runs a GEMM of at most 2**18
#: multiply-adds on one thread; a multi-threaded small GEMM on a busy 2-core machine ran
#: 10-30x slower (measured), so larger products are split into row batches.
GEMM_MAX_MACS = 1 << 18


def _work_dtypes(x_dtype: np.dtype, taps_complex: bool) -> Tuple[np.dtype, np.dtype]:
    """(dtype the input is converted to, output dtype) for an input dtype."""
    x_dtype = np.dtype(x_dtype)
    single = x_dtype in (np.dtype(np.float32), np.dtype(np.complex64), np.dtype(np.float16))
    cplx = np.issubdtype(x_dtype, np.complexfloating) or taps_complex
    if cplx:
        out = np.dtype(np.complex64 if single else np.complex128)
    else:
        out = np.dtype(np.float32 if single else np.float64)
    return out, out


def _real_of(dtype: np.dtype) -> np.dtype:
    return np.dtype(np.float32) if dtype in (np.dtype(np.float32), np.dtype(np.complex64)) else np.dtype(np.float64)


def _as_1d(x) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 1:
        raise ValueError(f"expected a 1-D sample array, got shape {x.shape}")
    return x


class Resampler:
    """Streaming rational resampler ``y = upfirdn(taps, x, up, down)`` (causal part).

    ``taps``: 1-D real or complex FIR taps (applied as given, see module docstring).
    ``up``, ``down``: positive integers (not required to be coprime).
    ``phase``: upsampled-sample offset of output 0, ``0 <= phase < down``.
    ``block``: output groups (of ``up`` outputs) per GEMM block; default ``round(40 / down)``
    capped at 24 (~40 input samples per block), which measured fastest.
    """

    def __init__(self, taps, up: int = 1, down: int = 1, phase: int = 0, block: Optional[int] = None):
        h = np.asarray(taps)
        if h.ndim != 1 or h.size == 0:
            raise ValueError("taps must be a non-empty 1-D array")
        if not np.all(np.isfinite(h)):
            raise ValueError("taps must be finite")
        up, down = int(up), int(down)
        if up < 1 or down < 1:
            raise ValueError(f"up and down must be >= 1 (got {up}, {down})")
        self.up, self.down = up, down
        self.taps_complex = bool(np.iscomplexobj(h))
        self.taps = h.astype(np.complex128 if self.taps_complex else np.float64)
        self.n_taps = h.size
        self._lk = -(-h.size // up)  # inputs touching one output
        self._hpad = np.zeros(self._lk * up, dtype=self.taps.dtype)
        self._hpad[: h.size] = self.taps
        if block is None:
            block = max(1, min(24, int(round(40 / down))))
        self.block = int(block)
        self._cache: Dict[Tuple[np.dtype, int], tuple] = {}
        self._init_phase = int(phase)
        self.reset(phase)

    # ------------------------------------------------------------------ state
    def reset(self, phase: Optional[int] = None) -> None:
        """Forget history; optionally set a new ``phase`` (default: the constructor's)."""
        phase = self._init_phase if phase is None else int(phase)
        if not 0 <= phase < self.down:
            raise ValueError(f"phase must be in [0, {self.down}) (got {phase})")
        self.phase = phase
        self._n_next = 0  # next local output number
        self._base = -(self._lk - 1)  # local input index of _buf[0]
        self._buf: Optional[np.ndarray] = None
        self._dtype: Optional[np.dtype] = None

    def n_outputs(self, n_inputs: int) -> int:
        """Outputs produced (since reset) after ``n_inputs`` inputs."""
        num = n_inputs * self.up - self.phase
        return max(0, -(-num // self.down))

    @property
    def ratio(self) -> Fraction:
        """Output rate / input rate."""
        return Fraction(self.up, self.down)

    # ------------------------------------------------------------------ GEMM tables
    def _tables(self, dtype: np.dtype):
        """Block-Toeplitz tap matrices for work dtype ``dtype`` (cached)."""
        key = (dtype, self.phase % self.up)
        if key in self._cache:
            return self._cache[key]
        U, D, P, Lk = self.up, self.down, self.block, self._lk
        phi = self.phase
        G = P * U  # outputs per block
        B = P * D  # inputs per block
        p = np.arange(G)
        c = (p * D + phi) // U - phi // U  # newest input of output p, relative
        rho = (p * D + phi) % U  # polyphase branch of output p
        M = -(-(int(c[-1]) + Lk) // B)
        i = np.arange(B)
        T = np.zeros((M, B, G), dtype=self._hpad.dtype)
        for m in range(M):  # loop over tap blocks (a few)
            mt = c[None, :] + Lk - 1 - m * B - i[:, None]  # tap index within the branch
            ok = (mt >= 0) & (mt < Lk)
            idx = rho[None, :] + np.clip(mt, 0, Lk - 1) * U
            T[m] = np.where(ok, self._hpad[idx], 0)
        keep = [m for m in range(M) if np.any(T[m])]
        rdt = _real_of(dtype)
        if np.issubdtype(dtype, np.complexfloating):
            # interleaved (re, im) rows/columns: y_re = x_re h_re - x_im h_im, y_im = x_re h_im + x_im h_re
            T2 = np.zeros((M, 2 * B, 2 * G), dtype=rdt)
            hr, hi = T.real, (T.imag if self.taps_complex else 0)
            T2[:, 0::2, 0::2] = hr
            T2[:, 1::2, 1::2] = hr
            if self.taps_complex:
                T2[:, 0::2, 1::2] = hi
                T2[:, 1::2, 0::2] = -hi
            tables = T2
        else:
            tables = T.real.astype(rdt)
        out = (B, G, M, [(m, np.ascontiguousarray(tables[m])) for m in keep])
        self._cache[key] = out
        return out

    # ------------------------------------------------------------------ compute
    def _direct(self, buf: np.ndarray, base: int, n0: int, n1: int, out: np.ndarray) -> None:
        """Outputs n0..n1-1 by direct dot products (chunk edges; few outputs); ``buf[0]`` is
        local input ``base``."""
        if n1 <= n0:
            return
        U, D = self.up, self.down
        key = ("direct", out.dtype)
        if key not in self._cache:  # per-branch reversed taps, (up, Lk), in the output dtype
            br = np.arange(U)[:, None] + np.arange(self._lk)[None, :] * U
            self._cache[key] = (np.arange(self._lk), self._hpad[br].astype(out.dtype))
        lags, H = self._cache[key]
        t = np.arange(n0, n1) * D + self.phase
        X = buf[(t // U - base)[:, None] - lags[None, :]]
        if U == 1:
            np.matmul(X, H[0], out=out)
        else:
            out[:] = np.einsum("ij,ij->i", X, H[t % U])

    def _gemm(self, buf: np.ndarray, base: int, n_s: int, n_end: int, out: np.ndarray) -> int:
        """Outputs from ``n_s`` (a multiple of ``up``) in whole blocks; returns how many."""
        B, G, M, tables = self._tables(buf.dtype)
        U, D, Lk = self.up, self.down, self._lk
        # window start (local input index) of block 0: newest input of output n_s minus (Lk-1)
        w0 = (n_s * D) // U + self.phase // U - (Lk - 1) - base
        avail_blocks = (len(buf) - w0) // B
        Q = min((n_end - n_s) // G, avail_blocks - M + 1)
        if Q <= 0:
            return 0
        seg = buf[w0 : w0 + (Q + M - 1) * B]
        cplx = np.issubdtype(buf.dtype, np.complexfloating)
        if cplx:
            W = seg.view(_real_of(buf.dtype)).reshape(Q + M - 1, 2 * B)
            Y = out[: Q * G].view(_real_of(buf.dtype)).reshape(Q, 2 * G)
        else:
            W = seg.reshape(Q + M - 1, B)
            Y = out[: Q * G].reshape(Q, G)
        if not tables:  # all-zero taps
            Y[...] = 0
            return Q * G
        # rows per GEMM call: small enough that BLAS stays single-threaded (GEMM_MAX_MACS),
        # large enough to amortise the call
        k_dim, n_dim = tables[0][1].shape
        step = max(8, GEMM_MAX_MACS // (k_dim * n_dim))
        tmp = np.empty((min(step, Q), n_dim), dtype=Y.dtype) if len(tables) > 1 else None
        for r0 in range(0, Q, step):
            r1 = min(Q, r0 + step)
            Yr = Y[r0:r1]
            m0, T0 = tables[0]
            np.matmul(W[r0 + m0 : r1 + m0], T0, out=Yr)
            for m, Tm in tables[1:]:
                t = tmp[: r1 - r0]
                np.matmul(W[r0 + m : r1 + m], Tm, out=t)
                Yr += t
        return Q * G

    def _newest(self, n: int) -> int:
        """Local index of the newest input of output ``n``."""
        return (n * self.down + self.phase) // self.up

    def _first_output_from(self, k: int) -> int:
        """First output whose oldest input is at local index >= ``k``."""
        return max(0, -(-((k + self._lk - 1) * self.up - self.phase) // self.down))

    def _compute(self, buf: np.ndarray, base: int, n0: int, n1: int, y: np.ndarray) -> None:
        """Outputs n0..n1-1 into ``y`` from ``buf`` (``buf[0]`` = local input ``base``)."""
        if n1 <= n0:
            return
        U = self.up
        n_al = min(n1, -(-n0 // U) * U)
        self._direct(buf, base, n0, n_al, y[: n_al - n0])
        done = self._gemm(buf, base, n_al, n1, y[n_al - n0 :]) if n_al < n1 else 0
        self._direct(buf, base, n_al + done, n1, y[n_al - n0 + done :])

    def process(self, x) -> np.ndarray:
        """Consume the next input samples; return the outputs that became available."""
        x = _as_1d(x)
        work, out_dt = _work_dtypes(x.dtype, self.taps_complex)
        if self._dtype is None or self._dtype != work:
            old = self._buf
            self._dtype = work
            self._buf = np.zeros(self._lk - 1, dtype=work) if old is None else old.astype(work)
        x = np.ascontiguousarray(x, dtype=work)
        hist, base = self._buf, self._base
        x0 = base + len(hist)  # local index of x[0]
        n_end = self.n_outputs(x0 + len(x))
        n0 = self._n_next
        y = np.empty(max(0, n_end - n0), dtype=out_dt)
        # outputs reaching back into the history come from a small (history + head of x)
        # buffer; the rest straight from x, so the chunk itself is never copied
        n_mid = min(max(n0, self._first_output_from(x0)), n_end)
        if n_mid > n0:
            need = self._newest(n_mid - 1) - x0 + 1
            head = np.concatenate([hist, x[: max(need, 0)]])
            self._compute(head, base, n0, n_mid, y[: n_mid - n0])
        self._compute(x, x0, n_mid, n_end, y[n_mid - n0 :])
        self._n_next = max(n0, n_end)
        # keep inputs from the oldest one the next output needs
        oldest = self._newest(self._n_next) - (self._lk - 1)
        if oldest >= x0:
            cut = min(oldest - x0, len(x))
            self._buf = x[cut:].copy()
            self._base = x0 + cut
        else:
            self._buf = np.concatenate([hist[oldest - base :], x])
            self._base = oldest
        return y


class FirFilter:
    """Streaming FIR ``y = lfilter(taps, 1, x)`` with carried history.

    ``method``: ``"gemm"`` (block-Toeplitz matrix products, fastest for short filters),
    ``"fft"`` (overlap-add via ``scipy.signal.oaconvolve`` over history + chunk, for long
    filters) or ``"auto"`` (``"fft"`` above :data:`FFT_MIN_TAPS` taps).
    """

    def __init__(self, taps, method: str = "auto"):
        h = np.asarray(taps)
        if method not in ("auto", "gemm", "fft"):
            raise ValueError(f"unknown FIR method {method!r}")
        if method == "auto":
            method = "fft" if h.size > FFT_MIN_TAPS else "gemm"
        self.method = method
        self._rs = Resampler(h, 1, 1)
        self.taps = self._rs.taps
        self.reset()

    def reset(self) -> None:
        """Forget the input history (zeros before the next sample)."""
        self._rs.reset()
        self._hist: Optional[np.ndarray] = None

    def process(self, x) -> np.ndarray:
        """Filter the next samples; output has the same length (and precision) as ``x``."""
        if self.method == "gemm":
            return self._rs.process(x)
        x = _as_1d(x)
        _, out_dt = _work_dtypes(x.dtype, self._rs.taps_complex)
        L = self.taps.size
        if self._hist is None:
            self._hist = np.zeros(L - 1, dtype=out_dt)
        buf = np.concatenate([self._hist.astype(out_dt, copy=False), x.astype(out_dt, copy=False)])
        if len(x):
            h = self.taps.astype(out_dt if self._rs.taps_complex else _real_of(out_dt))
            y = signal.oaconvolve(buf, h, mode="valid").astype(out_dt, copy=False)
        else:
            y = np.zeros(0, dtype=out_dt)
        self._hist = buf[len(buf) - (L - 1) :].copy() if L > 1 else buf[:0].copy()
        return y


class Decimator(Resampler):
    """Streaming polyphase decimator by integer ``down``: ``upfirdn(taps, x, 1, down)``.

    Output ``n`` sits at input ``n*down + phase`` (its newest input sample).
    """

    def __init__(self, taps, down: int, phase: int = 0, block: Optional[int] = None):
        super().__init__(taps, 1, down, phase, block)


class BoxcarDecimator:
    """Integrate-and-dump by ``down``: ``y[n] = sum_{j<down} x[n*down + phase - j]``.

    Each output is the sum (``mean=True``: the mean) of the ``down`` inputs ending at input
    ``n*down + phase`` (zero history before the first input), i.e. ``upfirdn(ones(down), x,
    1, down)``. Integer input is summed exactly in int64 (``mean=True``: float64); float and
    complex input keep their precision and use the same GEMM engine as :class:`Decimator`
    (faster than ``reshape(-1, down).sum(1)``).
    """

    def __init__(self, down: int, phase: int = 0, mean: bool = False):
        self.down = int(down)
        if self.down < 1:
            raise ValueError(f"down must be >= 1 (got {down})")
        self.mean = bool(mean)
        self._init_phase = int(phase)
        g = 1.0 / self.down if self.mean else 1.0
        self._rs = Resampler(np.full(self.down, g), 1, self.down, phase)
        self.reset(phase)

    def reset(self, phase: Optional[int] = None) -> None:
        """Forget the partial sum; optionally set a new ``phase``."""
        phase = self._init_phase if phase is None else int(phase)
        self._rs.reset(phase)
        self.phase = phase
        # integer path: pending inputs of the current window, preceded by zeros
        self._pending: Optional[np.ndarray] = None

    def n_outputs(self, n_inputs: int) -> int:
        return self._rs.n_outputs(n_inputs)

    def process(self, x) -> np.ndarray:
        """Sum the next samples in windows of ``down``; returns the completed windows."""
        x = _as_1d(x)
        if not np.issubdtype(x.dtype, np.integer) and x.dtype != np.bool_:
            return self._rs.process(x)
        D = self.down
        if self._pending is None:
            self._pending = np.zeros(D - 1 - self.phase, dtype=np.int64)
        buf = np.concatenate([self._pending, x.astype(np.int64)])
        nw = len(buf) // D
        y = buf[: nw * D].reshape(nw, D).sum(axis=1)
        self._pending = buf[nw * D :].copy()
        return y / D if self.mean else y


def lowpass_taps(down: int, up: int = 1, taps_per_phase: int = 8, cutoff: float = 0.8,
                 window="hamming") -> np.ndarray:
    """Anti-aliasing lowpass taps for a rate change by ``up/down`` (float64).

    ``cutoff`` is the passband edge as a fraction of the lower of the two Nyquist rates;
    the filter has ``taps_per_phase * max(up, down)`` taps, DC gain ``up`` (so a
    :class:`Resampler` keeps amplitudes) and group delay ``(ntaps - 1) / 2`` upsampled samples.
    """
    down, up = int(down), int(up)
    if down < 1 or up < 1:
        raise ValueError("up and down must be >= 1")
    if not 0 < cutoff <= 1:
        raise ValueError("cutoff must be in (0, 1]")
    r = max(up, down)
    n = max(1, int(taps_per_phase) * r)
    if r == 1:
        return np.ones(1)
    h = signal.firwin(n, cutoff / r, window=window)
    return h * (up / h.sum())
