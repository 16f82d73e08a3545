"""Compiled ``dsp.gen2.batch.BatchPrimitive`` / ``_Frames`` kernels (``src/primitive.c``), same values.

:func:`build` fills the back-to-back cumulative sums of the windows, :func:`value` evaluates
the primitive at fractional positions, :func:`refine_timing` is ``_Frames.refine_timing``.
Each returns None / False when the library is unavailable (the caller runs its numpy code);
arguments are BatchPrimitive's attributes (``c`` complex64, ``rows``/``ns``/``lo`` int64).
Arrays go to C by address (:func:`dsp.native.ptr`), each first made C-contiguous of the
kernel's dtype.
"""

from typing import Optional, Sequence, Tuple

import numpy as np

from . import VOIDP, addresses, c_array, c_double, c_int, c_int64, library, ptr

ABI = 5

_SIGNATURES = {
    "primitive_build": (c_int, [VOIDP, VOIDP, c_int64, c_int64, VOIDP, VOIDP, VOIDP, VOIDP, c_int64]),
    "primitive_value": (c_int, [VOIDP, c_int64, VOIDP, VOIDP, VOIDP, c_int64, c_int64, VOIDP, c_int64, c_int64,
                                VOIDP, VOIDP]),
    "primitive_refine_timing": (c_int, [VOIDP, c_int64, VOIDP, VOIDP, VOIDP, c_int64, c_int64, VOIDP, c_int64,
                                        c_int64, VOIDP, VOIDP, VOIDP, c_double, c_int64, c_double, VOIDP]),
    "primitive_value128": (None, [VOIDP, VOIDP, c_int64, c_int64, VOIDP, c_int64, VOIDP]),
    "primitive_template_corr128": (None, [VOIDP, VOIDP, c_int64, c_int64, VOIDP, c_int64, VOIDP, c_int64, VOIDP,
                                          VOIDP, c_int64, VOIDP]),
    "frame128_refit": (c_int, [VOIDP, VOIDP, c_int64, c_int64, c_double, c_double, VOIDP, c_int64, VOIDP]),
    "frame128_refine": (c_int, [VOIDP, VOIDP, c_int64, c_int64, VOIDP, c_int64, VOIDP, VOIDP, c_double, c_int64]),
    "frame128_half_stats": (c_int, [VOIDP, VOIDP, c_int64, c_int64, c_double, c_double, c_int64, c_int64, c_int64,
                                    VOIDP, c_double, c_double, c_double, c_double, VOIDP, VOIDP]),
}


def _lib():
    return library("primitive", ABI, _SIGNATURES)


def available() -> bool:
    return _lib() is not None


def _layout(c, rows, ns, lo):
    """The primitive's arrays as the kernels take them (the kernels check the row spans)."""
    return c_array(c, np.complex64), c_array(rows, np.int64), c_array(ns, np.int64), c_array(lo, np.int64)


def _check(rc: int, what: str) -> None:
    if rc != 0:
        raise ValueError(f"{what}: a row names no window or runs past the primitive")


def build(xs: Sequence[np.ndarray], decim: int, lo: np.ndarray, ns: np.ndarray, rows: np.ndarray,
          c: np.ndarray) -> bool:
    """Fill ``c`` (complex64, zeros, ``sum(ns + 1) + 1`` entries) with each window's
    cumulative sum of ``decim``-sample boxcar sums from ``lo[w]`` (``ns[w]`` of them) at
    ``c[rows[w] + 1:]``; False (``c`` untouched) without the library."""
    lib = _lib()
    if lib is None:
        return False
    if c.dtype != np.complex64 or not c.flags.c_contiguous:
        raise ValueError("build: c must be a contiguous complex64 array")
    xs = [c_array(x, np.complex64) for x in xs]
    lens = np.array([len(x) for x in xs], dtype=np.int64)
    lo, ns, rows = (c_array(a, np.int64) for a in (lo, ns, rows))
    addr = addresses(xs)            # held in a local: ptr() of a temporary would dangle
    _check(lib.primitive_build(ptr(addr), ptr(lens), len(xs), max(int(decim), 1), ptr(lo), ptr(ns),
                               ptr(rows), ptr(c), len(c)), "build")
    return True


