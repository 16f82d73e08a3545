"""Compiled frame pipeline of the batched reply decoder (``src/frames.c``), the numpy path's decisions.

:func:`run` takes the detected frames of one ``dsp.gen2.batch._fast`` call (its
``BatchPrimitive``, each frame's window index, reply kind, and the presence search's start and
BLF) and runs, frame by frame, what ``_fast`` / ``_fast_kind`` do with ``_Frames`` before
``_finish``: first channel fit, first segment decode, timing + channel refit; EPC: the PC
(frame length; XPC frames stop), its timing refit and the doubling segments; the whole-frame
Viterbi, the final rounds and the Miller chip-slip correction, and a converged frame's eye
(``_Frames.eye``); then, on each converged frame, what ``_finish`` tests it on: the CRC-16 and
EPC frame length of its decision, ``_FineFit``'s single-tap fit of (h, d) on block means, and
the collision test (``_collided_rows``) on the FIR residual's upper bound
(``_FineFit.fir_upper``) and, where the bound does not clear a frame whose fit, CRC and length
are good, on the short-FIR residual itself (``_FineFit.fir``, solved in C). ``_finish`` then
applies the eye and collided-frame keep rules and builds the records of the kept frames.

Conventions: positions (``start``) are float64 input-sample indices from each window's first
sample, ``blf`` in Hz (chip length ``rate / (2 blf)`` samples), ``h``/``d`` complex128 with
chip integral ``= ell (d + h chip)``; bits index 0 is the first data bit after the preamble,
levels +1/-1 per half-symbol in time order. The fine fit's ``fine_h``/``fine_d`` are per input
sample (``_FineFit.h``/``.d``), ``rv1`` the single-tap residual variance per input sample and
``ratio`` the collision test's residual / noise variance ratio.

Returns None (the caller runs the numpy code) when the library is unavailable or switched off.
"""

import ctypes
from typing import NamedTuple, Optional, Sequence

import numpy as np

from . import VOIDP, addresses, c_array, c_double, c_int, c_int64, library, ptr

ABI = 3

_SIGNATURES = {
    "frames_run": (c_int, [VOIDP, c_int64, VOIDP, VOIDP, VOIDP, c_int64, c_int64, VOIDP,     # primitive
                           c_int64, VOIDP, VOIDP, VOIDP, VOIDP,                               # F, sel, kind, start, blf
                           c_double, c_int64, VOIDP, VOIDP, VOIDP, c_int64,                   # rate, m, q, tchips, tlev, kt
                           VOIDP, VOIDP, c_int64,                                             # s2c, params, max_bits
                           VOIDP, VOIDP, VOIDP, VOIDP,                                        # lens, addr, s2, n_noise
                           VOIDP, VOIDP, VOIDP, VOIDP, VOIDP, VOIDP, VOIDP, VOIDP]),          # outputs
}

#: per-frame outcome codes (``src/frames.c``)
CONVERGED, NOT_CONVERGED, SHORT, XPC = 0, 1, 2, 3
#: reply kind codes, in ``dsp.gen2.batch._KINDS`` order
KIND_CODES = {"rn16": 0, "epc": 1, "rn16crc": 2}
#: bits of the kernel's per-frame finish flags (``src/frames.c`` FLAG_*)
_FIT_OK, _CRC_OK, _LEN_OK, _COLLIDED, _FIR = 1, 2, 4, 8, 16


class FrameResults(NamedTuple):
    """Per frame: ``outcome`` (int32, the codes above), ``n_total`` (payload bits incl. CRC,
    int64; valid when decoded), final ``start``/``blf`` (float64), ``h``/``d`` (complex128),
    ``eye`` (float64, NaN unless converged),
    ``bits`` (F, max_bits) uint8 (the first ``n_total + 1``, the dummy 1 included, are the
    decision) and ``levels`` (F, 2 max_bits) int8; ``_finish``'s inputs of a converged frame
    (NaN / False otherwise): ``fine_h``, ``fine_d`` (complex128, per input sample), ``rv1``,
    ``ratio`` (float64), ``fit_ok`` (at least 4 fine-fit blocks), ``crc_ok`` (True for an
    RN16), ``len_ok`` (True but for an EPC), ``collided`` and ``fir`` (the FIR residual was
    computed: the bound did not clear the frame) bool."""
    outcome: np.ndarray
    n_total: np.ndarray
    start: np.ndarray
    blf: np.ndarray
    h: np.ndarray
    d: np.ndarray
    eye: np.ndarray
    bits: np.ndarray
    levels: np.ndarray
    fine_h: np.ndarray
    fine_d: np.ndarray
    rv1: np.ndarray
    ratio: np.ndarray
    fit_ok: np.ndarray
    crc_ok: np.ndarray
    len_ok: np.ndarray
    collided: np.ndarray
    fir: np.ndarray


def _lib() -> Optional[ctypes.CDLL]:
    return library("frames", ABI, _SIGNATURES)


def available() -> bool:
    return _lib() is not None


def max_frame_bits(max_epc_words: int) -> int:
    """Longest decision a frame can need: an EPC of ``max_epc_words`` words (PC, EPC, CRC,
    dummy 1), at least an RN16+CRC's 33 bits."""
    return max(33, 16 + 16 * max(int(max_epc_words), 0) + 16 + 1)


