"""Compiled sample work of ``dsp.gen2.pie.PieDecoder`` (``src/pie.c``), same values bit for bit.

:func:`envelope` is ``sdr_reader.gen2.command_block``'s |x| and group means,
:func:`block_minmax` is ``_update_blocks``' per-block max/min, :func:`trigger` the Schmitt
trigger and edge search of ``_run_trigger``, :func:`segment_sums` its level sums
(``np.add.reduceat`` order). Each returns None when the library is unavailable (the caller
runs its numpy code). Envelope samples are float32, positions float64 sample indices; arrays
go to C by address (:func:`dsp.native.ptr`), each first made C-contiguous of the kernel's
dtype and held in a local until the call returns.
"""

import ctypes
from typing import Optional, Tuple

import numpy as np

from . import VOIDP, c_array, c_double, c_int64, library, ptr

ABI = 2

_SIGNATURES = {
    "pie_block_minmax": (ctypes.c_int, [VOIDP, c_int64, c_int64, c_int64, VOIDP, VOIDP]),
    "pie_trigger": (c_int64, [VOIDP, c_int64, c_int64, c_int64, c_int64, c_int64, c_int64, VOIDP, VOIDP, VOIDP,
                              VOIDP, VOIDP, c_int64, c_int64, c_int64, c_double, VOIDP, c_int64, VOIDP, VOIDP,
                              VOIDP]),
    "pie_segment_sums": (ctypes.c_int, [VOIDP, c_int64, VOIDP, VOIDP, c_int64, VOIDP]),
    "pie_envelope": (ctypes.c_int, [VOIDP, c_int64, c_int64, ctypes.c_float, ctypes.c_int, VOIDP]),
}

#: largest group the envelope kernel takes (samples per envelope sample)
MAX_GROUP = 4096


def _lib():
    return library("pie", ABI, _SIGNATURES)


def available() -> bool:
    return _lib() is not None


def block_minmax(x: np.ndarray, B: int, nb: int) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """(max, min) of the ``nb`` blocks ``x[k B:(k + 1) B]`` (the last may be shorter), NaN
    samples ignored (NaN for an all-NaN block): ``np.fmax.reduceat`` / ``np.fmin.reduceat``
    at starts 0, B, 2B, ... as float64 arrays; None without the library."""
    lib = _lib()
    if lib is None:
        return None
    x = c_array(x, np.float32)
    B, nb = int(B), int(nb)
    if B < 1 or nb < 0 or (nb and (nb - 1) * B >= x.size):
        raise ValueError(f"block_minmax: {nb} blocks of {B} do not fit {x.size} samples")
    hi = np.empty(nb)
    lo = np.empty(nb)
    lib.pie_block_minmax(ptr(x), x.size, B, nb, ptr(hi), ptr(lo))
    return hi, lo


def trigger(x: np.ndarray, xoff: int, qlo: int, qhi: int, B: int, sel: np.ndarray, valid: np.ndarray,
            fall: np.ndarray, rise: np.ndarray, edge: np.ndarray, eoff: int, W: int, pos0: float,
            state: int) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
    """Schmitt trigger over the trigger blocks (``PieDecoder._run_trigger``), see ``pie.c``.

    ``x``: float32 envelope region (x[0] at absolute index ``pos0``); trigger sample q (block
    q // B of ``sel``/``valid``/``fall``/``rise``, one entry per trigger block) is
    ``x[q + xoff]``, present for ``qlo <= q < qhi``. ``edge``: float64 edge level per block,
    trigger block t being ``edge[t + eoff]``; ``W``: samples searched back for the edge
    crossing. Returns (q of each transition (int64), kind (-1 fall / +1 rise, int8), edge
    position (float64, absolute index), new state), or None without the library."""
    lib = _lib()
    if lib is None:
        return None
    x = c_array(x, np.float32)
    sel = c_array(sel, np.uint8)
    valid = c_array(valid, np.uint8)
    fall = c_array(fall, np.float32)
    rise = c_array(rise, np.float32)
    edge = c_array(edge, np.float64)
    nt = sel.size
    if valid.size != nt or fall.size != nt or rise.size != nt:
        raise ValueError("trigger: one valid flag and threshold pair per trigger block")
    q0, q1 = max(int(qlo), 0), min(int(qhi), nt * int(B))
    if q1 > q0 and (q0 + xoff < 0 or q1 + xoff > x.size):
        raise ValueError("trigger: the trigger region runs past the envelope")
    # every transition but the first of a forced run is a state change inside a scanned
    # sample, so the samples scanned bound their number
    cap = max(q1 - q0, 0) + 1
    qpos = np.empty(cap, dtype=np.int64)
    kind = np.empty(cap, dtype=np.int8)
    pos = np.empty(cap)
    st = ctypes.c_int(int(state))
    m = lib.pie_trigger(ptr(x), x.size, int(xoff), q0, q1, int(B), nt, ptr(sel), ptr(valid), ptr(fall), ptr(rise),
                        ptr(edge), edge.size, int(eoff), int(W), float(pos0), ctypes.byref(st), cap, ptr(qpos),
                        ptr(kind), ptr(pos))
    if m < 0:
        raise ValueError("trigger: an edge level index runs past the level blocks")
    return qpos[:m], kind[:m], pos[:m], st.value