def value(c: np.ndarray, rows: np.ndarray, ns: np.ndarray, lo: np.ndarray, decim: int, u: np.ndarray,
          sel: Optional[np.ndarray]) -> Optional[np.ndarray]:
    """Primitive at positions ``u`` (shape (R, ...), row q of window ``sel[q]``, or of window q
    when ``sel`` is None), complex64 of ``u``'s shape; None without the library."""
    lib = _lib()
    if lib is None:
        return None
    c, rows, ns, lo = _layout(c, rows, ns, lo)
    u = c_array(u, np.float64)
    R = u.shape[0] if u.ndim else 0
    P = u.size // R if R else 0
    out = np.empty(u.shape, dtype=np.complex64)
    if R == 0 or P == 0:
        return out
    s = None if sel is None else c_array(sel, np.int64)
    if s is not None and len(s) != R:
        raise ValueError(f"value: {len(s)} window indices for {R} position rows")
    _check(lib.primitive_value(ptr(c), len(c), ptr(rows), ptr(ns), ptr(lo), len(rows), max(int(decim), 1), ptr(u),
                               R, P, ptr(s), ptr(out)), "value")
    return out


def refine_timing(c: np.ndarray, rows: np.ndarray, ns: np.ndarray, lo: np.ndarray, decim: int,
                  sel: Optional[np.ndarray], chips: np.ndarray, start: np.ndarray, blf: np.ndarray, rate: float,
                  rounds: int, delta0: float, mid: Optional[np.ndarray]) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """``_Frames.refine_timing`` of the frames (window ``sel[q]`` of the primitive, chips
    (W, k) float64, ``start`` input samples, ``blf`` Hz; ``mid`` the cached primitive at the
    first pass's on-time edges, (W, k + 2) complex64, or None): the new (start, blf) arrays,
    or None without the library."""
    lib = _lib()
    if lib is None:
        return None
    c, rows, ns, lo = _layout(c, rows, ns, lo)
    chips = c_array(chips, np.float64)
    W, k = chips.shape
    st = np.array(start, dtype=np.float64)
    bl = np.array(blf, dtype=np.float64)
    if st.shape != (W,) or bl.shape != (W,):
        raise ValueError("refine_timing: start/blf must have one entry per frame")
    if mid is not None:
        mid = c_array(mid, np.complex64)
        if mid.shape != (W, k + 2):
            raise ValueError(f"mid: shape {mid.shape}, expected {(W, k + 2)}")
    s = None if sel is None else c_array(sel, np.int64)
    if s is not None and len(s) != W:
        raise ValueError(f"refine_timing: {len(s)} window indices for {W} frames")
    _check(lib.primitive_refine_timing(ptr(c), len(c), ptr(rows), ptr(ns), ptr(lo), len(rows), max(int(decim), 1),
                                       ptr(s), W, k, ptr(chips), ptr(st), ptr(bl), float(rate), int(rounds),
                                       float(delta0), ptr(mid)), "refine_timing")
    return st, bl


class Window128:
    """A ``dsp.gen2.reply.Primitive``'s arrays as the kernels take them, converted and
    addressed once per window (each kernel call then costs a few microseconds of Python):
    ``c`` cumulative sums and ``y`` block sums (complex128, ``n + 1`` entries each), ``decim``
    its boxcar decimation."""

    __slots__ = ("c", "y", "n", "decim", "pc", "py")

    def __init__(self, c: np.ndarray, y: np.ndarray, n: int, decim: int):
        self.c, self.y = c_array(c, np.complex128), c_array(y, np.complex128)
        if len(self.c) < n + 1 or len(self.y) < n + 1:
            raise ValueError("reply primitive: c and y need n + 1 entries")
        self.n, self.decim = int(n), max(int(decim), 1)
        self.pc, self.py = ptr(self.c), ptr(self.y)


