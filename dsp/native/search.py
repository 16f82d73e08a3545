"""Compiled reply presence search (``src/search.c``): ``dsp.gen2.batch._locate``'s coarse,
local and exact stages for all windows in one call, the same values (the order of the float32
tap sums aside).

:func:`locate` returns None when the library is unavailable (the caller runs the numpy stages).
"""

from typing import Optional, Sequence, Tuple

import numpy as np

from . import addresses, array, c_double, c_int, c_int64, library

ABI = 2
MAX_PEAKS = 8

_f8, _i8 = array(np.float64), array(np.int64)
_SIGNATURES = {
    "search_locate": (
        c_int,
        [_i8, _i8, c_int64, _i8, c_int64,                 # addr, lens, W, a, L
         c_int64, c_int64, c_int64, _f8, _f8,             # D, H, Tc, u_lo, u_hi
         _f8, _f8, _f8,                                   # s2c, bn, thr_ref
         c_double, c_double, c_double, c_int64, _f8, _f8,  # rate, half, ec, E, rel_e, w
         c_int64, _i8, _f8, _f8,                          # Fc, k_fe, ell_c, rel_c
         c_int64, c_int64, c_int64,                       # K, sup_f, sup_t
         c_int64, _i8, _i8, _f8,                          # n_st, st_n, st_dts, st_drs
         c_double, c_int64, _f8, c_int64, _f8,            # step_f, exact grid r3, d3
         _f8, _f8, _f8, _f8]),                            # top0, top1, start, blf
}


def _lib():
    return library("search", ABI, _SIGNATURES)


def available() -> bool:
    return _lib() is not None


def _f64(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


def _i64(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.int64)


def locate(xs: Sequence[np.ndarray], a: np.ndarray, L: int, D: int, H: int, Tc: int, u_lo, u_hi, s2c, blf_nom,
           thr_ref, rate: float, half: float, ec: float, rel_e, w, k_fe, ell_c, rel_c, K: int, sup_f: int,
           sup_t: int, stages, step_f: float, exact_drs, exact_dts) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``_locate``'s result (top (W, 2), start, blf) from its grid constants (see
    ``dsp.gen2.batch._locate``: ``a`` segment starts, ``L`` segment length, ``D`` coarse centre
    step, ``H`` guard steps, ``Tc`` coarse centres, ``k_fe`` (Fc, E) coarse taps, ``stages`` a
    list of (centre offsets int, 5 relative BLF offsets), ``exact_drs`` the exact stage's BLF
    offsets in steps of ``step_f``, ``exact_dts`` its centre offsets in samples); None without
    the library."""
    lib = _lib()
    if lib is None:
        return None
    W = len(xs)
    k_fe = _i64(k_fe)
    Fc, E = k_fe.shape
    if W == 0 or K > MAX_PEAKS or any(len(d) != 5 for _, d in stages):
        return None
    xs = [np.ascontiguousarray(x, dtype=np.complex64) for x in xs]
    lens = np.array([len(x) for x in xs], dtype=np.int64)
    st_n = np.array([len(t) for t, _ in stages], dtype=np.int64)
    st_dts = _i64(np.concatenate([t for t, _ in stages])) if stages else np.zeros(0, np.int64)
    st_drs = _f64(np.concatenate([d for _, d in stages])) if stages else np.zeros(0)
    r3, d3 = _f64(exact_drs), _f64(exact_dts)
    top0, top1, start, blf = (np.empty(W) for _ in range(4))
    rc = lib.search_locate(addresses(xs), lens, W, _i64(a), int(L), int(D), int(H), int(Tc), _f64(u_lo),
                           _f64(u_hi), _f64(s2c), _f64(blf_nom), _f64(thr_ref), float(rate), float(half),
                           float(ec), E, _f64(rel_e), _f64(w), Fc, k_fe, _f64(ell_c), _f64(rel_c), int(K),
                           int(sup_f), int(sup_t), len(stages), st_n, st_dts, st_drs, float(step_f),
                           len(r3), r3, len(d3), d3, top0, top1, start, blf)
    if rc != 0:
        return None
    return np.stack((top0, top1), axis=1), start, blf
