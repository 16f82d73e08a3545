"""Compiled block data of the Gen2 reply fine fit (``src/finefit.c``), the numpy kernel's values.

:func:`fine_block_sums` takes ``dsp.gen2.batch.fine_block_sums``'s arguments and returns its
seven arrays, or None when the library is unavailable (switched off, not built, stale) or the
inputs are outside what the kernel handles (then the caller runs its numpy code, which also
gives the error numpy would for malformed input).

Units and conventions (those of the numpy kernel): positions in input samples from each
window's first sample, chip positions in chips from the reply start; block ``n`` of frame ``r``
covers input samples ``i0[r] + n Dk .. i0[r] + (n + 1) Dk - 1`` (0-based). The model's chip
primitive is ``np.interp`` over the integer chip grid ``0 .. K`` (clamped to ``cum[r, 0]`` /
``cum[r, K]`` outside it, numpy's formula ``slope (x - j) + cum[j]`` inside), so ``wv`` agrees
with numpy to float64 rounding of the sums' order only; ``segs`` is bit-identical (float32
differences of the primitive with ``decim == 1``, numpy's pairwise float32 sums of the window
otherwise). ``sw``, ``sww``, ``sx``, ``sxw``, ``sxx`` are float64 sequential sums (numpy's
pairwise / einsum order differs in the last bits).
"""

from typing import Optional, Sequence, Tuple

import numpy as np

from . import VOIDP, addresses, c_array, c_int64, library

ABI = 1

# Arrays go by raw address (c_void_p): every one is made C-contiguous and aligned, of the
# kernel's dtype, by the wrapper itself (c_array, or allocated here), so ndpointer's per-argument
# checks (~1.5 us each, as much as the kernel on a small batch) are not needed.
_P = VOIDP
_SIGNATURES = {
    "finefit_block_sums": (c_int64, [
        c_int64, c_int64, c_int64, c_int64,                  # R, N, Dk, K
        _P, _P, _P, _P, _P, _P,                              # rows, start, ell, i0, nbk, cum
        c_int64, _P, c_int64, _P, _P, _P, c_int64,           # decim, c, nc, prows, pns, plo, W
        _P, _P,                                              # addr, lens (decim > 1; else NULL)
        _P, _P, _P, _P,                                      # wv, segs, sums (sw, sww, sxx), csums (sx, sxw)
    ]),
}


def _lib():
    return library("finefit", ABI, _SIGNATURES)


def available() -> bool:
    """True when the compiled kernel is loaded and enabled."""
    return _lib() is not None


def _int64(a) -> np.ndarray:
    return c_array(a, np.int64)


def fine_block_sums(xs: Sequence[np.ndarray], prim, rows: np.ndarray, start: np.ndarray, ell: np.ndarray,
                    i0: np.ndarray, nbk: np.ndarray, Dk: int, N: int, cum: np.ndarray) -> Optional[Tuple]:
    """``dsp.gen2.batch.fine_block_sums`` (same arguments: windows ``xs``, their
    ``BatchPrimitive`` ``prim``, per frame window ``rows``, reply ``start`` and chip length
    ``ell`` (float64, input samples), first block sample ``i0``, block count ``nbk`` (<= N),
    block length ``Dk`` (input samples), ``N`` blocks, chip-level cumulative sums ``cum``
    (R, K + 1)), compiled: returns (``wv`` (R, N) float64, ``segs`` (R, N) complex64, ``sw``,
    ``sww`` (R,) float64, ``sx``, ``sxw`` (R,) complex128, ``sxx`` (R,) float64), or None (see
    the module docstring)."""
    lib = _lib()
    if lib is None:
        return None
    start = np.asarray(start)
    ell = np.asarray(ell)
    cum = np.asarray(cum)
    # float32 positions or complex levels take other numpy promotions: leave them to numpy
    if start.dtype != np.float64 or ell.dtype != np.float64 or cum.dtype.kind not in "fiub":
        return None
    R = len(rows)
    N = int(N)
    Dk = int(Dk)
    if cum.ndim != 2 or cum.shape[0] != R or cum.shape[1] < 1 or Dk < 1 or N < 0:
        return None
    rows = _int64(rows)
    i0 = _int64(i0)
    nbk = _int64(nbk)
    if not (rows.shape == start.shape == ell.shape == i0.shape == nbk.shape == (R,)):
        return None
    start = c_array(start, np.float64)
    ell = c_array(ell, np.float64)
    cum = c_array(cum, np.float64)
    decim = int(prim.decim)
    keep = lens = addr = None
    if decim > 1:
        if R and (rows.min() < 0 or rows.max() >= len(xs)):
            return None
        keep = [c_array(xs[w], np.complex64) for w in rows.tolist()]
        if any(x.ndim != 1 for x in keep):
            return None
        addr = addresses(keep) if R else np.zeros(1, dtype=np.int64)
        lens = np.array([len(x) for x in keep], dtype=np.int64) if R else np.zeros(1, dtype=np.int64)
    pc = c_array(prim.c, np.complex64)
    prows = _int64(prim.rows)
    pns = _int64(prim.ns)
    plo = _int64(prim.lo)
    if not (prows.shape == pns.shape == plo.shape) or prows.ndim != 1:
        return None
    wv = np.empty((R, N), dtype=np.float64)
    segs = np.empty((R, N), dtype=np.complex64)
    sums = np.empty((3, R), dtype=np.float64)                 # sw, sww, sxx (one argument each)
    csums = np.empty((2, R), dtype=np.complex128)             # sx, sxw
    bad = lib.finefit_block_sums(R, N, Dk, cum.shape[1] - 1, rows.ctypes.data, start.ctypes.data,
                                 ell.ctypes.data, i0.ctypes.data, nbk.ctypes.data, cum.ctypes.data, decim,
                                 pc.ctypes.data, len(pc), prows.ctypes.data, pns.ctypes.data, plo.ctypes.data,
                                 len(prows), None if addr is None else addr.ctypes.data,
                                 None if lens is None else lens.ctypes.data,
                                 wv.ctypes.data, segs.ctypes.data, sums.ctypes.data, csums.ctypes.data)
    del keep
    if bad:
        return None
    return wv, segs, sums[0], sums[1], csums[0], csums[1], sums[2]
