"""Compiled ``dsp.gen2.reply._decode_candidate`` steps 3-4 (``src/candidate.c``): one
timing/BLF hypothesis decoded on a window (masked or not: a reply decoded through a reader
command with its carrier dips left out), the same schedule and formulas as the Python code
(sums sequential where numpy's are pairwise).

:func:`decode` returns a :class:`CandidateFrame` or None: without the library, and for the
paths the kernel leaves to the Python code (an XPC, a Read reply, a mask that is not 0/1).
"""

from typing import NamedTuple, Optional

import numpy as np

from . import VOIDP, c_array, c_double, c_int, c_int64, library, ptr
from .primitive import Window128

ABI = 3
KINDS = {"rn16": 0, "epc": 1, "rn16crc": 2}
OK, PYTHON, ERROR, TRUNCATED = 0, 1, -1, 2

_SIGNATURES = {
    "candidate_decode": (c_int, [VOIDP, VOIDP, c_int64, c_int64, c_double, VOIDP, VOIDP, VOIDP,
                                 VOIDP, c_int64, c_double, c_int64,
                                 c_int64, VOIDP, c_int64, VOIDP, c_int64, c_int64, c_double, c_double, c_int64,
                                 c_double, c_int64, c_int64, VOIDP, VOIDP, VOIDP, VOIDP]),
}


def _lib():
    return library("candidate", ABI, _SIGNATURES)


def available() -> bool:
    return _lib() is not None


class CandidateFrame(NamedTuple):
    """A decoded hypothesis: timing (``start`` input samples, ``blf`` Hz), the chip-level fit
    of the last refit (``h``, ``d`` per sample), ``eye`` (in noise std, from that fit),
    the sample-level fit (``fine_h``, ``fine_d``, ``fine_rv`` residual variance per input
    sample; None when the frame spans fewer than 4 blocks), ``bits`` (``n_total`` + 1: the
    payload incl. CRC and the dummy 1), ``levels`` (int8 half-symbol levels), ``n_total``,
    ``n_x`` (XPC words, 0), ``n_blocks`` (blocks of the sample-level fit). ``truncated``:
    the window ends inside the frame (``reply._truncated``): ``bits`` are the whole bits that
    fit (empty when none did; ``levels`` are then what the frame held), no fine fit."""
    start: float
    blf: float
    h: complex
    d: complex
    eye: float
    fine_h: Optional[complex]
    fine_d: Optional[complex]
    fine_rv: Optional[float]
    bits: np.ndarray
    levels: np.ndarray
    n_total: int
    n_x: int
    n_blocks: int
    truncated: bool


def decode(win: Window128, limit: float, x: np.ndarray, rate: float, kind: str, m: int, tmpl_chips: np.ndarray,
           tmpl_levels: np.ndarray, pre_last: int, start: float, blf: float, seg0: int, s2c: float,
           max_epc_words: int, masked=None) -> Optional[CandidateFrame]:
    """The candidate from the hypothesis (``start``, ``blf``) with first segment ``seg0``
    bits, on the window ``x`` (complex64 samples) whose primitive is ``win``; ``tmpl_chips`` /
    ``tmpl_levels`` the pilot + preamble, ``pre_last`` the preamble's last level. ``masked``:
    ``(mc, my, mask)`` of a masked window (``reply.Primitive``'s usable counts and the 0/1
    mask per sample of ``x``, uint8 or bool), else None."""
    lib = _lib()
    if lib is None or kind not in KINDS:
        return None
    x = c_array(x, np.complex64)
    mc = my = mk = None
    if masked is not None:
        mc, my, mk = masked
        if mk.dtype not in (np.uint8, np.bool_) or len(mk) < len(x):
            return None                         # fractional weights: the Python code
        mc, my = c_array(mc, np.float64), c_array(my, np.float64)
        mk = c_array(mk, np.uint8)
    tc = c_array(tmpl_chips, np.float64)
    tl = c_array(tmpl_levels, np.int8)
    cap = 16 + 32 + 16 * int(max_epc_words) + 16 + 1 if kind == "epc" else 33
    fo = np.empty(12)
    io = np.zeros(4, dtype=np.int64)
    bits = np.empty(cap, dtype=np.uint8)
    levels = np.empty(2 * cap, dtype=np.int8)
    rc = lib.candidate_decode(win.pc, win.py, win.n, win.decim, float(limit), ptr(mc), ptr(my), ptr(mk), ptr(x),
                              len(x), float(rate),
                              KINDS[kind], int(m), ptr(tc), len(tc), ptr(tl), len(tl), int(pre_last), float(start),
                              float(blf), int(seg0), float(s2c), int(max_epc_words), cap, ptr(fo), ptr(io),
                              ptr(bits), ptr(levels))
    if rc not in (OK, TRUNCATED):
        return None
    n_total, n_x, n_lv, n_blocks = (int(v) for v in io)
    n_bits = n_total if rc == TRUNCATED else n_lv // 2
    s, bl, hr, hi, dr, di, eye, fhr, fhi, fdr, fdi, frv = fo.tolist()
    fine = frv == frv                                  # not NaN: the sample-level fit ran
    return CandidateFrame(s, bl, complex(hr, hi), complex(dr, di), eye,
                          complex(fhr, fhi) if fine else None, complex(fdr, fdi) if fine else None,
                          frv if fine else None, bits[:n_bits].copy(), levels[:n_lv].copy(), n_total, n_x, n_blocks,
                          rc == TRUNCATED)

