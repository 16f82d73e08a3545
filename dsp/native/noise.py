"""Compiled ``dsp.gen2.batch.noise_stats_rows`` (``src/noise.c``), the same values.

Per row of a 2-D complex array of noise samples (a gap between a reader command and a tag
reply, carrier removed; one record per row, all of ``n`` samples):

* ``var``: the robust complex noise variance ``median |x - med|^2 / ln 2`` (per sample, in the
  samples' squared units), ``med`` the componentwise median, computed in the samples'
  precision (float32 for complex64) as numpy does;
* ``block_var``: the same statistic (float64) of the sums of ``L`` consecutive samples of the
  mean-removed record, at ``L = floor(ell0)`` and ``floor(ell0) + 1``, interpolated linearly at
  the chip length ``ell0`` (samples); NaN where ``floor(ell0) < 1`` or ``n < 4 (floor(ell0) + 1)``
  (also for a NaN or infinite ``ell0``).

Medians are numpy's (the mean of the two middle values, in float64, for an even count), found
by selection in C. :func:`noise_stats_rows` returns None when the library is unavailable, and
also for inputs the kernel leaves to numpy (not complex64/complex128, not 2-D, empty, or
holding NaN/inf samples, whose ordering numpy defines): the caller then runs its numpy code.
"""

from typing import Optional, Tuple

import numpy as np

from . import array, c_double, c_int, c_int64, library

ABI = 1

LN2 = float(np.log(2.0))          # as dsp.gen2.channel_fit.LN2

_SIGNATURES = {
    "noise_stats_rows": (c_int, [array(None), c_int64, c_int64, c_int, array(np.float64), array(np.int64),
                                 c_double, array(np.float64), array(np.float64)]),
}


def _lib():
    return library("noise", ABI, _SIGNATURES)


def available() -> bool:
    return _lib() is not None


def noise_stats_rows(x: np.ndarray, ell0s) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """``(var, block_var)`` float64 arrays of length R for the (R, n) complex array ``x``
    (``ell0s``: one chip length in samples for all rows, or one per row), exactly
    ``dsp.gen2.batch.noise_stats_rows``'s values (to float rounding); None when the numpy
    code must run instead (see the module docstring)."""
    lib = _lib()
    if lib is None:
        return None
    x = np.asarray(x)
    if x.ndim != 2 or x.dtype not in (np.complex64, np.complex128):
        return None
    R, n = x.shape
    ell = np.ascontiguousarray(np.broadcast_to(np.asarray(ell0s, dtype=np.float64), (R,)))
    if R == 0 or n == 0:
        return None
    x = np.ascontiguousarray(x)
    f64 = int(x.dtype == np.complex128)
    flat = x.view(np.float64 if f64 else np.float32)
    with np.errstate(invalid="ignore"):
        L0 = np.floor(ell).astype(np.int64)      # numpy's cast (NaN/inf: out of range -> NaN)
    var = np.empty(R)
    bv = np.empty(R)
    if lib.noise_stats_rows(flat, R, n, f64, ell, L0, LN2, var, bv) != 0:
        return None                                # a NaN/inf sample, or no scratch memory
    return var, bv