def window128(c: np.ndarray, y: np.ndarray, n: int, decim: int) -> Optional[Window128]:
    """The :class:`Window128` of a reply primitive, or None without the library."""
    return None if _lib() is None else Window128(c, y, n, decim)


def value128(win: Window128, u) -> Optional[np.ndarray]:
    """``dsp.gen2.reply.Primitive.value`` at positions ``u`` (input samples): complex128 of
    ``u``'s shape, or None without the library."""
    lib = _lib()
    if lib is None:
        return None
    u = c_array(u, np.float64)
    out = np.empty(u.shape, dtype=np.complex128)
    lib.primitive_value128(win.pc, win.py, win.n, win.decim, ptr(u), u.size, ptr(out))
    return out


def template_corr128(win: Window128, taus, ells, idx, w) -> Optional[np.ndarray]:
    """``sum_e w[e] value(taus[t] + ells[f] idx[e])`` as an (F, T) complex128 array (the
    template correlation of ``reply._search``), or None without the library."""
    lib = _lib()
    if lib is None:
        return None
    taus, ells, idx, w = (c_array(a, np.float64) for a in (taus, ells, idx, w))
    if len(idx) != len(w):
        raise ValueError("template_corr128: one weight per edge")
    out = np.empty((len(ells), len(taus)), dtype=np.complex128)
    lib.primitive_template_corr128(win.pc, win.py, win.n, win.decim, ptr(taus), len(taus), ptr(ells), len(ells),
                                   ptr(idx), ptr(w), len(idx), ptr(out))
    return out


# ---- one reply candidate (dsp.gen2.reply._Frame) on an unmasked reply.Primitive
def frame_refit(win: Window128, start: float, ell: float, chips: np.ndarray) -> Optional[Tuple[complex, complex, float]]:
    """``_Frame.refit_channel``'s fit (``channel_fit.fit_channel`` with a scalar ``ell``) of
    the chips ``chips`` (float64) from ``start``: (h, d, residual_var per chip integral), or
    None without the library."""
    lib = _lib()
    if lib is None:
        return None
    chips = c_array(chips, np.float64)
    out = np.empty(5)
    rc = lib.frame128_refit(win.pc, win.py, win.n, win.decim, start, ell, ptr(chips), len(chips), ptr(out))
    if rc == -1:
        raise ValueError("fit_channel needs >= 2 chips and one statistic per chip")
    if rc != 0:
        return None
    hr, hi, dr, di, rv = out.tolist()
    return complex(hr, hi), complex(dr, di), rv


def frame_refine(win: Window128, chips: np.ndarray, start: float, blf: float, rate: float,
                 rounds: int) -> Optional[Tuple[float, float]]:
    """``_Frame.refine_timing`` of one candidate: the new (start, blf), or None without the
    library."""
    lib = _lib()
    if lib is None:
        return None
    chips = c_array(chips, np.float64)
    sb = np.array([start, blf], dtype=np.float64)
    p = ptr(sb)
    if lib.frame128_refine(win.pc, win.py, win.n, win.decim, ptr(chips), len(chips), p, p + 8, rate,
                           int(rounds)) != 0:
        return None
    st, bl = sb.tolist()
    return st, bl


def frame_half_stats(win: Window128, start: float, ell: float, kt: int, m: int, n_bits: int, q: np.ndarray,
                     d: complex, h: complex) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """``_Frame.half_stats``: the Viterbi inputs (a, b) of the first ``n_bits`` data bits, or
    None without the library."""
    lib = _lib()
    if lib is None:
        return None
    q = c_array(q, np.float64)
    if len(q) != m:
        raise ValueError("half_stats: one pattern value per chip of a half-symbol")
    ab = np.empty((2, n_bits))
    p = ptr(ab)
    if lib.frame128_half_stats(win.pc, win.py, win.n, win.decim, start, ell, int(kt), int(m), int(n_bits), ptr(q),
                               d.real, d.imag, h.real, h.imag, p, p + 8 * n_bits) != 0:
        return None
    return ab[0], ab[1]