def segment_sums(x: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> Optional[np.ndarray]:
    """float32 sums of ``x[s0[k]:s1[k]]`` in ``np.add.reduceat``'s order (first sample plus
    numpy's pairwise sum of the rest) as float64; NaN where ``s0 >= s1``; None without the
    library."""
    lib = _lib()
    if lib is None:
        return None
    x = c_array(x, np.float32)
    s0 = c_array(s0, np.int64)
    s1 = c_array(s1, np.int64)
    if s0.shape != s1.shape:
        raise ValueError("segment_sums: one end per start")
    out = np.full(s0.size, np.nan, dtype=np.float32)
    if lib.pie_segment_sums(ptr(x), x.size, ptr(s0), ptr(s1), s0.size, ptr(out)) != 0:
        raise ValueError("segment_sums: a segment runs past the envelope")
    return out.astype(np.float64)


# |x| of complex64 as this numpy computes it, checked once per process (None: not yet)
_abs_code: Optional[int] = None       # the formula code found, -1 for none


def _abs_probe() -> np.ndarray:
    """complex64 values whose |x| tells numpy's complex abs apart from other formulas: random
    mantissas at every exponent (incl. subnormals and values whose squares overflow), equal
    and zero parts, signed zeros, infinities and NaN in either part."""
    rng = np.random.default_rng(20261213)
    n = 1 << 16
    e = rng.integers(-149, 128, size=(n, 2))
    parts = (rng.random((n, 2)) + 0.5) * np.exp2(e.astype(np.float64))
    parts *= rng.choice([-1.0, 1.0], size=(n, 2))
    # near-equal parts and parts of very different size
    parts[: n // 8, 1] = parts[: n // 8, 0] * (1 + rng.normal(scale=1e-6, size=n // 8))
    parts[n // 8: n // 4, 1] = parts[n // 8: n // 4, 0] * np.exp2(-rng.integers(1, 40, size=n // 8))
    z = np.clip(parts, -3.4e38, 3.4e38).astype(np.float32)
    special = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1.0, 1e-45, 3.4e38, 1.5e-38], dtype=np.float32)
    sp = np.array([[a, b] for a in special for b in special], dtype=np.float32)
    return np.ascontiguousarray(np.concatenate([z, sp])).view(np.complex64).ravel()


#: the kernel's |x| formulas (src/pie.c): numpy's SIMD one, libm's hypotf
ABS_FORMULAS = {"numpy-simd": 0, "hypotf": 1}


def abs_formula() -> Optional[int]:
    """The kernel's |x| formula that equals ``np.abs`` bit for bit on :func:`_abs_probe` (NaN
    for NaN), None when neither does (the caller keeps numpy). Found once per process:
    numpy's formula depends on its version and the machine (numpy >= 1.25 on x86-64 uses
    its SIMD formula; older numpy, and 32-bit ARM, call hypotf)."""
    global _abs_code
    lib = _lib()
    if lib is None:
        return None
    if _abs_code is None:
        z = _abs_probe()
        with np.errstate(over="ignore", invalid="ignore"):     # the probe's huge parts overflow
            ref = np.abs(z)
        ok = ref == ref
        _abs_code = -1
        for code in ABS_FORMULAS.values():
            got = np.empty(z.size, dtype=np.float32)
            lib.pie_envelope(ptr(z), z.size, 1, 1.0, code, ptr(got))
            if np.array_equal(got.view(np.uint32)[ok], ref.view(np.uint32)[ok]) and \
                    np.array_equal(np.isnan(got), np.isnan(ref)):
                _abs_code = code
                break
    return None if _abs_code < 0 else _abs_code


def abs_matches_numpy() -> bool:
    """True when one of the kernel's |x| formulas is this numpy's (:func:`abs_formula`)."""
    return abs_formula() is not None


def envelope(z: np.ndarray, D: int) -> Optional[np.ndarray]:
    """float32 envelope of complex64 samples ``z`` in groups of ``D``: ``len(z) // D`` means
    of |z| (D = 1: |z| itself), the values of the command block's numpy code (``np.abs``, then
    its group sums times ``float32(1 / D)``). None without the library, for D > MAX_GROUP, or
    when no formula of the kernel is this numpy's ``np.abs`` (:func:`abs_formula`)."""
    lib = _lib()
    D = int(D)
    formula = abs_formula()
    if lib is None or not 1 <= D <= MAX_GROUP or formula is None:
        return None
    z = c_array(z, np.complex64).ravel()
    out = np.empty(z.size // D, dtype=np.float32)
    if out.size or D == 1:
        lib.pie_envelope(ptr(z), z.size if D == 1 else out.size * D, D, float(np.float32(1.0 / D)), formula,
                         ptr(out))
    return out
