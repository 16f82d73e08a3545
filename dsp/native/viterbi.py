"""Compiled :func:`dsp.gen2.viterbi.viterbi_decode_batch` (``src/viterbi.c``), identical paths.

:func:`decode_batch` takes the numpy kernel's arguments: ``a``, ``b`` (W, n) float64 half-symbol
statistics (``a[w, j]`` the first half-symbol of bit j of frame w, ``b`` the second; bit index 0
is the first data bit after the preamble), ``encoding`` "FM0" or a Miller name (anything else
than "FM0" is Miller, as in the numpy kernel) and ``last_bit_one`` (the final dummy data-1
forced). It returns ``(bits uint8 (W, n), levels int8 (W, 2n))``, levels +1/-1 per half-symbol
in time order, bit for bit the numpy kernel's output: the C code makes the same float64 sums
and the same comparisons in the same order (ties go the same way; NaN statistics too).

It returns None (the caller runs the numpy code) when the library is unavailable, or when the
input is not what the C kernel takes: not two 2-D arrays of one shape, no frames or no bits
(the numpy code handles or rejects those itself, with its own messages).

:func:`decode_miller` is the same kernel for one Miller frame in the form of
:func:`dsp.gen2.viterbi.viterbi_decode` (bits, levels and the survivor's path metric, the
scalar decoder's float64 sums: identical too); FM0 is not taken there (its metric is a numpy
pairwise sum, and its numpy path has no loop to save).
"""

import ctypes
from typing import Optional, Tuple

import numpy as np

from . import VOIDP, array, c_int, c_int64, library

ABI = 2

# decode_batch runs several times per reply batch, often on a few short frames: its arrays go
# as raw addresses (ndpointer's checks cost about as much as the decoding of a small batch);
# the wrapper makes every one of them C-contiguous of the right dtype and size itself.
_VP = VOIDP
_SIGNATURES = {
    "viterbi_decode_batch": (c_int, [_VP, _VP, c_int64, c_int64, c_int, c_int, _VP, c_int64, _VP, _VP, _VP]),
    "viterbi_tables": (None, [array(np.int64), array(np.int64)]),
    "viterbi_scratch_len": (c_int64, [c_int64]),
}


def _lib() -> Optional[ctypes.CDLL]:
    return library("viterbi", ABI, _SIGNATURES)


def available() -> bool:
    return _lib() is not None


def tables() -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """The C kernel's trellis tables ``(fm0 (2, 2, 3), miller (4, 2, 3))`` int64, indexed
    ``[state, bit] -> (next_state, coefA, coefB)`` like ``dsp.gen2.viterbi._TAB_ARR``; None
    without the library."""
    lib = _lib()
    if lib is None:
        return None
    fm0 = np.zeros((2, 2, 3), dtype=np.int64)
    miller = np.zeros((4, 2, 3), dtype=np.int64)
    lib.viterbi_tables(fm0, miller)
    return fm0, miller


def decode_batch(a, b, encoding: str, last_bit_one: bool = True) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """ML paths of W frames (see the module docstring); None to fall back to numpy."""
    lib = _lib()
    if lib is None:
        return None
    if np.ndim(a) != 2 or np.shape(a) != np.shape(b) or np.size(a) == 0:
        return None
    a = np.ascontiguousarray(a, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    got = _run(lib, a, b, encoding != "FM0", last_bit_one, want_best=False)
    return None if got is None else got[:2]


def decode_miller(a, b, last_bit_one: bool = True) -> Optional[Tuple[np.ndarray, np.ndarray, float]]:
    """One Miller frame: ``a``, ``b`` 1-D (n,) statistics; ``(bits uint8 (n,), levels int8
    (2n,), path metric float)`` as ``viterbi_decode`` returns them; None to fall back."""
    lib = _lib()
    if lib is None:
        return None
    if np.ndim(a) != 1 or np.shape(a) != np.shape(b) or np.size(a) == 0:
        return None
    a = np.ascontiguousarray(a, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    got = _run(lib, a[None, :], b[None, :], True, last_bit_one, want_best=True)
    if got is None:
        return None
    return got[0][0], got[1][0], float(got[2][0])


def _run(lib, a: np.ndarray, b: np.ndarray, miller: bool, last_bit_one: bool, want_best: bool):
    """Call the kernel on C-contiguous float64 (W, n) ``a``, ``b`` (W, n >= 1); None if it refuses."""
    W, n = a.shape
    bits = np.empty((W, n), dtype=np.uint8)
    levels = np.empty((W, 2 * n), dtype=np.int8)
    scratch = np.empty(lib.viterbi_scratch_len(n), dtype=np.uint8)
    best = np.empty(W, dtype=np.float64) if want_best else None
    rc = lib.viterbi_decode_batch(a.ctypes.data, b.ctypes.data, W, n, 1 if miller else 0,
                                  1 if last_bit_one else 0, scratch.ctypes.data, scratch.size,
                                  bits.ctypes.data, levels.ctypes.data,
                                  None if best is None else best.ctypes.data)
    if rc != 0:
        return None
    return bits, levels, best
