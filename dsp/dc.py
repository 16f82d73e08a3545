"""DC (carrier leakage) estimation and removal.

A monostatic or bistatic backscatter reader sees its own carrier leak into the receiver as
a large, slowly varying complex DC term on which the tag's modulation rides. Two tools:

* :func:`estimate_dc` - the DC of one window (complex mean, or a robust median of the real
  and imaginary parts that ignores a minority of samples carrying a tag reply).
* :class:`DCTracker` - a streaming, causal estimator and remover of a slowly varying DC.

DCTracker conventions
---------------------
The stream is cut into blocks of ``block`` samples counted from the last reset (block ``k``
holds local samples ``k*block .. (k+1)*block - 1``). With ``m_k`` the mean of block ``k``
and ``a = 1 - exp(-block / tau)`` (``tau`` = ``time_constant`` in samples), the estimate
applied to block ``k`` is ``e_k``, built only from *earlier* blocks::

    e_1 = m_0,    e_{k+1} = e_k + a * (m_k - e_k)       (one-pole IIR over block means)

and the output is ``y[n] = x[n] - e_k`` for ``n`` in block ``k >= 1``. In block 0, before
any block is complete, ``y[n] = x[n] - mean(x[0..n])`` (the running mean so far). So a DC
step is followed with time constant ``tau`` samples (``tau / rate`` seconds) after a
latency of one block; a DC drifting at ``v`` per second leaves a residual of about
``v * (tau + 1.5 * block) / rate``. The subtracted estimate is piecewise constant per block
(steps of ``a * (m_k - e_k)``, i.e. tiny for a tracked DC). Use :func:`time_constant_samples`
to convert seconds to samples.

Cost: one block-wise sum and one subtraction per sample (~400 MS/s for complex64 on one
core); the IIR runs at the block rate. Block sums are pairwise sums in the input's
precision, so any chunking gives bit-identical output; complex64 in -> complex64 out.
"""

import math
from typing import Optional

import numpy as np


def time_constant_samples(seconds: float, rate: float) -> float:
    """A time constant of ``seconds`` at ``rate`` samples/s, in samples (must be > 0)."""
    tau = float(seconds) * float(rate)
    if not math.isfinite(tau) or tau <= 0:
        raise ValueError(f"DC time constant must be positive (got {seconds} s at {rate} S/s)")
    return tau


def estimate_dc(x, method: str = "mean") -> complex:
    """DC of the window ``x``: ``"mean"`` (complex mean) or ``"median"`` (median of the
    real parts + 1j * median of the imaginary parts; robust when fewer than half of the
    samples carry a burst). Returns a Python complex (float for real input); NaN for an
    empty window."""
    x = np.asarray(x)
    if x.size == 0:
        return complex("nan") if np.iscomplexobj(x) else float("nan")
    if method == "mean":
        v = np.mean(x, dtype=np.complex128 if np.iscomplexobj(x) else np.float64)
    elif method == "median":
        if np.iscomplexobj(x):
            v = complex(np.median(x.real), np.median(x.imag))
        else:
            v = float(np.median(x))
    else:
        raise ValueError(f"unknown DC estimation method {method!r} (use 'mean' or 'median')")
    return complex(v) if np.iscomplexobj(x) else float(v)


class DCTracker:
    """Streaming causal DC removal (see module docstring for the exact recursion).

    ``time_constant``: ``tau`` in samples (> 0). ``block``: samples per block (>= 1),
    default 1024 (0.5 ms at 2 MS/s). ``remove=False`` makes :meth:`process` return the
    input unchanged while still tracking (read the estimate from :attr:`dc`).
    """

    def __init__(self, time_constant: float, block: int = 1024, remove: bool = True):
        tau = float(time_constant)
        if not math.isfinite(tau) or tau <= 0:
            raise ValueError(f"DC time constant must be positive samples (got {time_constant})")
        self.block = int(block)
        if self.block < 1:
            raise ValueError(f"DC block must be >= 1 sample (got {block})")
        self.time_constant = tau
        self.alpha = -math.expm1(-self.block / tau)
        self.remove = bool(remove)
        self.reset()

    def reset(self) -> None:
        """Forget the estimate; the next sample starts block 0 again."""
        self._e: complex = 0j  # estimate applied to the current block (valid once _k >= 1)
        self._k = 0  # completed blocks
        self._pend: Optional[np.ndarray] = None  # samples of the current partial block

    @property
    def dc(self) -> Optional[complex]:
        """Current estimate ``e_k`` (None before the first block completes)."""
        return self._e if self._k else None

    @property
    def blocks_done(self) -> int:
        """Blocks completed since the last reset."""
        return self._k

    def _close_blocks(self, X: np.ndarray) -> np.ndarray:
        """Update the estimate with the whole blocks ``X`` (nb, block); return the estimate
        that applied to each of them. Block sums are ``X.sum(axis=1)`` in the input's own
        precision (pairwise summation), whichever way the block arrived, so any chunking
        gives bit-identical estimates."""
        means = X.sum(axis=1).astype(np.complex128) / self.block
        est = np.empty(len(means), dtype=np.complex128)
        for b in range(len(means)):  # IIR at the block rate
            est[b] = self._e
            m = complex(means[b])
            self._e = m if self._k == 0 else self._e + self.alpha * (m - self._e)
            self._k += 1
        return est

    def process(self, x) -> np.ndarray:
        """Remove (and track) the DC of the next samples; same length and dtype as ``x``
        (integer input gives float64)."""
        x = np.asarray(x)
        if x.ndim != 1:
            raise ValueError(f"expected a 1-D sample array, got shape {x.shape}")
        if not np.issubdtype(x.dtype, np.inexact):
            x = x.astype(np.float64)
        cplx = np.iscomplexobj(x)
        if self._pend is None:
            self._pend = x[:0].copy()
        elif self._pend.dtype != x.dtype:
            dt = np.result_type(self._pend.dtype, x.dtype)
            self._pend, x = self._pend.astype(dt), x.astype(dt)
        y = np.empty(len(x), dtype=x.dtype) if self.remove else x
        B, n = self.block, len(x)
        npend = len(self._pend)

        def sub(dst: slice, src: np.ndarray, e) -> None:
            if self.remove:
                e = np.asarray(e if cplx else np.real(e))
                np.subtract(src, e.astype(x.dtype), out=y[dst])

        # 1. head: complete the pending partial block
        h = min(B - npend, n) if npend or self._k == 0 else 0
        if h:
            if self._k == 0:  # running mean inside block 0 (cumsum over the whole block so far)
                acc = np.complex128 if cplx else np.float64
                c = np.cumsum(np.concatenate([self._pend, x[:h]]), dtype=acc)[npend:]
                sub(slice(0, h), x[:h], c / np.arange(npend + 1, npend + h + 1))
            else:
                sub(slice(0, h), x[:h], self._e)
            if npend + h == B:
                self._close_blocks(np.concatenate([self._pend, x[:h]])[None, :])
                self._pend = x[:0].copy()
            else:
                self._pend = np.concatenate([self._pend, x[:h]])
        # 2. whole blocks (estimate of block k uses blocks < k)
        nb = (n - h) // B
        if nb:
            X = x[h : h + nb * B].reshape(nb, B)
            est = self._close_blocks(X)
            if self.remove:
                e = (est if cplx else est.real).astype(x.dtype)
                np.subtract(X, e[:, None], out=y[h : h + nb * B].reshape(nb, B))
        # 3. tail: start a new partial block
        t0 = h + nb * B
        if t0 < n:
            sub(slice(t0, n), x[t0:], self._e)
            self._pend = x[t0:].copy()
        return y
