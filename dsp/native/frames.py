"""Compiled frame pipeline of the batched reply decoder (``src/frames.c``), the numpy path's decisions.

:func:`run` takes the detected frames of one ``dsp.gen2.batch._fast`` call (its
``BatchPrimitive``, each frame's window index, reply kind, and the presence search's start and
BLF) and runs, frame by frame, what ``_fast`` / ``_fast_kind`` do with ``_Frames`` before
``_finish``: first channel fit, first segment decode, timing + channel refit; EPC: the PC
(frame length; XPC frames stop), its timing refit and the doubling segments; the whole-frame
Viterbi, the final rounds and the Miller chip-slip correction, and a converged frame's eye
(``_Frames.eye``). The fine fit, CRC, collision and keep rules (``_finish``) stay in numpy, on
the converged frames this returns.

Conventions: positions (``start``) are float64 input-sample indices from each window's first
sample, ``blf`` in Hz (chip length ``rate / (2 blf)`` samples), ``h``/``d`` complex128 with
chip integral ``= ell (d + h chip)``; bits index 0 is the first data bit after the preamble,
levels +1/-1 per half-symbol in time order.

Returns None (the caller runs the numpy code) when the library is unavailable or switched off.
"""

import ctypes
from typing import NamedTuple, Optional, Sequence

import numpy as np

from . import VOIDP, c_array, c_double, c_int, c_int64, library, ptr

ABI = 2

_SIGNATURES = {
    "frames_run": (c_int, [VOIDP, c_int64, VOIDP, VOIDP, VOIDP, c_int64, c_int64, VOIDP, c_int64, VOIDP, VOIDP,
                           VOIDP, VOIDP, c_double, c_int64, VOIDP, VOIDP, VOIDP, c_int64, VOIDP, VOIDP, c_int64,
                           VOIDP, VOIDP, VOIDP, VOIDP, VOIDP, VOIDP]),
}

#: per-frame outcome codes (``src/frames.c``)
CONVERGED, NOT_CONVERGED, SHORT, XPC = 0, 1, 2, 3
#: reply kind codes, in ``dsp.gen2.batch._KINDS`` order
KIND_CODES = {"rn16": 0, "epc": 1, "rn16crc": 2}


class FrameResults(NamedTuple):
    """Per frame: ``outcome`` (int32, the codes above), ``n_total`` (payload bits incl. CRC,
    int64; valid when decoded), final ``start``/``blf`` (float64), ``h``/``d`` (complex128),
    ``eye`` (float64, NaN unless converged),
    ``bits`` (F, max_bits) uint8 (the first ``n_total + 1``, the dummy 1 included, are the
    decision) and ``levels`` (F, 2 max_bits) int8."""
    outcome: np.ndarray
    n_total: np.ndarray
    start: np.ndarray
    blf: np.ndarray
    h: np.ndarray
    d: np.ndarray
    eye: np.ndarray
    bits: np.ndarray
    levels: np.ndarray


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
        schedule: Sequence[float], max_epc_words: int) -> Optional[FrameResults]:
    """Decode the frames (see the module docstring). ``prim``: the ``BatchPrimitive`` (its
    ``c``, ``rows``, ``ns``, ``lo``, ``decim``, ``limit``); ``sel[i]`` frame i's window,
    ``kinds[i]`` its kind, ``s2c[i]`` its chip-integral noise variance (per sample of chip
    length, for the eye); ``m`` chips per half-symbol, ``q`` the half-symbol chip pattern,
    ``tmpl_levels`` / ``tmpl_chips`` the pilot + preamble half-symbol levels / chips; ``schedule`` = (FIRST_SEGMENT_BITS,
    FINAL_ROUNDS, first grow segment, GROW_SETTLED_CHIPS, CONVERGED_CHIPS). None without the
    library; ValueError when the kernel refuses its input."""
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
    params = np.array(list(schedule) + [max_epc_words], dtype=np.float64)
    nb = max_frame_bits(max_epc_words)
    outcome = np.empty(F, dtype=np.int32)
    n_total = np.zeros(F, dtype=np.int64)
    hd = np.zeros((F, 4), dtype=np.float64)
    eye = np.empty(F, dtype=np.float64)
    bits = np.zeros((F, nb), dtype=np.uint8)
    levels = np.zeros((F, 2 * nb), dtype=np.int8)
    rc = lib.frames_run(ptr(c), len(c), ptr(rows), ptr(ns), ptr(lo), len(rows), max(int(prim.decim), 1), ptr(limit),
                        F, ptr(sel), ptr(kind), ptr(st), ptr(bl), float(rate), int(m), ptr(q), ptr(tchips),
                        ptr(tlev), len(tchips), ptr(s2c), ptr(params), nb, ptr(outcome), ptr(n_total), ptr(hd),
                        ptr(eye), ptr(bits), ptr(levels))
    if rc == -1:
        raise ValueError("frames.run: bad sizes, or a frame names no window of the primitive")
    if rc != 0:
        return None
    h = hd[:, 0] + 1j * hd[:, 1]
    d = hd[:, 2] + 1j * hd[:, 3]
    return FrameResults(outcome, n_total, st, bl, h, d, eye, bits, levels)
