"""Batched fast path of the Gen2 reply decoder: many reply windows decoded in one set of numpy calls.

Entry point: :func:`decode_replies`. It takes the windows of one reply kind (each
the carrier-removed IQ after a reader command, index 0 = the command's end, exactly what
:func:`dsp.gen2.reply.decode_reply` takes) and returns one :class:`~dsp.gen2.reply.ReplyDecode`
per window. The work is done with the window axis vectorized (loops run over search stages,
refit rounds and bits, never over samples; the per-window Python left is building the
result objects):

1. Presence search (:func:`batch_search`): the threshold is ``decode_reply``'s,
   ``ln(N_candidates / pfa)`` over its (BLF, start) grid, and the decision compares the
   exact template statistic at the located peak with it (so the false-alarm bound, and
   "noise is never decoded", are ``decode_reply``'s). The peak is located coarse to fine on a
   float32 cumulative sum of each window's search span: a coarse pass (every
   ``COARSE_BLF_STEPS``-th BLF, template centres every 1/3 chip, taps at the nearest sample:
   one strided slice per (BLF, edge)), local grids around the strongest distinct coarse
   peaks down to one sample and a quarter BLF step, then the exact (interpolated) statistic on
   a 3 x 3 grid (3 x 33 over +-2 BLF steps below ``EXACT_LOW_SPC`` samples per chip). Windows
   whose coarse peak stays below ``REFINE_FRACTION`` x threshold are
   "no_reply" at once.
2. Only the detected replies get a decoding primitive (:class:`BatchPrimitive`: complex64
   cumulative sums back to back, from a few chips before the reply to its longest possible
   end, boxcar-decimated by ``decode_reply``'s ``D`` when more than 24 samples per chip remain).
3. Decoding on the peak's hypothesis: channel fit on the template; for an EPC, Viterbi over
   the 16 PC bits (frame length), a batched early/late timing + BLF update
   (``reply._Frame.refine_timing``'s formula) and channel refit, then ``reply._Frame.grow``'s
   doubling segments (a frame leaves once its timing has settled); Viterbi over the whole
   frame, then up to ``FINAL_ROUNDS`` timing + channel refits, each frame stopping once a
   refit barely moves its timing or leaves its bits unchanged (``decode_reply``'s rule). A
   frame that has not converged goes to ``decode_reply``; a Miller frame locked one chip off
   (``reply._Frame.chip_slip``) is moved and decoded again as ``decode_reply`` does
   (:func:`_fix_chip_slip`). The chip integrals of one timing are shared by
   the channel refit, the Viterbi statistics and the eye. The Viterbi pass is
   :func:`dsp.gen2.viterbi.viterbi_decode_batch`. When the compiled kernel is built this whole
   step runs frame by frame in C (:func:`dsp.native.frames.run`, ``NATIVE_FRAMES``; the same
   schedule and decisions, the numpy ``_Frames`` code being the fallback and the reference).
4. The final least-squares fit of (h, d) on block means (:class:`_FineFit`:
   ``reply._sample_level_fit`` for all frames at once; its short-FIR residual only where an
   upper bound of it does not already clear the collision test), the collision test and the
   eye test are those of ``decode_reply`` (``reply._collided``, ``reply._eye_threshold``), so
   a record means the same whichever path produced it. CRC-16 and frame-length checks run on
   all frames at once (:func:`crc16_ok_rows`, :func:`epc_frame_bits_rows`). With the compiled
   frame pipeline these checks (fine fit, FIR residual, collision test, CRC, frame length) run
   in the same compiled pass (``NATIVE_FINISH``; :func:`_checks_numpy` is the fallback and the
   reference), and :func:`_finish` only applies the keep rules and builds the records.

A window's fast result is kept only when it is a *confident* frame: detected, complete,
converged, eye above its threshold (an RN16, which has no CRC: above twice it, the rule by
which ``decode_reply`` accepts its first candidate, or above 1.5 times it and as open as the
detection statistic predicts, ``RN16_EYE_FACTOR``), CRC-passing (EPC, RN16+CRC); flagged
collided, it is kept as a collided result without payload (``decode_reply``'s rule): an RN16
with an eye above twice its threshold (``COLLIDED_RN16_RETRY``), an EPC or RN16+CRC only with
a clearly open eye (``COLLIDED_EYE``, ``COLLIDED_EYE_REL``: a frame decoded at a wrong timing
looks collided too). Every other detected window (eye test failed, CRC failure, XPC present, truncated
frame, not converged, masked windows) is decoded again by ``decode_reply``. A window whose
statistic stays below the threshold gets "no_reply" (same threshold as ``decode_reply``).

Positions are fractional input-sample indices from each window's first sample.
"""

from typing import List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from . import tag_encoding as te
from ..indexing import ix
from .channel_fit import LN2
from .reply import (COLLISION_REL, SAMPLES_PER_CHIP_TARGET, LinkParams, NoiseStats, ReplyDecode, _edge_weights,
                    _eye_threshold, _hex, blf_step, template, FINE_BLOCKS_PER_CHIP, decode_reply, noise_stats,
                    t1_search_range_s)
from .viterbi import viterbi_decode_batch
from ..native import finefit as native_finefit
from ..native import frames as native_frames
from ..native import noise as native_noise
from ..native import primitive as native_primitive
from ..native import search as native_search

#: gathered points per coarse-search pass (several windows at once; temporaries stay in cache)
COARSE_POINTS_MAX = 60000
#: coarse search: template centres per chip (the centre step D = chip // this, input samples)
COARSE_STEPS_PER_CHIP = 3.0
#: coarse search: BLF step in steps of decode_reply's BLF grid (the 12-chip FM0 template's
#: statistic falls by about 15 % at 4 % BLF error: the coarse pass only has to find the ridge)
COARSE_BLF_STEPS = 4
#: the search's exact stage: centre offsets (input samples) x BLF offsets (BLF steps); with
#: fewer than EXACT_LOW_SPC samples per chip the local stages' taps, rounded to whole samples,
#: leave the BLF unresolved by about 0.5 / (half the template x the chip length) (FM0 at
#: 400 kS/s: 1.7 %, and the stages' ties drift it further), so the exact stage spans +-2
#: steps there (FM0 at 400 kS/s, 15 dB: BLF error max 5.6 -> 2.6 %, 36 -> 40 of 40 EPCs kept
#: by the batch)
EXACT_DTS = (-0.5, 0.0, 0.5)
EXACT_DRS = (-0.125, 0.0, 0.125)
EXACT_LOW_SPC = 8.0
EXACT_DRS_LOW = tuple(k / 8.0 for k in range(-16, 17))
#: windows whose coarse peak reaches this fraction of the threshold are refined to the exact
#: peak, per encoding: the coarse statistic loses to the centre (up to D/2 off), the BLF (up to
#: half a coarse step off) and the nearest-sample taps; measured coarse/exact >= 0.58 for FM0
#: and >= 0.47 for Miller (whose subcarrier makes every chip boundary an edge) from 4 to 15 dB
REFINE_FRACTION = {"FM0": 0.5, "M2": 0.4, "M4": 0.4, "M8": 0.4}
#: chips of margin the decoding primitive covers before a detected reply (and after an RN16)
PRIM_GUARD_CHIPS = 4.0
#: distinct coarse peaks per window refined to their exact peak (the strongest exact one is kept)
COARSE_PEAKS = 3
#: a frame flagged collided is returned as such (no payload) only when its eye exceeds this
#: many times its threshold (a misaligned frame looks collided too, with a lower eye)
COLLIDED_EYE = 3.0
#: ... or exceeds this fraction of the eye the detection statistic predicts (aligned frames
#: reach about 1; one decoded a third of a chip off about 0.6)
COLLIDED_EYE_REL = 0.9
#: an RN16 frame flagged collided is kept as collided whatever its eye when False: retrying
#: decode_reply's other candidates turned 0-2 of 2000 two-tag RN16 windows into a single read
#: and changed none of 2000 single-tag windows at 3-12 dB, for 15 % more CPU on the two-tag set
#: (30 % before decode_reply's candidate was compiled; benchmarks/gen2_collided_rn16.py). Kept
#: to RN16 frames whose eye passes twice the threshold: a wider rule (once it passes the
#: threshold) lost 17 + 4 right RN16s of those 2000 + 2000. EPC and RN16+CRC frames keep the
#: retry (a CRC-passing frame is worth it, and such collisions are rare)
COLLIDED_RN16_RETRY = False
#: an RN16 has no CRC: its frame is kept when the eye exceeds this many times its threshold
#: (the rule by which decode_reply accepts its first candidate), a collided RN16 frame (kept as
#: collided, no payload) only then ...
RN16_EYE_CLEAR = 2.0
#: ... or when the eye exceeds RN16_EYE_FACTOR times the threshold *and* RN16_EYE_REL times the
#: eye the detection statistic predicts for a frame aligned with the template (a frame decoded
#: off the reply's timing falls short of it). Any other RN16 goes to decode_reply, which decodes
#: every candidate and keeps the best (~0.7 ms a window). On 3000-4000 windows per set
#: (benchmarks/gen2_rn16_eye.py) 1.5 / 0.95 decodes as many RN16s right as the twice-the-
#: threshold rule alone at 6-10 dB and in two-tag slots, and retries 52 % fewer windows at
#: 8 dB (57 % at 9 dB, 32 % in two-tag slots); 1.5 without the second test lost 3-5 per 3000
#: at 8-10 dB
RN16_EYE_FACTOR = 1.5
RN16_EYE_REL = 0.95
#: bits decoded before the first timing refit (``decode_reply``'s shortest first segment)
FIRST_SEGMENT_BITS = 8
#: whole-frame timing + channel refits (each followed by a Viterbi pass unless converged)
#: after the first whole-frame decode
FINAL_ROUNDS = 3
#: an EPC frame whose refit moves its timing by less than this (chips, over the bits still
#: to decode) is decoded whole at once (``reply._Frame.grow`` uses 0.03; the final rounds
#: refit the whole frame afterwards, so a tenth of a chip of residual drift costs nothing)
GROW_SETTLED_CHIPS = 0.1
#: a refit that moves a frame's timing by less than this (chips, over the frame) leaves its
#: bits standing (converged without another Viterbi pass); a frame that has not converged
#: after FINAL_ROUNDS refits (timing still moving and bits still changing) goes to decode_reply
CONVERGED_CHIPS = 0.02
#: primitive evaluations: points per pass (the float64/int64 temporaries of ~25k points stay
#: in L2; measured 11.6 ns per point in passes of 26k points, 13.0 in one pass of 96k)
VALUE_POINTS_MAX = 24576
#: EPC frames: the first segment of reply._Frame.grow's doubling schedule (bits)
GROW_FIRST_SEGMENT = 32
#: run the frame pipeline (first refit .. chip slip) in the compiled kernel when it is built
#: (dsp.native.frames; False: the numpy _Frames path, the reference it reproduces)
NATIVE_FRAMES = True
#: with NATIVE_FRAMES, take _finish's checks (CRC, frame length, fine fit, collision test) from
#: the same compiled pass (False: _finish computes them in numpy, the reference)
NATIVE_FINISH = True
#: noise statistics: records measured per pass (temporaries of 64 x ~330 complex stay in
#: cache: 15 us per record instead of 23 us for 240 at once)
NOISE_ROWS_MAX = 64


