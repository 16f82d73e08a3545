"""Compiled ``dsp.gen2.batch.BatchPrimitive`` kernels (``src/primitive.c``), same values.

:func:`build` fills the back-to-back cumulative sums of the windows, :func:`value` evaluates
the primitive at fractional positions. Both return None when the library is unavailable (the
caller runs its numpy code); arguments are BatchPrimitive's attributes.
"""

from typing import Optional, Sequence

import numpy as np

from . import addresses, array, c_int64, library

ABI = 1

_SIGNATURES = {
    "primitive_build": (None, [array(np.int64), c_int64, c_int64, array(np.int64), array(np.int64),
                               array(np.int64), array(np.complex64)]),
    "primitive_value": (None, [array(np.complex64), array(np.int64), array(np.int64), array(np.int64),
                               c_int64, array(np.float64), c_int64, c_int64, array(np.int64, nullable=True),
                               array(np.complex64)]),
}


def _lib():
    return library("primitive", ABI, _SIGNATURES)


def available() -> bool:
    return _lib() is not None


def build(xs: Sequence[np.ndarray], decim: int, lo: np.ndarray, ns: np.ndarray, rows: np.ndarray,
          c: np.ndarray) -> bool:
    """Fill ``c`` (complex64, zeros, ``sum(ns + 1) + 1`` entries) with each window's
    cumulative sum of ``decim``-sample boxcar sums from ``lo[w]`` (``ns[w]`` of them) at
    ``c[rows[w] + 1:]``; False (``c`` untouched) without the library."""
    lib = _lib()
    if lib is None:
        return False
    xs = [np.ascontiguousarray(x, dtype=np.complex64) for x in xs]
    lib.primitive_build(addresses(xs), len(xs), int(decim), np.ascontiguousarray(lo, dtype=np.int64),
                        np.ascontiguousarray(ns, dtype=np.int64), np.ascontiguousarray(rows, dtype=np.int64), c)
    return True


def value(c: np.ndarray, rows: np.ndarray, ns: np.ndarray, lo: np.ndarray, decim: int, u: np.ndarray,
          sel: Optional[np.ndarray]) -> Optional[np.ndarray]:
    """Primitive at positions ``u`` (shape (R, ...), row q of window ``sel[q]``, or of window q
    when ``sel`` is None), complex64 of ``u``'s shape; None without the library."""
    lib = _lib()
    if lib is None:
        return None
    u = np.ascontiguousarray(u, dtype=np.float64)
    R = u.shape[0]
    P = u.size // R if R else 0
    out = np.empty(u.shape, dtype=np.complex64)
    if R == 0 or P == 0:
        return out
    s = None if sel is None else np.ascontiguousarray(sel, dtype=np.int64)
    lib.primitive_value(c, rows, ns, lo, int(decim), u, R, P, s, out)
    return out