def run(prim, sel: np.ndarray, kinds: Sequence[str], start: np.ndarray, blf: np.ndarray, s2c: np.ndarray,
        rate: float, m: int, q: np.ndarray, tmpl_levels: np.ndarray, tmpl_chips: np.ndarray,
        schedule: Sequence[float], max_epc_words: int, xs: Sequence[np.ndarray], s2: np.ndarray,
        n_noise: np.ndarray, fine: Sequence[float]) -> Optional[FrameResults]:
    """Decode the frames (see the module docstring). ``prim``: the ``BatchPrimitive`` (its
    ``c``, ``rows``, ``ns``, ``lo``, ``decim``, ``limit``); ``sel[i]`` frame i's window,
    ``kinds[i]`` its kind, ``s2c[i]`` its chip-integral noise variance (per sample of chip
    length, for the eye); ``m`` chips per half-symbol, ``q`` the half-symbol chip pattern,
    ``tmpl_levels`` / ``tmpl_chips`` the pilot + preamble half-symbol levels / chips; ``schedule`` = (FIRST_SEGMENT_BITS,
    FINAL_ROUNDS, first grow segment, GROW_SETTLED_CHIPS, CONVERGED_CHIPS). Fine fit: ``xs``
    the windows (the primitive's, one per window; read directly when ``prim.decim > 1``),
    ``s2[i]`` / ``n_noise[i]`` frame i's noise variance per input sample and noise-reference
    length, ``fine`` = (FINE_BLOCKS_PER_CHIP, COLLISION_REL). None without the library;
    ValueError when the kernel refuses its input."""
    lib = _lib()
    if lib is None:
        return None
    c = c_array(prim.c, np.complex64)
    rows, ns, lo = (c_array(a, np.int64) for a in (prim.rows, prim.ns, prim.lo))
    limit = c_array(prim.limit, np.float64)
    sel = c_array(sel, np.int64)
    F = len(sel)
    kind = np.array([KIND_CODES[k] for k in kinds], dtype=np.int32)
    st = np.array(start, dtype=np.float64)
    bl = np.array(blf, dtype=np.float64)
    s2c = c_array(s2c, np.float64)
    if kind.shape != (F,) or st.shape != (F,) or bl.shape != (F,) or s2c.shape != (F,):
        raise ValueError("frames.run: one kind, start, BLF and noise variance per frame")
    q = c_array(q, np.float64)
    tlev = c_array(tmpl_levels, np.float64)
    tchips = c_array(tmpl_chips, np.float64)
    if len(q) != int(m) or len(tchips) != len(tlev) * int(m):
        raise ValueError("frames.run: one pattern value per chip of a half-symbol, m template chips per level")
    if len(xs) != len(rows):
        raise ValueError("frames.run: one window per row of the primitive")
    decim = max(int(prim.decim), 1)
    # keep every converted window alive until the call returns (the kernel reads them by address)
    wins = [c_array(x, np.complex64) for x in xs] if decim > 1 else []
    if any(x.ndim != 1 for x in wins):
        raise ValueError("frames.run: windows must be 1-D")
    addr = addresses(wins) if wins else None
    lens = np.array([len(x) for x in xs], dtype=np.int64)
    s2 = c_array(s2, np.float64)
    n_noise = c_array(n_noise, np.float64)
    if s2.shape != (F,) or n_noise.shape != (F,) or len(fine) != 2:
        raise ValueError("frames.run: one noise variance and noise length per frame, two fine-fit constants")
    params = np.array(list(schedule) + [max_epc_words] + list(fine), dtype=np.float64)
    nb = max_frame_bits(max_epc_words)
    outcome = np.empty(F, dtype=np.int32)
    n_total = np.zeros(F, dtype=np.int64)
    hd = np.zeros((F, 4), dtype=np.float64)
    eye = np.empty(F, dtype=np.float64)
    bits = np.zeros((F, nb), dtype=np.uint8)
    levels = np.zeros((F, 2 * nb), dtype=np.int8)
    fin = np.empty((F, 6), dtype=np.float64)          # fine h re, im, d re, im, rv1, ratio
    flags = np.zeros(F, dtype=np.int32)
    rc = lib.frames_run(ptr(c), len(c), ptr(rows), ptr(ns), ptr(lo), len(rows), decim, ptr(limit),
                        F, ptr(sel), ptr(kind), ptr(st), ptr(bl), float(rate), int(m), ptr(q), ptr(tchips),
                        ptr(tlev), len(tchips), ptr(s2c), ptr(params), nb, ptr(lens), ptr(addr), ptr(s2),
                        ptr(n_noise), ptr(outcome), ptr(n_total), ptr(hd), ptr(eye), ptr(bits), ptr(levels),
                        ptr(fin), ptr(flags))
    del wins
    if rc == -1:
        raise ValueError("frames.run: bad sizes, or a frame names no window of the primitive")
    if rc != 0:
        return None
    h = hd[:, 0] + 1j * hd[:, 1]
    d = hd[:, 2] + 1j * hd[:, 3]
    return FrameResults(outcome, n_total, st, bl, h, d, eye, bits, levels,
                        fin[:, 0] + 1j * fin[:, 1], fin[:, 2] + 1j * fin[:, 3], fin[:, 4], fin[:, 5],
                        (flags & _FIT_OK) != 0, (flags & _CRC_OK) != 0, (flags & _LEN_OK) != 0,
                        (flags & _COLLIDED) != 0, (flags & _FIR) != 0)