def window_limits(xs: Sequence[np.ndarray], decim: int) -> np.ndarray:
    """Each window's usable length (``reply.Primitive.limit``): its length rounded down to ``decim``."""
    d = max(int(decim), 1)
    return np.array([(len(x) // d) * d for x in xs], dtype=np.float64)


class BatchPrimitive:
    """Integrals of several windows between fractional sample positions.

    ``xs``: list of 1-D complex arrays (input rate); ``decim``: boxcar decimation; ``lo``,
    ``hi`` (optional, per window, input samples): the span each row covers (default the whole
    window; ``lo`` is rounded down to a multiple of ``decim``, ``lo == hi`` leaves a row empty).
    ``value(u)`` takes positions of shape (W, ...) (row w for window w) and returns the sum of
    window w over [lo, u) samples, exact at multiples of ``decim``, linear in between, clipped
    to the covered span (so it is the integral from 0 up to a constant per row, which every
    chip integral and zero-sum correlation cancels; positions outside [lo, hi] are clipped).
    ``limit[w]`` is the window's usable length (``reply.Primitive.limit``). The rows are stored
    back to back in one complex64 cumulative sum (each restarting at 0, so its rounding error
    grows with the row's own length): row w starts at flat index ``rows[w]`` and holds
    ``ns[w] + 1`` entries.
    """

    def __init__(self, xs: Sequence[np.ndarray], decim: int, lo: Optional[np.ndarray] = None,
                 hi: Optional[np.ndarray] = None):
        d = max(int(decim), 1)
        W = len(xs)
        self.decim = d
        self.limit = window_limits(xs, d)
        lens = np.array([len(x) for x in xs], dtype=np.int64)
        lo = np.zeros(W, dtype=np.int64) if lo is None else (np.clip(np.asarray(lo, dtype=np.int64), 0, lens) // d) * d
        hi = lens if hi is None else np.clip(np.asarray(hi, dtype=np.int64), lo, lens)
        ns = (hi - lo) // d
        self.lo = lo
        self.ns = ns
        self.rows = np.concatenate(([0], np.cumsum(ns + 1)[:-1])).astype(np.int64) if W else ns
        self.c = np.zeros(int((ns + 1).sum()) + 1, dtype=np.complex64)
        if native_primitive.build(xs, d, lo, ns, self.rows, self.c):
            return
        for w, x in enumerate(xs):
            n = int(ns[w])
            if n == 0:
                continue
            r = int(self.rows[w])
            i0 = int(lo[w])
            yw = x[i0:i0 + n] if d == 1 else np.asarray(x[i0:i0 + n * d], dtype=np.complex64).reshape(n, d).sum(axis=1)
            np.cumsum(yw, out=self.c[r + 1:r + n + 1])

    def value(self, u: np.ndarray, rows: Optional[np.ndarray] = None) -> np.ndarray:
        """Primitive at positions ``u`` (W', ...) of the windows ``rows`` (default all), complex64
        (``VALUE_POINTS_MAX`` points at a time: the temporaries stay in cache)."""
        out = native_primitive.value(self.c, self.rows, self.ns, self.lo, self.decim, u, rows)
        if out is not None:
            return out
        u = np.asarray(u)
        W = u.shape[0]
        if u.size <= VALUE_POINTS_MAX or W < 2:
            return self._value(u, rows)
        step = max(1, VALUE_POINTS_MAX // max(u.size // W, 1))
        rr = np.arange(W) if rows is None else np.asarray(rows)
        out = np.empty(u.shape, dtype=np.complex64)
        for k in range(0, W, step):
            out[k:k + step] = self._value(u[k:k + step], rr[k:k + step])
        return out

    def _value(self, u: np.ndarray, rows: Optional[np.ndarray]) -> np.ndarray:
        r = self.rows if rows is None else self.rows[rows]
        n = self.ns if rows is None else self.ns[rows]
        lo = self.lo if rows is None else self.lo[rows]
        shape = (-1,) + (1,) * (np.ndim(u) - 1)
        if self.decim > 1:
            v = np.subtract(u, lo.astype(np.float64).reshape(shape))
            v /= self.decim
            np.minimum(v, n.astype(np.float64).reshape(shape), out=v)
            np.maximum(v, 0.0, out=v)
            v += r.reshape(shape)      # row offsets (exact: integers < 2^52)
        else:
            # u - lo + r in one rounding (u - lo is exact), clipped to the row's span [r, r + n]
            v = np.add(u, (r - lo).astype(np.float64).reshape(shape))
            np.minimum(v, (r + n).astype(np.float64).reshape(shape), out=v)
            np.maximum(v, r.astype(np.float64).reshape(shape), out=v)
        i = v.astype(np.intp)          # take() needs the platform's index type (int32 on 32-bit ARM)
        v -= i
        c0 = self.c.take(ix(i))
        out = self.c[1:].take(ix(i))   # at a row's end v - i = 0, so the next row's entry drops out
        out -= c0
        out *= v.astype(np.float32)
        out += c0
        return out

    def edge_values(self, start: np.ndarray, ell: np.ndarray, k0: int, k: int,
                    rows: Optional[np.ndarray] = None) -> np.ndarray:
        """(W', k + 1) primitive at the chip edges ``start[w] + ell[w] j``, j = k0 .. k0+k."""
        edges = start[:, None] + ell[:, None] * (k0 + np.arange(k + 1))[None, :]
        return self.value(edges, rows)

    def chip_integrals(self, start: np.ndarray, ell: np.ndarray, k0: int, k: int,
                       rows: Optional[np.ndarray] = None) -> np.ndarray:
        """(W', k) integrals over chips k0 .. k0+k-1 of length ``ell[w]`` from ``start[w]``."""
        return np.diff(self.edge_values(start, ell, k0, k, rows), axis=1)


# --------------------------------------------------------------------------- noise
def _median_rows(a: np.ndarray, overwrite: bool = False) -> np.ndarray:
    """Row medians (``np.median(a, axis=1)``'s values, as ``channel_fit._median``) through one
    single-index partition: for an even length n the upper middle ``p[:, n // 2]`` after
    partitioning there, and the lower middle as the max of the part below it (the same order
    statistic a second partition index would give). ``overwrite``: partition ``a`` in place
    (a temporary of the caller's)."""
    n = a.shape[1]
    k = n // 2
    if overwrite:
        a.partition(k, axis=1)
        p = a
    else:
        p = np.partition(a, k, axis=1)
    if n % 2:
        return p[:, k]
    return 0.5 * (p[:, :k].max(axis=1).astype(np.float64) + p[:, k].astype(np.float64))


def _robust_var_rows(x: np.ndarray) -> np.ndarray:
    """``channel_fit.robust_noise_var`` of every row of ``x`` (rows of >= 8 samples)."""
    W = x.shape[0]
    # real and imaginary medians through one partition of a fresh (2 W, n) array
    ri = np.concatenate((x.real, x.imag))
    m = _median_rows(ri, overwrite=True).astype(np.float64)
    # a Python complex scalar (as in robust_noise_var) keeps x's precision: cast to it
    med = (m[:W] + 1j * m[W:]).astype(x.dtype)
    d = x - med[:, None]
    p = d.real * d.real
    p += d.imag * d.imag
    return _median_rows(p, overwrite=True).astype(np.float64) / LN2


def _robust_var_ri(ri: np.ndarray) -> np.ndarray:
    """``_robust_var_rows`` of the complex rows whose real parts are the first half of the
    real (2 W, n) array ``ri`` and whose imaginary parts the second half (float64: the
    complex arithmetic is componentwise, so the same values without complex temporaries)."""
    W = ri.shape[0] // 2
    m = _median_rows(ri)
    dr = ri[:W] - m[:W, None]
    di = ri[W:] - m[W:, None]
    dr *= dr
    di *= di
    dr += di
    return _median_rows(dr, overwrite=True) / LN2


def noise_stats_rows(x: np.ndarray, ell0s) -> Tuple[np.ndarray, np.ndarray]:
    """(var, block_var) arrays of ``reply.noise_stats(row, ell0)`` for every row of the 2-D
    array ``x`` (equal-length noise records, >= 16 samples each; ``ell0s`` one chip length for
    all or one per row), the same values; rows of one ``floor(ell0)`` share one set of numpy
    calls (no per-row Python). The block sums come from one cumulative sum of the centred
    records (complex128 as ``channel_fit.block_sum_noise_var``), held as real and imaginary
    halves of one float64 array. Done ``NOISE_ROWS_MAX`` rows at a time (row-wise results; the
    temporaries stay in cache)."""
    got = native_noise.noise_stats_rows(x, ell0s)
    if got is not None:
        return got
    x = np.asarray(x)
    R, n = x.shape
    ell = np.broadcast_to(np.asarray(ell0s, dtype=np.float64), (R,))
    if R > NOISE_ROWS_MAX:
        parts = [noise_stats_rows(x[i:i + NOISE_ROWS_MAX], ell[i:i + NOISE_ROWS_MAX])
                 for i in range(0, R, NOISE_ROWS_MAX)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    var = _robust_var_rows(x)
    bv = np.full(R, np.nan)
    L0s = np.floor(ell).astype(np.int64)
    todo = [int(v) for v in sorted(set(L0s.tolist())) if v >= 1 and n >= 4 * (v + 1)]
    if todo:
        xc = x.astype(np.complex128)
        mean = xc.mean(axis=1, keepdims=True)          # complex pairwise sum, as x.mean()
        cs = np.zeros((2 * R, n + 1))
        np.cumsum(xc.real - mean.real, axis=1, out=cs[:R, 1:])
        np.cumsum(xc.imag - mean.imag, axis=1, out=cs[R:, 1:])
        for L0 in todo:
            rows = np.nonzero(L0s == L0)[0]
            c = cs if rows.size == R else cs[np.concatenate((rows, rows + R))]
            v0 = _robust_var_ri(c[:, L0:] - c[:, :-L0])
            v1 = _robust_var_ri(c[:, L0 + 1:] - c[:, :-(L0 + 1)])
            w = ell[rows] - L0
            bv[rows] = (1 - w) * v0 + w * v1
    return var, bv


def noise_stats_batch(gaps, ell0s) -> List[NoiseStats]:
    """``reply.noise_stats(gap, ell0)`` of many noise records at once, the same values.

    ``gaps``: a 2-D array (one record per row: :func:`noise_stats_rows` without per-row
    Python) or a sequence of 1-D records (those of equal length stacked and measured together).
    ``ell0s``: one chip length (samples) per record."""
    if isinstance(gaps, np.ndarray) and gaps.ndim == 2:
        R, n = gaps.shape
        if n < 16:
            return [noise_stats(g, e) for g, e in zip(gaps, ell0s)]
        ell = np.asarray(ell0s, dtype=np.float64).reshape(-1)
        ell = np.broadcast_to(ell, (R,))
        var, bv = noise_stats_rows(gaps, ell)
        return [NoiseStats(v, b, e, n) for v, b, e in zip(var.tolist(), bv.tolist(), ell.tolist())]
    out: List[Optional[NoiseStats]] = [None] * len(gaps)
    keys = {}
    for j, g in enumerate(gaps):
        if len(g) < 16:
            out[j] = noise_stats(g, ell0s[j])
        else:
            keys.setdefault(len(g), []).append(j)
    for n, idx in keys.items():
        ell = [float(ell0s[j]) for j in idx]
        var, bv = noise_stats_rows(np.stack([np.asarray(gaps[j]) for j in idx]), ell)
        for j, v, b, e in zip(idx, var.tolist(), bv.tolist(), ell):
            out[j] = NoiseStats(v, b, e, n)
    return out


# --------------------------------------------------------------------------- search
def _stack_segments(xs: Sequence[np.ndarray], a: np.ndarray, length: int) -> np.ndarray:
    """(W, length) complex64: ``xs[w][a[w] : a[w] + length]``, zeros outside the window."""
    out = np.zeros((len(xs), length), dtype=np.complex64)
    for w, (x, lo) in enumerate(zip(xs, np.asarray(a).tolist())):
        i0 = lo if lo > 0 else 0
        i1 = min(lo + length, len(x))
        if i1 > i0:
            out[w, i0 - lo:i1 - lo] = x[i0:i1]
    return out


def batch_search(limit: np.ndarray, xs: Sequence[np.ndarray], rate: float, link: LinkParams,
                 blf_nom: np.ndarray, u_lo: np.ndarray, u_hi: np.ndarray, s2c: np.ndarray, pfa: float,
                 blf_range: float):
    """Presence search of every window: returns (threshold, best, start, blf, status) arrays.

    ``limit``: each window's usable length (:func:`window_limits`); ``link`` gives the encoding
    and TRext (shared); ``blf_nom``, ``u_lo``, ``u_hi`` (per window) the nominal BLF and the
    reply-start search range in samples. The threshold is
    ``decode_reply``'s, ``ln(N / pfa)`` with N the candidates of its (BLF, start) grid
    (BLF step ``min(0.02, 0.25 / template chips)`` over +-``blf_range``, start step 1/6 chip,
    starts whose template fits the window), and the decision compares the *exact* template
    statistic (the one ``decode_reply`` uses: integrals of the input linearly interpolated
    between samples) at the located peak with it, so the false-alarm bound is ``decode_reply``'s. The peak is
    located coarse to fine, every stage vectorized over the windows (:func:`_locate`):

    1. coarse: every ``COARSE_BLF_STEPS``-th BLF of that grid, template centres every ``D`` input samples
       (``COARSE_STEPS_PER_CHIP`` per chip) on the input-rate float32 cumulative sum, edge
       taps rounded to the nearest sample (so each (BLF, edge) is one strided slice over the
       centres);
    2. local grids around each of the ``COARSE_PEAKS`` strongest distinct coarse peaks (those
       at least half the strongest) on the same cumulative sum (taps rounded to the nearest
       sample), each spanning +-1 step of the previous grid, down to one sample and a quarter
       BLF step;
    3. the exact statistic (float32 cumulative sum, interpolated between samples) on a 3 x 3
       grid (+-0.5 sample, +-1/8 BLF step; +-2 steps in 1/8 steps below ``EXACT_LOW_SPC``
       samples per chip, ``EXACT_DRS_LOW``) around each; the window keeps its strongest.

    Windows whose coarse peak stays below ``REFINE_FRACTION`` x threshold are not refined
    (``best`` is then the coarse peak). ``status`` per window: 0 = no reply (``decode_reply``'s
    "no_reply"), 1 = detected (peak at ``start``/``blf`` with exact statistic ``best`` >=
    ``threshold``), 2 = no start fits in the window ("truncated").
    """
    W = len(limit)
    _, chips, _ = template(link)
    c = chips - chips.mean()
    kt = len(c)
    ec = float((c * c).sum())
    idx, w = _edge_weights(c)
    ell0 = rate / (2.0 * blf_nom)                                     # (W,)
    step_f = blf_step(kt)
    nf = int(np.ceil(blf_range / step_f))
    rels = np.arange(-nf, nf + 1) * step_f
    F = len(rels)
    # decode_reply's grid, for the candidate count (the threshold) only
    step_t = ell0 / 6.0
    nt = np.floor((u_hi - u_lo) / step_t + 0.5).astype(np.int64) + 1
    nt = np.where(u_hi >= u_lo, np.maximum(nt, 0), 0)
    ell_min = rate / (2.0 * blf_nom * (1.0 + rels[-1]))
    # starts u_lo + j step_t, j < nt, fit when u + kt ell_min <= limit
    j_fit = np.floor((limit - kt * ell_min - u_lo) / step_t).astype(np.int64) + 1
    n_valid = np.clip(np.minimum(nt, j_fit), 0, None)
    status = np.where(n_valid > 0, 0, 2)
    threshold = np.where(n_valid > 0, np.log(np.maximum(F * n_valid, 1) / pfa), np.inf)
    best = np.full(W, np.nan)
    start = np.full(W, np.nan)
    blf = np.full(W, np.nan)
    rows = np.nonzero(n_valid > 0)[0]
    if rows.size == 0:
        return threshold, best, start, blf, status
    top, st, bl = _locate([xs[j] for j in rows], rate, blf_nom[rows], u_lo[rows],
                          np.minimum(u_hi[rows], limit[rows] - kt * ell_min[rows]),
                          s2c[rows], idx, w, kt, ec, rels, step_f, threshold[rows], link.encoding)
    best[rows] = np.where(np.isfinite(top[:, 1]), top[:, 1], top[:, 0])
    start[rows] = st
    blf[rows] = bl
    thr = threshold[rows]
    status[rows] = np.where(top[:, 1] >= thr, 1, 0)
    return threshold, best, start, blf, status


def _locate(xs, rate, blf_nom, u_lo, u_hi, s2c, idx, w, kt, ec, rels, step_f, threshold, enc):
    """Coarse-to-fine peak of the template statistic per window (see :func:`batch_search`).

    Returns (top (W, 2): coarse peak and exact peak (NaN where not refined), start, blf).
    Positions are template *centres* during the search (a BLF change then moves the edges
    symmetrically about the centre); starts are centres minus half the template."""
    W = len(xs)
    half = kt / 2.0
    rel_e = idx - half                                               # edge offsets from the centre, chips
    wc = w.astype(np.complex64)
    ell_ref = float(np.mean(rate / (2.0 * blf_nom)))
    D = max(int(ell_ref // COARSE_STEPS_PER_CHIP), 1)
    ells_ref = rate / (2.0 * float(np.mean(blf_nom)) * (1.0 + rels))  # (F,)
    # stacked search segments (input rate): centre j (decimated) at segment sample (H + j) D
    H = int(np.ceil(ells_ref.max() * half / D)) + 2
    c_lo = u_lo + half * ells_ref.min()                              # earliest centre per window
    span = float(np.max(u_hi - u_lo)) + half * (ells_ref.max() - ells_ref.min())
    Tc = int(np.ceil(span / D)) + 2
    a = np.floor(c_lo).astype(np.int64) - H * D                       # segment start per window
    L = (Tc + 2 * H + 1) * D
    cs = COARSE_BLF_STEPS
    fsel = np.arange(((len(rels) - 1) % cs) // 2, len(rels), cs)
    # taps at the nearest input sample, centres every D samples: (BLF, edge) -> one strided slice
    k_fe = np.rint(ells_ref[fsel, None] * rel_e[None, :]).astype(np.int64) + H * D   # (Fc, E)
    K = COARSE_PEAKS
    # distinct peaks: more than one coarse BLF step (the template's statistic is nearly flat
    # over a few BLF steps: one ridge, not two replies) or about a chip of centres apart
    sup_f, sup_t = 1, max(1, int(np.ceil(ell_ref / D)))
    # local grids: each stage spans +-1 step of the previous one (the coarse peak may sit one
    # coarse BLF step off along the ridge), 5 BLFs at half that step, down to one sample and
    # step_f / 4
    half5 = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    stp = max(1, int(np.ceil(D / 4.0)))
    stages = [(np.arange(-D, D + 1, stp), step_f * cs * half5)]
    fstep = cs / 2.0
    while stp > 1 or fstep > 0.25:
        nxt = max(1, int(np.ceil(stp / 4.0)))
        stages.append((np.arange(-stp, stp + 1, nxt), step_f * fstep * half5))
        stp, fstep = nxt, fstep / 2.0
    exact_drs = EXACT_DRS_LOW if ell_ref < EXACT_LOW_SPC else EXACT_DRS
    got = native_search.locate(xs, a, L, D, H, Tc, u_lo, u_hi, s2c, blf_nom, REFINE_FRACTION[enc] * threshold,
                               rate, half, ec, rel_e, w, k_fe, ells_ref[fsel], rels[fsel], K, sup_f, sup_t,
                               stages, step_f, exact_drs, EXACT_DTS)
    if got is not None:
        return got
    seg = _stack_segments(xs, a, L)
    c1 = np.zeros((W, L + 1), dtype=np.complex64)
    np.cumsum(seg, axis=1, out=c1[:, 1:])
    # ---- 1. coarse: every COARSE_BLF_STEPS-th BLF (centred on the nominal), centres every D
    # samples, nearest taps
    view = sliding_window_view(c1, (Tc - 1) * D + 1, axis=1)[:, :, ::D]           # (W, ., Tc)
    ctop = np.full((W, K), -np.inf)
    fbest = np.zeros((W, K), dtype=np.int64)
    jbest = np.zeros((W, K), dtype=np.int64)
    step_w = max(1, COARSE_POINTS_MAX // max(len(fsel) * len(idx) * Tc, 1))
    ell_c = ells_ref[fsel]
    centre = a[:, None] + (H + np.arange(Tc))[None, :] * D            # (W, Tc) segment centres, samples
    for w0 in range(0, W, step_w):
        sl = slice(w0, w0 + step_w)
        g = view[sl][:, k_fe.ravel(), :].reshape(-1, len(fsel), len(idx), Tc)
        corr = np.matmul(wc, g)                                       # (w, Fc, Tc)
        s = (corr.real ** 2 + corr.imag ** 2) / (ec * s2c[sl, None, None] * ell_c[None, :, None])
        st0 = centre[sl, None, :] - half * ell_c[None, :, None]       # starts of those centres
        ok = (st0 >= u_lo[sl, None, None] - D / 2.0) & (st0 <= u_hi[sl, None, None] + D / 2.0)
        s = np.where(ok, s, -np.inf)
        nw = s.shape[0]
        ar = np.arange(nw)
        for q in range(K):
            k = np.argmax(s.reshape(nw, -1), axis=1)
            fi, ti = np.divmod(k, Tc)
            ctop[sl, q] = s.reshape(nw, -1)[ar, k]
            fbest[sl, q], jbest[sl, q] = fi, ti
            if q + 1 < K:
                fm = np.abs(np.arange(len(fsel))[None, :] - fi[:, None]) <= sup_f             # (nw, Fc)
                tm = np.abs(np.arange(Tc)[None, :] - ti[:, None]) <= sup_t                      # (nw, Tc)
                s[fm[:, :, None] & tm[:, None, :]] = -np.inf
    top = np.full((W, 2), np.nan)
    top[:, 0] = ctop[:, 0]
    start = np.full(W, np.nan)
    blf = np.full(W, np.nan)
    # every coarse peak of a refined window that is at least half its strongest is refined
    # (a candidate row per peak; the window keeps its best exact peak)
    cand = (ctop >= REFINE_FRACTION[enc] * threshold[:, None]) & (ctop >= 0.5 * ctop[:, :1])
    ref, qk = np.nonzero(cand)
    if ref.size == 0:
        return top, start, blf
    # ---- 2. local grids, input-rate cumulative sum, nearest taps
    ctr = (H + jbest[ref, qk]) * D                                    # centre, segment samples (integer)
    rel = rels[fsel[fbest[ref, qk]]]
    flat = c1.reshape(-1)
    base = ref * (L + 1)
    bn = blf_nom[ref]
    for dts, drs in stages:
        rr = rel[:, None] + drs[None, :]                              # (R, nf)
        el = rate / (2.0 * bn[:, None] * (1.0 + rr))                  # (R, nf)
        off = np.rint(el[:, :, None] * rel_e[None, None, :]).astype(np.int64)          # (R, nf, E)
        pos = ctr[:, None, None, None] + dts[None, None, :, None] + off[:, :, None, :]  # (R, nf, nt, E)
        np.clip(pos, 0, L, out=pos)
        corr = np.matmul(flat[base[:, None, None, None] + pos], wc)                     # (R, nf, nt)
        s = (corr.real ** 2 + corr.imag ** 2) / (ec * s2c[ref, None, None] * el[:, :, None])
        s = s.reshape(len(ref), -1)
        k = np.argmax(s, axis=1)
        fa, tb = np.divmod(k, len(dts))
        rel = rr[np.arange(len(ref)), fa]
        ctr = ctr + dts[tb]
    # ---- 3. exact statistic (complex128, interpolated) on the EXACT_DTS x exact_drs grid
    dts = np.array(EXACT_DTS)
    drs = step_f * np.array(exact_drs)
    rr = rel[:, None] + drs[None, :]
    bl3 = bn[:, None] * (1.0 + rr)
    el = rate / (2.0 * bl3)
    cpos = (a[ref] + ctr).astype(np.float64)[:, None] + dts[None, :]                    # (R, 3) centres
    u = cpos[:, None, :, None] + el[:, :, None, None] * rel_e[None, None, None, :]       # (R, 3f, 3t, E)
    v = u - a[ref].astype(np.float64)[:, None, None, None]                               # segment samples
    np.clip(v, 0.0, float(L), out=v)
    i = np.minimum(v.astype(np.intp), L - 1)                 # take() needs the platform's index type
    v -= i
    i += base.astype(np.intp)[:, None, None, None]
    c0 = flat.take(ix(i))
    pv = (flat.take(ix(i + 1)) - c0) * v.astype(np.float32) + c0
    corr = np.einsum("...e,e->...", pv.astype(np.complex128), w.astype(np.complex128))
    s = (corr.real ** 2 + corr.imag ** 2) / (ec * s2c[ref, None, None] * el[:, :, None])
    s = s.reshape(len(ref), -1)
    k = np.argmax(s, axis=1)
    fa, tb = np.divmod(k, len(dts))
    R = np.arange(len(ref))
    sk = s[R, k]
    # best candidate per window: sort candidate rows by (window, exact statistic)
    order = np.lexsort((-sk, ref))
    first = order[np.r_[True, ref[order][1:] != ref[order][:-1]]]
    wr = ref[first]
    top[wr, 1] = sk[first]
    blf[wr] = bl3[first, fa[first]]
    start[wr] = cpos[first, tb[first]] - half * el[first, fa[first]]
    return top, start, blf


# --------------------------------------------------------------------------- frames
class _Frames:
    """Decoding state of one hypothesis per window (vectorized ``reply._Frame``)."""

    def __init__(self, prim: BatchPrimitive, rows: np.ndarray, link: LinkParams, rate: float,
                 start: np.ndarray, blf: np.ndarray, s2c: np.ndarray):
        self.prim = prim
        self.rows = rows
        self.rate = float(rate)
        self.enc = link.encoding
        self.m = te.miller_m(link.encoding)
        self.q = te.half_symbol_pattern(link.encoding).astype(np.float64)
        self.start = start.astype(np.float64).copy()
        self.blf = blf.astype(np.float64).copy()
        self.tmpl_levels, self.tmpl_chips, self.n_pilot_chips = template(link)
        self.kt = len(self.tmpl_chips)
        self.s2c = s2c
        W = len(rows)
        self.levels = np.zeros((W, 0), dtype=np.int8)
        self.bits = np.zeros((W, 0), dtype=np.uint8)
        self.h = np.zeros(W, dtype=np.complex128)
        self.d = np.zeros(W, dtype=np.complex128)
        self._e = None           # primitive at the chip edges of the timing self._zkey (see chip_z)
        self._z = None           # chip integrals (differences of self._e)
        self._zkey = None
        self._chips = None       # chips_all() of the current levels

    def subset(self, keep: np.ndarray) -> "_Frames":
        f = object.__new__(_Frames)
        f.__dict__.update(self.__dict__)
        for name in ("rows", "start", "blf", "s2c", "levels", "bits", "h", "d"):
            setattr(f, name, getattr(self, name)[keep])
        if self._z is not None:
            f._e = self._e[keep]
            f._z = self._z[keep]
            f._zkey = (self._zkey[0][keep], self._zkey[1][keep])
        if self._chips is not None:
            f._chips = self._chips[keep]
        return f

    def put_timing(self, idx: np.ndarray, f: "_Frames") -> None:
        """Copy the timing and channel of ``f`` (a subset) into frames ``idx`` (with its chip
        integrals: the rows of both caches, over the chips both hold)."""
        for name in ("start", "blf", "h", "d"):
            getattr(self, name)[idx] = getattr(f, name)
        if self._z is None or f._z is None:
            self._e = self._z = self._zkey = None
            return
        n = min(self._z.shape[1], f._z.shape[1])
        e, z = self._e[:, :n + 1].copy(), self._z[:, :n].copy()
        e[idx], z[idx] = f._e[:, :n + 1], f._z[:, :n]
        k0, k1 = self._zkey[0].copy(), self._zkey[1].copy()
        k0[idx], k1[idx] = f._zkey
        self._e, self._z, self._zkey = e, z, (k0, k1)

    def _cache_valid(self) -> bool:
        return self._z is not None and np.array_equal(self._zkey[0], self.start) \
            and np.array_equal(self._zkey[1], self.blf)

    def chip_z(self, n_chips: int) -> np.ndarray:
        """(W, n_chips) chip integrals from the reply start at the current timing; kept until
        the timing changes (and extended by the missing chips only), so the channel refit,
        the Viterbi statistics, the eye and the early/late refit of one timing share one
        evaluation (the same edges, so the same values)."""
        if self._cache_valid():
            z = self._z
            have = z.shape[1]
            if have >= n_chips:
                return z[:, :n_chips]
            # the edges of chips have .. n_chips - 1 (edge ``have`` is recomputed: the same value)
            e = self.prim.edge_values(self.start, self.ell(), have, n_chips - have, self.rows)
            self._e = np.concatenate((self._e, e[:, 1:]), axis=1)
            self._z = np.concatenate((z, np.diff(e, axis=1)), axis=1)
            return self._z
        e = self.prim.edge_values(self.start, self.ell(), 0, n_chips, self.rows)
        self._e = e
        self._z = np.diff(e, axis=1)
        self._zkey = (self.start.copy(), self.blf.copy())
        return self._z

    def put(self, idx: np.ndarray, f: "_Frames") -> None:
        """Copy the whole state of ``f`` (a subset with bits of the same length) into ``idx``."""
        self.put_timing(idx, f)
        self.levels[idx] = f.levels
        self.bits[idx] = f.bits
        self._chips = None

    def ell(self) -> np.ndarray:
        return self.rate / (2.0 * self.blf)

    def chips_all(self) -> np.ndarray:
        """(W, K) chips of the template and the decided levels (kept until the levels change)."""
        if self._chips is None:
            data = (self.levels[:, :, None].astype(np.float64) * self.q[None, None, :]).reshape(len(self.rows), -1)
            self._chips = np.concatenate((np.broadcast_to(self.tmpl_chips, (len(self.rows), self.kt)), data), axis=1)
        return self._chips

    def needed_end(self, n_bits: int) -> np.ndarray:
        return self.start + self.ell() * (self.kt + 2 * self.m * n_bits) + 2.0 * self.prim.decim

    def refit_channel(self) -> None:
        """LS fit of z_k = ell (d + h c_k) over all known chips (``channel_fit.fit_channel``)."""
        c = self.chips_all()
        ell = self.ell()
        z = self.chip_z(c.shape[1])
        cm = c.mean(axis=1)
        cc = c - cm[:, None]
        den = (cc * cc).sum(axis=1)
        h = (cc * z).sum(axis=1) / (ell * den)
        self.h = h
        self.d = z.mean(axis=1) / ell - h * cm

    def refine_timing(self, rounds: int = 2, delta0: float = 1.0 / 3.0) -> None:
        """``reply._Frame.refine_timing`` for every window (dense edge weights: zero weights
        add nothing, so the estimate is the same): ``rounds`` passes with offsets
        ``delta0 x ell``, halved each pass (decode_reply: 2 passes from ell / 3; one pass from
        ell / 6 suffices once the timing is within ell / 6, as in the final rounds)."""
        c = self.chips_all()
        W, k = c.shape
        kf = k // 2
        if kf < 2 or k - kf < 2:
            return
        # the first pass's on-time row is the primitive at the chip edges of the current timing,
        # which the chip integrals of this timing (the decode before a refit) already hold
        mid = None
        if self._cache_valid() and self._e.shape[1] >= k + 1:
            mid = self._e[:, np.concatenate((np.arange(kf + 1), np.arange(kf, k + 1)))]
        p = self.prim
        got = native_primitive.refine_timing(p.c, p.rows, p.ns, p.lo, p.decim, self.rows, c, self.start, self.blf,
                                             self.rate, rounds, delta0, mid)
        if got is not None:
            self.start, self.blf = got
            return
        cf = c[:, :kf] - c[:, :kf].mean(axis=1, keepdims=True)
        cb = c[:, kf:] - c[:, kf:].mean(axis=1, keepdims=True)
        wf = np.concatenate((-cf[:, :1], cf[:, :-1] - cf[:, 1:], cf[:, -1:]), axis=1).astype(np.complex64)
        wb = np.concatenate((-cb[:, :1], cb[:, :-1] - cb[:, 1:], cb[:, -1:]), axis=1).astype(np.complex64)
        ne = kf + 1
        r = np.concatenate((np.arange(kf + 1), kf + np.arange(k - kf + 1))) - k / 2.0
        r_f = kf / 2.0 - k / 2.0
        r_b = kf + (k - kf) / 2.0 - k / 2.0
        ell = self.ell()
        centre = self.start + ell * k / 2.0
        delta = ell * delta0
        offs = np.array([-1.0, 0.0, 1.0])
        for rnd in range(rounds):
            if rnd == 0 and mid is not None:
                u = centre[:, None, None] + ell[:, None, None] * r[None, None, :] + \
                    delta[:, None, None] * offs[None, ::2, None]
                v2 = self.prim.value(u, self.rows)                              # (W, 2, E)
                v = np.stack((v2[:, 0], mid, v2[:, 1]), axis=1)                  # (W, 3, E)
            else:
                u = centre[:, None, None] + ell[:, None, None] * r[None, None, :] + \
                    delta[:, None, None] * offs[None, :, None]
                v = self.prim.value(u, self.rows)                               # (W, 3, E)
            C = np.stack((np.einsum("wie,we->wi", v[:, :, :ne], wf),
                          np.einsum("wie,we->wi", v[:, :, ne:], wb)), axis=2).astype(np.complex128)
            ref = C[:, 1] / np.maximum(np.abs(C[:, 1]), 1e-300)                  # (W, 2)
            cm = (C * np.conj(ref)[:, None, :]).real                             # (W, 3, 2)
            cmin = np.minimum(cm[:, 0], cm[:, 2])
            den = 2.0 * (cm[:, 1] - cmin)
            pos = den > 0
            tau = np.where(pos, delta[:, None] * (cm[:, 2] - cm[:, 0]) / np.where(pos, den, 1.0), 0.0)
            tau = np.clip(tau, -delta[:, None], delta[:, None])
            s = 1.0 + (tau[:, 1] - tau[:, 0]) / (ell * (r_b - r_f))
            s = np.clip(s, 0.9, 1.1)
            centre = centre + tau[:, 0] - (s - 1.0) * ell * r_f
            ell = ell * s
            delta = delta / 2.0
        self.blf = self.rate / (2.0 * ell)
        self.start = centre - ell * k / 2.0

    def chip_slip(self) -> np.ndarray:
        """``reply._Frame.chip_slip`` for every frame: -1/0/+1 whole-chip shift of the start
        with the largest decision-directed correlation (always 0 for FM0)."""
        W = len(self.rows)
        if self.m == 1:
            return np.zeros(W, dtype=np.int64)
        c = self.chips_all()
        cc = c - c.mean(axis=1, keepdims=True)
        wt = np.concatenate((-cc[:, :1], cc[:, :-1] - cc[:, 1:], cc[:, -1:]), axis=1)    # (W, K+1)
        ell = self.ell()
        u = self.start[:, None, None] + ell[:, None, None] * (np.arange(-1, 2)[None, :, None]
                                                              + np.arange(c.shape[1] + 1)[None, None, :])
        corr = np.abs(np.einsum("wse,we->ws", self.prim.value(u, self.rows), wt.astype(np.complex128)))
        k = np.argmax(corr, axis=1)
        return np.where(corr[np.arange(W), k] > corr[:, 1], k - 1, 0)

    def half_stats(self, n_bits: int) -> Tuple[np.ndarray, np.ndarray]:
        ell = self.ell()
        m = self.m
        z = self.chip_z(self.kt + 2 * m * n_bits)[:, self.kt:]
        z = z - (ell * self.d)[:, None]
        hs = (z.reshape(len(self.rows), -1, m) * self.q).sum(axis=2)
        y = (hs * np.conj(self.h)[:, None]).real
        return y[:, 0::2], y[:, 1::2]

    def decode(self, n_bits: int, final: bool) -> None:
        a, b = self.half_stats(n_bits)
        self.bits, self.levels = viterbi_decode_batch(a, b, self.enc, last_bit_one=final)
        self._chips = None

    def grow(self, n_bits: int, final: bool, seg: int) -> None:
        """Decode ``n_bits`` on doubling segments from ``seg``, timing + channel refit between."""
        while True:
            nb = min(n_bits, seg)
            self.decode(nb, final and nb == n_bits)
            if nb == n_bits:
                return
            self.refine_timing()
            self.refit_channel()
            seg *= 2

    def eye(self) -> np.ndarray:
        """``reply._Frame.stats``'s eye (mean decision-directed half-symbol level in noise std)."""
        ell = self.ell()
        m = self.m
        W = len(self.rows)
        lv = np.concatenate((np.broadcast_to(self.tmpl_levels, (W, len(self.tmpl_levels))), self.levels),
                            axis=1).astype(np.float64)
        z = self.chip_z(lv.shape[1] * m)
        z = z - (ell * self.d)[:, None]
        hs = (z.reshape(W, -1, m) * self.q).sum(axis=2)
        ah = np.abs(self.h)
        y = (hs * (np.conj(self.h) / np.where(ah > 0, ah, 1.0))[:, None]).real
        sig_h = np.sqrt(m * self.s2c * ell / 2.0)
        return np.where(ah > 0, (lv * y).mean(axis=1) / sig_h, 0.0)


# --------------------------------------------------------------------------- entry
_KINDS = ("rn16", "epc", "rn16crc")


def decode_replies(xs: Sequence[np.ndarray], rate: float, links, kind,
                   noise_refs: Sequence[NoiseStats], search_s=None,
                   pfa: float = 1e-3, blf_range: float = 0.22, max_epc_words: int = 31,
                   fallback: bool = True, truncated: bool = False) -> List[Optional[ReplyDecode]]:
    """Decode the windows ``xs`` together; one ``ReplyDecode`` each.

    Arguments as :func:`dsp.gen2.reply.decode_reply`, per window: ``kind`` one reply kind for
    all ("rn16", "epc", "rn16crc") or one per window (a sequence: RN16 and EPC windows of a
    drain in one call, sharing the presence search, the decoding primitive and the first
    refits; each window's result is the one a call with its kind alone gives, since every
    stage after the search is row-wise), ``links`` one ``LinkParams`` for all or one per
    window (each Query's measured TRcal gives its own nominal BLF), ``search_s`` None (T1's
    full range), one (lo, hi) in seconds, or one per window; ``noise_refs`` each window's
    noise statistics. Windows are batched by encoding, TRext and decimation (whatever their
    kind). A window the fast path is not confident about is decoded by ``decode_reply`` when
    ``fallback`` (else its entry is None; so is the entry of a window without a usable noise
    reference, for which ``decode_reply`` raises ValueError). ``truncated``: a fixed-length
    frame (RN16, RN16+CRC) located by the search whose window ends before the frame does gets
    a "truncated" result (its located ``reply_start``, ``start``, ``blf_hz`` and detection
    statistic; no bits) instead of going to ``decode_reply``: for a caller that decodes such
    a window again through what cut it (a reader command), where ``decode_reply``'s
    candidates in the cut window are wasted work.
    """
    rate = float(rate)
    W = len(xs)
    kinds = [kind] * W if isinstance(kind, str) else list(kind)
    if len(kinds) != W:
        raise ValueError(f"kind: {len(kinds)} kinds for {W} windows")
    for k in set(kinds):
        if k not in _KINDS:
            raise ValueError(f"kind must be 'rn16', 'epc' or 'rn16crc', got {k!r}")
    links = list(links) if isinstance(links, (list, tuple)) else [links] * W
    if search_s is None:
        search_s = [t1_search_range_s(lk) for lk in links]
    elif np.ndim(search_s) == 1:
        search_s = [tuple(search_s)] * W
    out: List[Optional[ReplyDecode]] = [None] * W
    ell0 = np.array([rate / (2.0 * lk.blf_hz) for lk in links])
    s2, s2c = noise_estimates_rows(noise_refs, ell0)
    usable = np.isfinite(s2c) & (s2c > 0)
    groups = {}
    for j in range(W):
        if usable[j]:
            key = (links[j].encoding, links[j].trext, max(int(ell0[j] // SAMPLES_PER_CHIP_TARGET), 1))
            groups.setdefault(key, []).append(j)
    for (enc, trext, decim), idx in groups.items():
        idx = np.array(idx)
        res = _fast([xs[j] for j in idx], rate, links[idx[0]], [kinds[j] for j in idx], decim,
                    np.array([links[j].blf_hz for j in idx]),
                    np.array([search_s[j][0] * rate for j in idx]), np.array([search_s[j][1] * rate for j in idx]),
                    s2[idx], s2c[idx], np.array([noise_refs[j].n for j in idx]), pfa, blf_range, max_epc_words,
                    truncated)
        for j, r in zip(idx, res):
            out[int(j)] = r
    if fallback:
        for j in range(W):
            if out[j] is None:
                out[j] = decode_reply(xs[j], rate, links[j], kind=kinds[j], search_s=search_s[j], pfa=pfa,
                                      blf_range=blf_range, max_epc_words=max_epc_words, noise_ref=noise_refs[j])
    return out


def _fast(xs, rate, link, kinds, decim, blf_nom, u_lo, u_hi, s2, s2c, n_noise, pfa, blf_range, max_epc_words,
          truncated=False):
    """Fast path proper (windows of one encoding/TRext, ``kinds`` one reply kind per window):
    one presence search, primitive and first refit for all windows, then each kind's frames
    on their own; None for every window it leaves to ``decode_reply``."""
    W = len(xs)
    res: List[Optional[ReplyDecode]] = [None] * W
    kinds = np.asarray(kinds, dtype=object)
    threshold, best, start, blf, status = batch_search(window_limits(xs, decim), xs, rate, link, blf_nom,
                                                       u_lo, u_hi, s2c, pfa, blf_range)
    for kind in _KINDS:
        sel = np.nonzero((status == 0) & (kinds == kind))[0]
        proto = ReplyDecode(status="no_reply", kind=kind, encoding=link.encoding, trext=link.trext).__dict__
        for j, b_, t_, n_ in zip(sel.tolist(), best[sel].tolist(), threshold[sel].tolist(), s2[sel].tolist()):
            res[j] = _reply_decode(proto, detect_stat=b_, detect_threshold=t_, noise_var=n_)
        # no template start fits in the window: decode_reply's "truncated" without a candidate
        sel = np.nonzero((status == 2) & (kinds == kind))[0]
        proto = ReplyDecode(status="truncated", kind=kind, encoding=link.encoding, trext=link.trext).__dict__
        for j, n_ in zip(sel.tolist(), s2[sel].tolist()):
            res[j] = _reply_decode(proto, detect_stat=float("nan"), detect_threshold=float("inf"), noise_var=n_)
    det = np.nonzero(status == 1)[0]
    if det.size == 0:
        return res
    # the primitive covers the detected replies only: from a few chips before the start
    # (timing refits move it by less than a chip; a Miller chip slip by one) to the window's
    # end (EPC: the PC sets the length) or past the longest RN16 frame at -22 % BLF
    m = te.miller_m(link.encoding)
    ell_max = rate / (2.0 * blf_nom * (1.0 - blf_range))
    lo = np.full(W, 0, dtype=np.int64)
    hi = np.zeros(W, dtype=np.int64)
    lo[det] = np.floor(start[det] - PRIM_GUARD_CHIPS * ell_max[det]).astype(np.int64)
    kt = len(template(link)[1])
    k_det = kinds[det]
    n_bits = np.where(k_det == "rn16crc", 32, 16)
    hi_short = np.ceil(start[det] + (kt + 2 * m * (n_bits + 1) + PRIM_GUARD_CHIPS) * ell_max[det]).astype(np.int64) \
        + 2 * decim
    hi[det] = np.where(k_det == "epc", np.array([len(xs[j]) for j in det], dtype=np.int64), hi_short)
    lo = np.where(hi > 0, lo, 0)
    prim = BatchPrimitive(xs, decim, lo, hi)
    if NATIVE_FRAMES and _fast_native(res, prim, det, xs, rate, link, k_det, start, blf, s2, s2c, n_noise, best,
                                      threshold, max_epc_words, truncated):
        return res
    fr = _Frames(prim, det, link, rate, start[det], blf[det], s2c[det])
    fr.refit_channel()
    # a short first segment, then a timing refit: the template alone pins the BLF only to a
    # few % (its statistic is flat along a BLF ridge), too loose for 16 bits at once
    fr.decode(FIRST_SEGMENT_BITS, final=False)
    fr.refine_timing()
    fr.refit_channel()
    for kind in _KINDS:
        mine = k_det == kind
        if not mine.any():
            continue
        _fast_kind(res, fr if mine.all() else fr.subset(mine), prim, xs, rate, link, kind, s2, n_noise, best,
                   threshold, max_epc_words, truncated)
    return res


def _fast_kind(res, fr: "_Frames", prim: BatchPrimitive, xs, rate, link, kind, s2, n_noise, best, threshold,
               max_epc_words, truncated=False) -> None:
    """The frames of one reply kind after the shared first refit: (EPC: the PC, hence the
    frame length) whole-frame Viterbi, final rounds and :func:`_finish` into ``res``."""
    if kind == "epc":
        ok = prim.limit[fr.rows] >= fr.needed_end(16)
        fr = fr.subset(ok)
        if len(fr.rows) == 0:
            return
        fr.decode(16, final=False)
        n_tot = epc_frame_bits_rows(fr.bits, max_epc_words)[0]
        no_xpc = fr.bits[:, 6] == 0
        groups = [(n, fr.subset(no_xpc & (n_tot == n))) for n in sorted(set(n_tot[no_xpc].tolist()))]
    else:
        groups = [(32 if kind == "rn16crc" else 16, fr)]
    for n_total, g in groups:
        ok = prim.limit[g.rows] >= g.needed_end(n_total + 1)
        if truncated and kind != "epc" and not ok.all():
            cut = g.subset(~ok)
            _cut_frames(res, cut.rows, cut.start, cut.blf, cut.ell(), link, [kind] * len(cut.rows), s2, best,
                        threshold, cut.n_pilot_chips)
        g = g.subset(ok)
        if len(g.rows) == 0:
            continue
        if kind == "epc":       # the PC is known: refit timing on it, then grow to the frame
            g.refine_timing()
            g.refit_channel()
            _grow(g, n_total + 1, GROW_FIRST_SEGMENT)
        g.decode(n_total + 1, final=True)
        n_crc = 0 if kind == "rn16" else n_total
        conv = _final_rounds(g, n_total + 1, settled=(kind == "epc"), n_crc=n_crc)
        _fix_chip_slip(g, n_total + 1, n_crc)
        # not converged: left to decode_reply
        _finish(res, g, xs, rate, link, kind, n_total, s2, n_noise, best, threshold, max_epc_words, conv)


def _fast_native(res, prim: BatchPrimitive, det: np.ndarray, xs, rate, link, k_det, start, blf, s2, s2c, n_noise,
                 best, threshold, max_epc_words, truncated=False) -> bool:
    """``_fast``'s frame pipeline after the primitive (first refit through ``_fix_chip_slip``,
    every kind, the converged frames' eye and, with ``NATIVE_FINISH``, their :class:`_Checks`) in
    the compiled kernel (:func:`dsp.native.frames.run`, the same schedule and decisions), then
    :func:`_finish` on its converged frames, grouped by kind and frame length;
    frames it does not take (window too short, XPC, not converged) stay None (left to
    ``decode_reply``), as on the numpy path. False (nothing done) without the library."""
    tmpl_levels, tmpl_chips, _ = template(link)
    m = te.miller_m(link.encoding)
    got = native_frames.run(prim, det, k_det, start[det], blf[det], s2c[det], rate, m,
                            te.half_symbol_pattern(link.encoding).astype(np.float64), tmpl_levels, tmpl_chips,
                            (FIRST_SEGMENT_BITS, FINAL_ROUNDS, GROW_FIRST_SEGMENT, GROW_SETTLED_CHIPS,
                             CONVERGED_CHIPS), max_epc_words, xs, s2[det], n_noise[det],
                            (FINE_BLOCKS_PER_CHIP, COLLISION_REL))
    if got is None:
        return False
    fr = _Frames(prim, det, link, rate, got.start, got.blf, s2c[det])
    fr.h, fr.d = got.h, got.d
    if truncated:
        cut = np.nonzero((got.outcome == native_frames.SHORT) & (k_det != "epc"))[0]
        if cut.size:
            _cut_frames(res, det[cut], got.start[cut], got.blf[cut], rate / (2.0 * got.blf[cut]), link, k_det[cut],
                        s2, best, threshold, fr.n_pilot_chips)
    conv = got.outcome == native_frames.CONVERGED
    for kind in _KINDS:
        mine = conv & (k_det == kind)
        for n_total in sorted(set(got.n_total[mine].tolist())):
            sel = np.nonzero(mine & (got.n_total == n_total))[0]
            g = fr.subset(sel)
            g.bits = got.bits[sel, :n_total + 1]
            g.levels = got.levels[sel, :2 * (n_total + 1)]
            checks = None
            if NATIVE_FINISH:
                checks = _Checks(got.fine_h[sel], got.fine_d[sel], got.ratio[sel], got.collided[sel],
                                 got.fit_ok[sel] & got.crc_ok[sel] & got.len_ok[sel])
            _finish(res, g, xs, rate, link, kind, n_total, s2, n_noise, best, threshold, max_epc_words,
                    np.ones(len(sel), dtype=bool), got.eye[sel], checks)
    return True


def _fix_chip_slip(g: "_Frames", n_bits: int, n_crc: int) -> None:
    """``decode_reply``'s chip-slip step for every frame (Miller) locked one chip off
    (:meth:`_Frames.chip_slip`): move the start by the slip, refit the channel, decode again
    (keeping the previous bits, with their levels at the new alignment, when only they pass
    the CRC of the first ``n_crc`` > 0 bits) and refit the timing."""
    slip = g.chip_slip()
    sel = np.nonzero(slip != 0)[0]
    if sel.size == 0:
        return
    sub = g.subset(sel)
    old_bits = sub.bits.copy()
    sub.start = sub.start + slip[sel] * sub.ell()
    sub.refit_channel()
    sub.decode(n_bits, final=True)
    if n_crc:
        back = np.nonzero(~crc16_ok_rows(sub.bits[:, :n_crc]) & crc16_ok_rows(old_bits[:, :n_crc]))[0]
        for j in back:
            sub.bits[j] = old_bits[j]
            sub.levels[j] = te.data_levels(g.enc, old_bits[j])
        if back.size:
            sub._chips = None
    sub.refine_timing()
    sub.refit_channel()
    g.put(sel, sub)


def noise_estimates_rows(noise_refs: Sequence[NoiseStats], ell0: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``reply._noise_estimates`` of every window at once: (per-sample noise variance,
    chip-integral variance per sample of chip length) arrays, NaN where unusable."""
    n = np.array([ns.n for ns in noise_refs], dtype=np.float64)
    var = np.array([ns.var for ns in noise_refs], dtype=np.float64)
    bv = np.array([ns.block_var for ns in noise_refs], dtype=np.float64)
    bl = np.array([ns.block_len for ns in noise_refs], dtype=np.float64)
    ok = (n >= 16) & np.isfinite(var)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = bv / (bl * var)
        use_k = np.isfinite(bv) & (var > 0) & (n >= 100 * np.asarray(ell0, dtype=np.float64)) & \
            (np.abs(10.0 * np.log10(np.maximum(np.where(np.isfinite(k), k, 1.0), 1e-12))) > 1.5)
    kappa = np.where(use_k, k, 1.0)
    s2 = np.where(ok, var, np.nan)
    return s2, np.where(ok, kappa * var, np.nan)


def _collided_rows(ratio: np.ndarray, h: np.ndarray, s2: np.ndarray, n_frame: np.ndarray,
                   n_noise: np.ndarray) -> np.ndarray:
    """``reply._collided`` of every frame at once (the same arithmetic; False where the
    residual ratio is not finite)."""
    with np.errstate(invalid="ignore"):
        excess = (ratio - 1.0) * s2
        significant = ratio > 1.0 + 4.0 * np.sqrt(1.0 / np.maximum(n_frame, 1.0)) + \
            4.0 * 1.3 / np.sqrt(np.maximum(np.asarray(n_noise, dtype=np.float64), 1.0))
        return np.isfinite(ratio) & significant & (excess > COLLISION_REL * np.abs(h) ** 2)


def _cut_frames(res, rows, start, blf, ell, link, kinds, s2, best, threshold, n_pilot_chips) -> None:
    """``decode_replies(truncated=True)``'s result for fixed-length frames whose windows end
    before them: status "truncated" with the located timing (``reply_start``: the template's
    first chip, ``start``: the preamble's), BLF and detection statistic, no bits. ``rows``:
    the windows, ``kinds`` their reply kinds."""
    for w, s, b, e, k in zip(np.asarray(rows).tolist(), np.asarray(start).tolist(), np.asarray(blf).tolist(),
                             np.asarray(ell).tolist(), list(kinds)):
        res[w] = ReplyDecode(status="truncated", kind=k, encoding=link.encoding, trext=link.trext,
                             detect_stat=float(best[w]), detect_threshold=float(threshold[w]), noise_var=float(s2[w]),
                             reply_start=s, start=s + e * n_pilot_chips, blf_hz=b)


def _reply_decode(proto: dict, **fields) -> ReplyDecode:
    """A ``ReplyDecode`` from a prototype's field dict plus ``fields`` (without re-running the
    dataclass constructor per window)."""
    r = object.__new__(ReplyDecode)
    r.__dict__.update(proto)
    r.__dict__.update(fields)
    return r


def _moved(g: "_Frames", start0: np.ndarray, blf0: np.ndarray, n_chips) -> np.ndarray:
    """Timing change of each frame in chips over ``n_chips``: start shift + BLF drift."""
    return np.abs(g.start - start0) / g.ell() + np.abs(g.blf / blf0 - 1.0) * n_chips


def _grow(g: "_Frames", n_bits: int, seg: int) -> None:
    """``reply._Frame.grow``'s schedule for all frames: decode ``seg`` bits, refit timing and
    channel, double ``seg``; a frame leaves the schedule once a refit moves its timing by less
    than ``GROW_SETTLED_CHIPS`` over the bits still to decode (it is then decoded whole)."""
    act = np.arange(len(g.rows))
    while seg < n_bits and act.size:
        sub = g.subset(act) if act.size < len(g.rows) else g
        sub.decode(seg, final=False)
        start0, blf0 = sub.start.copy(), sub.blf.copy()
        sub.refine_timing(rounds=1, delta0=1.0 / 6.0)     # the PC refit put it within ell / 6
        sub.refit_channel()
        moved = _moved(sub, start0, blf0, 2 * g.m * (n_bits - seg))
        if sub is not g:
            g.put_timing(act, sub)
        act = act[moved >= GROW_SETTLED_CHIPS]
        seg *= 2


def _final_rounds(g: "_Frames", n_bits: int, settled: bool, n_crc: int = 0) -> np.ndarray:
    """Whole-frame timing + channel refit and Viterbi rounds (after a whole-frame decode), at
    most ``FINAL_ROUNDS``. A frame has converged once a refit moves its timing by less than
    ``CONVERGED_CHIPS`` over the frame (its bits were decoded at a timing that close) or the
    Viterbi pass after the refit returns the same bits (``decode_reply``'s rule); it then leaves
    the rounds. ``settled``: the timing is already within a sixth of a chip (an EPC after its
    grow schedule), so every refit is one early/late pass. ``n_crc`` > 0 (frames whose first
    ``n_crc`` bits end with a CRC-16): a re-decode that breaks a CRC the previous decision
    passed keeps the previous (verified) bits, as ``decode_reply`` does after a chip slip.
    Returns the converged mask."""
    n_chips = g.kt + 2 * g.m * n_bits
    conv = np.zeros(len(g.rows), dtype=bool)
    act = np.arange(len(g.rows))
    for k in range(FINAL_ROUNDS):
        sub = g.subset(act) if act.size < len(g.rows) else g
        start0, blf0 = sub.start.copy(), sub.blf.copy()
        if k == 0 and not settled:
            sub.refine_timing()          # may start up to a third of a chip off
        else:
            sub.refine_timing(rounds=1, delta0=1.0 / 6.0)
        sub.refit_channel()
        done = _moved(sub, start0, blf0, n_chips) < CONVERGED_CHIPS
        redo = np.nonzero(~done)[0]
        if redo.size:
            sub2 = sub.subset(redo)
            prev, prev_lv = sub2.bits.copy(), sub2.levels.copy()
            sub2.decode(n_bits, final=True)
            same = np.all(sub2.bits == prev, axis=1)
            if n_crc:
                back = ~same & crc16_ok_rows(prev[:, :n_crc]) & ~crc16_ok_rows(sub2.bits[:, :n_crc])
                if back.any():
                    sub2.bits[back], sub2.levels[back] = prev[back], prev_lv[back]
                    sub2._chips = None
                    same |= back
            done[redo] = same
            sub.put(redo, sub2)
        if sub is not g:
            g.put(act, sub)
        conv[act[done]] = True
        act = act[~done]
        if act.size == 0:
            break
    return conv


def _crc16_matrix(n: int) -> Tuple[np.ndarray, int]:
    """GF(2) form of the Gen2 CRC-16 register over ``n`` bits: (A (n, 16) uint8, r0) such that
    the register after bits b is ``(b @ A mod 2) xor r0`` (bit 15 of the register first)."""
    got = _CRC_CACHE.get(n)
    if got is not None:
        return got
    poly, mask = 0x1021, 0xFFFF

    def step(reg, bit):
        fb = ((reg >> 15) & 1) ^ bit
        reg = (reg << 1) & mask
        return reg ^ poly if fb else reg

    cols = np.zeros(n, dtype=np.int64)
    reg = 0
    # bit j's contribution: a 1 entering a zero register, then n - 1 - j zeros
    for j in range(n - 1, -1, -1):
        reg = step(0, 1) if j == n - 1 else step(reg, 0)
        cols[j] = reg
    r0 = 0xFFFF
    for _ in range(n):
        r0 = step(r0, 0)
    A = ((cols[:, None] >> np.arange(15, -1, -1)[None, :]) & 1).astype(np.uint8)
    _CRC_CACHE[n] = (A, r0)
    return A, r0


_CRC_CACHE: dict = {}


def crc16_ok_rows(bits: np.ndarray) -> np.ndarray:
    """``crc.crc16_gen2_ok`` of every row of ``bits`` (W, n) at once (residue 0x1D0F)."""
    bits = np.asarray(bits)
    W, n = bits.shape
    if n < 16:
        return np.zeros(W, dtype=bool)
    A, r0 = _crc16_matrix(n)
    syn = (bits.astype(np.int64) @ A.astype(np.int64)) & 1
    want = ((0x1D0F ^ r0) >> np.arange(15, -1, -1)) & 1
    return np.all(syn == want[None, :], axis=1)


def epc_frame_bits_rows(bits: np.ndarray, max_words: int) -> Tuple[np.ndarray, np.ndarray]:
    """``reply._epc_frame_bits`` of every row of ``bits`` (W, >= 16): (payload bits incl. CRC, XPC words)."""
    n_words = np.minimum(bits[:, :5].astype(np.int64) @ (1 << np.arange(4, -1, -1)), max_words)
    n_x = np.zeros(len(bits), dtype=np.int64)
    if bits.shape[1] > 6:
        xeb = bits[:, 16].astype(bool) if bits.shape[1] > 16 else np.zeros(len(bits), dtype=bool)
        n_x = np.where(bits[:, 6].astype(bool), np.where(xeb, 2, 1), 0)
    return 16 + 16 * n_x + 16 * n_words + 16, n_x


def _hex_fast(bits: np.ndarray) -> str:
    """``reply._hex`` (uppercase, (n + 3) // 4 digits) through ``np.packbits`` when n % 8 == 0."""
    if len(bits) % 8:
        return _hex(bits)
    return np.packbits(np.asarray(bits, dtype=np.uint8)).tobytes().hex().upper()


def fine_block_sums(xs, prim: BatchPrimitive, rows: np.ndarray, start: np.ndarray, ell: np.ndarray,
                    i0: np.ndarray, nbk: np.ndarray, Dk: int, N: int, cum: np.ndarray):
    """Block data of the sample-level fit of R frames with one block length ``Dk`` (input
    samples): frame r (window ``rows[r]`` of ``xs`` and of the primitive ``prim``, reply start
    ``start[r]`` and chip length ``ell[r]`` in input samples) has ``nbk[r]`` (<= N) blocks of
    ``Dk`` samples from input sample ``i0[r]`` (= floor(start), >= 0); ``cum`` (R, K + 1) is
    the cumulative sum of its K chip levels (0 first).

    Returns ``wv`` (R, N) float64: the model waveform's mean chip level per block (the
    piecewise-linear chip primitive, ``np.interp`` over the integer chip grid, differenced at
    the block edges ``(i0 + n Dk - start) / ell`` chips, divided by the block length in chips),
    0 past ``nbk[r]``; ``segs`` (R, N) complex64: the input's block sums (0 past ``nbk[r]``;
    with ``prim.decim == 1`` differences of the primitive's cumulative sum, else direct sums of
    ``xs``); and the five per-frame sums of the single-tap fit: ``sw`` = sum wv, ``sww`` = sum
    wv^2, ``sx`` = sum segs (complex128), ``sxw`` = sum segs wv, ``sxx`` = sum |segs|^2."""
    got = native_finefit.fine_block_sums(xs, prim, rows, start, ell, i0, nbk, Dk, N, cum)
    if got is not None:
        return got
    R = len(rows)
    valid = np.arange(N)[None, :] < nbk[:, None]
    sc = (Dk / ell)                                          # block length in chips
    p0 = -(start - i0) / ell                                 # first block edge, chips
    edges = np.arange(N + 1, dtype=np.float64)
    kgrid = np.arange(cum.shape[1], dtype=np.float64)
    wp = np.empty((R, N + 1))
    # block sums (not means: 1/Dk is applied to the fitted values) of the input
    segs = np.zeros((R, N), dtype=np.complex64)
    for r in range(R):
        wp[r] = np.interp(edges * sc[r] + p0[r], kgrid, cum[r])
        w = rows[r]
        if prim.decim == 1:
            # differences of the primitive's cumulative sum at the block edges (exact)
            a0 = int(prim.rows[w] + min(max(i0[r] - prim.lo[w], 0), prim.ns[w]))
            nbr = int(min(nbk[r], (prim.rows[w] + prim.ns[w] - a0) // Dk))
            cs = prim.c[a0:a0 + nbr * Dk + 1:Dk]
            np.subtract(cs[1:], cs[:-1], out=segs[r, :nbr])
        else:
            nbr = int(nbk[r])
            segs[r, :nbr] = np.asarray(xs[w][i0[r]:i0[r] + nbr * Dk], dtype=np.complex64).reshape(nbr, Dk).sum(axis=1)
    wv = np.diff(wp, axis=1)
    wv *= (1.0 / sc)[:, None]                                # mean chip level per block
    wv[~valid] = 0.0
    # accumulated in double precision
    sw = wv.sum(axis=1)
    sww = np.einsum("rn,rn->r", wv, wv)
    sx = segs.sum(axis=1, dtype=np.complex128)
    sxw = np.einsum("rn,rn->r", segs.real, wv) + 1j * np.einsum("rn,rn->r", segs.imag, wv)
    sxx = np.einsum("rn,rn->r", segs.real, segs.real, dtype=np.float64) + \
        np.einsum("rn,rn->r", segs.imag, segs.imag, dtype=np.float64)
    return wv, segs, sw, sww, sx, sxw, sxx


class _FineFit:
    """``reply._sample_level_fit`` for every frame of ``g`` at once, in two steps: the single-tap
    LS fit of (h, d) on block means (closed-form sums, cheap) for all frames, and the short-FIR
    residual of the collision test (``channel_fit.fir_fit_residual_var``) only for the frames
    that ask for it (:meth:`fir`). Frames are handled in groups of equal block length ``D``
    and FIR half-length; blocks past a frame's end are zero-weighted. Attributes (per frame):
    ``h``, ``d``, ``rv1`` (single-tap residual variance per input sample), ``nv`` (blocks),
    ``half`` (FIR half-length), ``ok`` (False where the frame spans fewer than 4 blocks)."""

    def __init__(self, xs, rate: float, g: "_Frames"):
        W = len(g.rows)
        chips = g.chips_all()
        K = chips.shape[1]
        ell = g.ell()
        self.h = np.full(W, np.nan + 0j)
        self.d = np.full(W, np.nan + 0j)
        self.rv1 = np.full(W, np.nan)
        self.ok = np.zeros(W, dtype=bool)
        i0 = np.maximum(np.floor(g.start).astype(np.int64), 0)
        lens = np.array([len(xs[w]) for w in g.rows], dtype=np.int64)
        i1 = np.minimum(np.ceil(g.start + ell * K).astype(np.int64), lens)
        D = np.maximum((ell // FINE_BLOCKS_PER_CHIP).astype(np.int64), 1)
        nb = (i1 - i0) // D
        half = np.minimum(np.ceil(ell / D / 2.0), 16).astype(np.int64)
        self.nv = nb.astype(np.float64)
        self.D = D
        self.half = half
        cum = np.concatenate((np.zeros((W, 1)), np.cumsum(chips, axis=1)), axis=1)
        self.groups = []
        for key in sorted(set(zip(D[nb >= 4].tolist(), half[nb >= 4].tolist()))):
            Dk, L = key
            sel = np.nonzero((D == Dk) & (half == L) & (nb >= 4))[0]
            nbk = nb[sel]
            N = int(nbk.max())
            valid = np.arange(N)[None, :] < nbk[:, None]
            wv, segs, sw, sww, sx, sxw, sxx = fine_block_sums(xs, g.prim, g.rows[sel], g.start[sel], ell[sel],
                                                              i0[sel], nbk, Dk, N, cum[sel])
            nv = nbk.astype(np.float64)
            cm = sw / nv
            sm = sx / nv
            den = sww - sw * cm
            hk = np.where(den > 0, (sxw - sx * cm) / np.where(den > 0, den, 1.0), 0.0)
            dk = sm - hk * cm
            # residual sum of squares of x - d - h w (expanded; the fit makes it the centred form)
            rss = sxx - nv * np.abs(sm) ** 2 - np.abs(hk) ** 2 * den
            self.h[sel] = hk / Dk
            self.d[sel] = dk / Dk
            self.rv1[sel] = np.maximum(rss, 0.0) / np.maximum(nv - 2, 1) / Dk
            self.ok[sel] = True
            self.groups.append((sel, L, Dk, segs, wv, valid, nv, sm, cm))

    def fir(self, need: np.ndarray) -> np.ndarray:
        """Short-FIR residual variance per input sample of the frames ``need`` (bool per frame;
        NaN elsewhere); the single-tap one where the FIR system is too small or singular."""
        rv = np.full(len(self.h), np.nan)
        for sel, L, Dk, segs, wv, valid, nv, sm, cm in self.groups:
            pick = need[sel]
            if not pick.any():
                continue
            sel, wv, valid, nv, cm = sel[pick], wv[pick], valid[pick], nv[pick], cm[pick]
            seg = segs[pick].astype(np.complex128) / Dk          # block means
            sm = sm[pick] / Dk
            N = seg.shape[1]
            cc = np.where(valid, wv - cm[:, None], 0.0)
            xc = np.where(valid, seg - sm[:, None], 0.0)
            P = 2 * L + 1
            rk = np.stack([np.einsum("rn,rn->r", cc[:, k:], cc[:, :N - k]) for k in range(P)], axis=1)
            G = rk[:, np.abs(np.arange(P)[:, None] - np.arange(P)[None, :])]                 # (R, P, P)
            bk = np.stack([np.einsum("rn,rn->r", xc[:, k:], cc[:, :N - k]) if k >= 0 else
                           np.einsum("rn,rn->r", xc[:, :N + k], cc[:, -k:]) for k in range(-L, L + 1)], axis=1)
            G = G + (1e-12 * np.maximum(G[:, 0, 0], 1e-300))[:, None, None] * np.eye(P)[None]
            fir_ok = nv > P + 1 + 4
            D = self.D[sel]
            try:
                coef = np.linalg.solve(G, bk[:, :, None])[:, :, 0]
                rss = (xc.real ** 2 + xc.imag ** 2).sum(axis=1) - np.real((np.conj(bk) * coef).sum(axis=1))
                rvf = np.maximum(rss, 0.0) / np.maximum(nv - (2 * L + 2), 1) * D
            except np.linalg.LinAlgError:
                fir_ok = np.zeros(len(sel), dtype=bool)
                rvf = self.rv1[sel]
            rv[sel] = np.where(fir_ok, rvf, self.rv1[sel])
        return rv

    def fir_upper(self) -> np.ndarray:
        """An upper bound of :meth:`fir`'s residual per frame without computing it: the FIR fit
        (2 half + 1 taps, the single tap among them) leaves at most the single-tap residual sum
        of squares, over fewer degrees of freedom (1 % slack for its Toeplitz Gram)."""
        P2 = 2 * self.half + 2
        return self.rv1 * np.maximum(self.nv - 2, 1) / np.maximum(self.nv - P2, 1) * 1.01


def batch_fine_fit(xs, rate: float, g: "_Frames"):
    """``reply._sample_level_fit`` for every frame of ``g`` (unmasked windows): returns
    (h, d, residual_var per input sample (short-FIR), ok) arrays, ``ok`` False where the frame
    spans fewer than 4 blocks."""
    ff = _FineFit(xs, rate, g)
    return ff.h, ff.d, ff.fir(ff.ok), ff.ok


class _Checks(NamedTuple):
    """``_finish``'s per-frame test results: the fine fit's ``h``, ``d`` (complex, per input
    sample), the collision test's residual ``ratio`` and ``collided`` flag (NaN / False where
    not tested), and ``valid``: CRC and frame length pass and the fine fit spans >= 4 blocks."""
    h: np.ndarray
    d: np.ndarray
    ratio: np.ndarray
    collided: np.ndarray
    valid: np.ndarray


def _checks_numpy(xs, rate, g: _Frames, kind, n_total, s2, n_noise, max_epc_words, keep: np.ndarray) -> _Checks:
    """:class:`_Checks` of the frames ``g`` in numpy, testing only the frames ``keep`` still
    holds: CRC and frame length on all, the fine fit (:class:`_FineFit`) when one passes, and
    the collision test on those that also have a fit: first on the FIR residual's upper bound
    (:meth:`_FineFit.fir_upper`), the FIR fit itself only for the frames it does not clear."""
    R = len(g.rows)
    bits = g.bits[:, :n_total]
    valid = np.ones(R, dtype=bool)
    if kind == "epc":
        valid &= (epc_frame_bits_rows(g.bits, max_epc_words)[0] == n_total) & crc16_ok_rows(bits)
    elif kind == "rn16crc":
        valid &= crc16_ok_rows(bits)
    keep = keep & valid
    if not keep.any():
        nan = np.full(R, np.nan)
        return _Checks(nan + 0j, nan + 0j, nan, np.zeros(R, dtype=bool), valid & keep)
    ff = _FineFit(xs, rate, g)
    keep &= ff.ok
    valid &= ff.ok
    n_samples = g.ell() * (g.kt + g.levels.shape[1] * g.m)
    s2w = s2[g.rows]
    nn = n_noise[g.rows]

    def collided(rv_):
        ratio = rv_ / s2w
        return _collided_rows(ratio, ff.h, s2w, n_samples, nn), ratio

    col, ratio = collided(np.where(keep, ff.fir_upper(), np.nan))
    if col.any():
        col2, ratio2 = collided(np.where(col & keep, ff.fir(col & keep), np.nan))
        ratio = np.where(col, ratio2, ratio)
        col = col2
    return _Checks(ff.h, ff.d, ratio, col, valid)


def _expected_eye(g: "_Frames", best: np.ndarray) -> np.ndarray:
    """The eye the detection statistic S (``best``, per window) predicts for each frame of
    ``g`` aligned with the template: sqrt(2 m S / sum c^2), c the mean-removed template chips
    (a frame decoded off the reply's timing falls short of it)."""
    c = g.tmpl_chips - g.tmpl_chips.mean()
    return np.sqrt(2.0 * g.m * np.maximum(best[g.rows], 0.0) / float((c * c).sum()))


def _finish(res, g: _Frames, xs, rate, link, kind, n_total, s2, n_noise, best, threshold, max_epc_words,
            settled: np.ndarray, eye: Optional[np.ndarray] = None, checks: Optional[_Checks] = None):
    """Final fine fit, validity and payload per window; keeps only confident frames: eye above
    its threshold (an RN16: see ``RN16_EYE_CLEAR``), complete, CRC-passing (EPC, RN16+CRC).
    Such a frame that the collision test flags is kept as a collided result (no payload, like
    ``decode_reply``'s); every other frame (and every frame not ``settled``: not converged) is
    left to ``decode_reply`` (whose other candidates and gentler segment growth may still
    decode it).

    The tests (frame length, CRC, fine fit, collision: :class:`_Checks`) are ``checks`` when
    the caller has them (the compiled frame pipeline computes them), else
    :func:`_checks_numpy` on the frames the eye test keeps. Only the kept frames are built
    into ``ReplyDecode`` objects. ``eye``: the frames' :meth:`_Frames.eye` when the caller
    has it (the compiled frame pipeline computes it)."""
    if eye is None:
        eye = g.eye()
    ell = g.ell()
    n_half = len(g.tmpl_levels) + g.levels.shape[1]
    eye_thr = float(_eye_threshold(n_half))
    n_chips = g.kt + g.levels.shape[1] * g.m
    keep = eye >= eye_thr
    keep &= settled
    eye_exp = None
    if kind == "rn16":
        eye_exp = _expected_eye(g, best)
        keep &= (eye > RN16_EYE_CLEAR * eye_thr) | \
            ((eye > RN16_EYE_FACTOR * eye_thr) & (eye >= RN16_EYE_REL * eye_exp))
    if checks is None:
        if not keep.any():
            return
        checks = _checks_numpy(xs, rate, g, kind, n_total, s2, n_noise, max_epc_words, keep)
    keep &= checks.valid
    col, ratio = checks.collided, checks.ratio
    if kind == "rn16":
        # a collided verdict without payload stands only with the eye on which the no-retry
        # rule (COLLIDED_RN16_RETRY) was measured; a weaker collided RN16 goes to decode_reply
        keep &= ~col | (eye > RN16_EYE_CLEAR * eye_thr)
    if (col & keep).any():
        # a frame decoded at a wrong timing also leaves a large residual: a collided result is
        # kept only with a clearly open eye, or an eye as open as the detection statistic
        # predicts for a frame aligned with the template; else decode_reply tries its other
        # candidates
        if eye_exp is None:
            eye_exp = _expected_eye(g, best)
        keep &= ~col | (eye >= COLLIDED_EYE * eye_thr) | (eye >= COLLIDED_EYE_REL * eye_exp) | \
            (kind == "rn16" and not COLLIDED_RN16_RETRY)
    proto = ReplyDecode(status="ok", kind=kind, encoding=link.encoding, trext=link.trext,
                        eye_threshold=eye_thr).__dict__
    idx = np.nonzero(keep)[0]
    if idx.size == 0:
        return
    n_samples = ell * n_chips
    bits = g.bits[:, :n_total]
    # per-frame values as Python scalars in one conversion per field (the same values as
    # float()/complex() of each element); payload hex from one packbits of the kept rows
    # (n_total is a multiple of 8 bits: 16, 32, or 32 + 16 EPC words)
    w_l = g.rows[idx].tolist()
    start_l, ell_l, blf_l = g.start[idx].tolist(), ell[idx].tolist(), g.blf[idx].tolist()
    h_l, d_l = checks.h[idx].tolist(), checks.d[idx].tolist()
    eye_l, ratio_l, col_l, ns_l = eye[idx].tolist(), ratio[idx].tolist(), col[idx].tolist(), n_samples[idx].tolist()
    kept_bits = bits[idx]                               # a copy: each record's bits are one of its rows
    nbytes = n_total // 8
    hexs = _hex_rows(kept_bits) if n_total % 8 == 0 else None
    for i, w in enumerate(w_l):
        start = start_l[i]
        b = kept_bits[i]
        r = _reply_decode(proto, detect_stat=float(best[w]), detect_threshold=float(threshold[w]),
                          start=start + ell_l[i] * g.n_pilot_chips, reply_start=start,
                          end=start + ell_l[i] * n_chips, blf_hz=blf_l[i], h=h_l[i], d=d_l[i],
                          noise_var=float(s2[w]), eye=eye_l[i], residual_ratio=ratio_l[i], collided=col_l[i],
                          bits=b, n_samples=ns_l[i])
        hx = hexs[i] if hexs is not None else _hex(b)
        # a collided frame carries no payload (decode_reply's rule)
        if kind == "rn16":
            r.rn16 = None if col_l[i] else hx
        elif kind == "rn16crc":
            r.crc_ok = True
            r.rn16 = None if col_l[i] else hx[:4]
        else:
            r.pc = hx[:4]
            r.crc_ok = True
            r.epc = None if col_l[i] else hx[4:2 * nbytes - 4]
        res[w] = r


def _hex_rows(bits: np.ndarray) -> List[str]:
    """``_hex_fast`` of every row of ``bits`` (R, n) with n % 8 == 0: uppercase hex, 2 digits a byte."""
    n = bits.shape[1] // 4
    text = np.packbits(np.asarray(bits, dtype=np.uint8), axis=1).tobytes().hex().upper()
    return [text[i * n:(i + 1) * n] for i in range(bits.shape[0])]
