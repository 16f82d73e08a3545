"""PIE (pulse-interval encoding) for EPC Gen2 reader commands: waveform synthesis and decoding.

Conventions
-----------
* A PIE symbol is carrier **high** then a **low** pulse of width PW; its length is measured
  between the falling edges (or the rising edges) of consecutive low pulses. data-0 = Tari,
  data-1 = ``data1_tari`` x Tari (1.5-2.0), RTcal = data-0 + data-1, TRcal = DR / BLF.
* A command starts with the **delimiter** (a low of 12.5 us). Query is preceded by the
  *preamble* delimiter, data-0, RTcal, TRcal; every other command by the *frame-sync*
  delimiter, data-0, RTcal. The command ends with the rising edge that closes the low pulse
  of its last data symbol ("end" below; T1 is measured from there).
* Envelope amplitude: 1 when high, ``1 - depth`` when low (depth 0.8-1.0).
* Times in the encoder are seconds; positions in the decoder are **fractional sample
  indices** of the envelope given to it (index 0 = first sample pushed after a reset,
  offset by ``start_index``). An edge's position is where the envelope crosses the level
  ``low + 0.42 (high - low)``, linearly interpolated between samples.

Decoder (``PieDecoder``): the carrier level adapts per block of ``block_s`` seconds aligned
on absolute indices (max and min over the block and its two neighbours), so a long run of
data-0 at 80 % depth (whose mean sits far below the carrier) does not move the threshold,
and the result is identical for any chunking of the input. A Schmitt trigger (fall below
``low + 0.30 d``, rise above ``low + 0.45 d``, d = high - low, only where d >= ``min_depth``
x high) finds low pulses, evaluated over whole blocks (valid blocks only) in a few array
operations per call (the block max/min, the trigger with its edge search and the pulses' level
sums run compiled when :mod:`dsp.native.pie` is built: the same values bit for bit; the numpy
code, e.g. :meth:`PieDecoder._trigger_numpy`, is the fallback). The parser treats every
pulse as a candidate delimiter and settles the structure of all candidates at once (head
timing, optional TRcal, the run of data symbols up to the first fall-to-fall interval >= 0.9
RTcal); the few it cannot settle (a noise glitch to skip, a frame that may still grow) go
through a pulse-by-pulse parser that gives the same structure. Tari is the mean data-0
symbol, each bit compares its symbol length with RTcal / 2 (the pivot). A frame is reported
only when it is self-consistent:

* RTcal 2.2-3.3 Tari and mean data-1 within 0.25 Tari of RTcal - Tari (PIE: RTcal = data-0
  + data-1); data-0 symbols within 0.7-1.35 Tari, data-1 within 1.2-2.5 Tari;
* PW <= 0.8 Tari and every pulse within 0.4-1.8 PW; the delimiter >= 0.7 PW and, with
  absolute checks on, 7.5-20 us (Gen2: 12.5 us +-5 %) and Tari within ``tari_range_s``;
* at least 4 bits and carrier high for >= RTcal before the delimiter.

Below 1 MS/s a Gen2 PW (>= 2 us) can span fewer than 2 samples and the trigger misses pulses.
There a candidate delimiter the trigger path cannot turn into a frame, or turns into one whose
PW measures < ``LOW_PW_TRIGGER`` (2) samples, goes through the *low-rate path*
(``PieDecoder._lowrate``): with the delimiter's levels, the normalised deficit
(high - env) / (high - low) integrates to exactly PW per low pulse whatever the sampling, so
pulse masses and half-mass centres give the head (data-0, RTcal, TRcal, PW; Tari from the
delimiter's rise, within RTcal / 3 .. RTcal / 2.5), and each data symbol is a maximum-likelihood
choice between data-0, data-1 and no pulse on the sample model (pulses of the measured PW,
edges smoothed by a box width fitted on the head pulses, a few timing offsets), followed by a
Gauss-Newton timing step. Its frames (PW < ``LOW_PW`` samples, checked as above plus a clean
carrier between the pulses) replace the trigger path's; their ``margin`` is the smallest of each
symbol's distance from the pivot and its fit margin (SSE gain of the chosen bit over the other
in units of their separation, or of 20 x the noise variance when that is larger; 0.5 ideal),
and they carry ``lowrate`` True. At 1 MS/s and above nothing of this runs.

The low-rate candidates of one ``push`` are decoded together (:mod:`dsp.gen2.pie_lowrate`'s
``_LowrateBatch``, used unless ``LR_BATCH`` is False): the head stage by stage over all frames,
then one ML symbol decision per step for every frame still decoding (a step costs a few dozen array operations whatever the
number of frames). Each frame reads only its own samples, so its result is the one-frame
decoder's (``_lowrate``, kept as the reference): the same decisions, numbers equal to ~1e-12.
Two details make that exact: the edge-smoothing fit is computed in the one-frame arithmetic
(widths 0 and 0.5 often fit the head pulses equally, the first smallest wins), and a fitted
sample counts as carrier when its model is <= 1e-9 (not by the sign of rounding noise).

``PieDecoder.push``/``flush`` give ``PieCommand`` objects; ``push_frames``/``flush_frames``
give the same commands as plain rows (no object per frame; what the streaming block uses).

Each command carries ``margin``, the smallest distance of a symbol from the pivot in units of
data-1 - data-0 (0.5 for ideal symbols): commands without a CRC should be trusted only when it
is comfortable (``sdr_reader.gen2.command_block`` requires 0.2). Whether the bit count and
prefix match a command layout is for the parser (:func:`dsp.gen2.commands.parse_command`).

Evidence (frames of at most EVIDENCE_MAX_BITS = 18 bits, i.e. every command without a CRC;
NaN for longer frames). On a noisy carrier the trigger finds dips with PIE timing, and a
4-bit QueryRep has no CRC to expose them, so each such frame carries ``evidence`` (nats): how
far its pulses stand above the frame's own measured noise, against a union bound over the
placements a noise frame could take (:func:`dsp.gen2.pie_evidence.frame_evidence`): the matched-filter statistic
z of the pulse deficits (the frame's pulses rebuilt from its row, carrier level and noise std
from its own carrier samples: before the delimiter, between the pulses and in the quiet after
the end, which Gen2's T1/T4 keep free of reader pulses), whose null law is Student's t with
the carrier samples' degrees of freedom, less ln of the number of placements
(:func:`dsp.gen2.pie_evidence.search_nats`: per pulse or per timing parameter, the smaller). The expected number of
noise frames per start sample with evidence >= E is then <= exp(-E), so a caller requiring
ln(envelope samples per false alarm) bounds the false-alarm rate (the command block: one per
hour of stream). A cheap first test (:func:`evidence_bound`: the trigger's level means
against a noise bound from the range of the level block before the delimiter) settles the
strong frames in :meth:`PieDecoder._measure` at no measurable cost; the rest go through
EVIDENCE_STAGES (a short window, the T4-clean 2 RTcal on each side, a robust 400 us window;
their union costs ln 4). A frame of <= 18 bits is reported once 1.9 RTcal of envelope after
its end is buffered.
"""

import math
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

from ..indexing import ix
from ..native import pie as _native
from .commands import MIN_COMMAND_BITS, BitsLike, as_bits
from .pie_lowrate import (_LR_BETAS, _LR_NH, _LR_OFF1, _LR_OFFS, _LR_QUIET, _LR_SEL1, _LR_SEL2, _LR_ZERO, LOW_PW,
                          _LowrateBatch, _More, _NEED_MORE, _pulse_cells)
from .pie_evidence import (EVIDENCE_BLOCKS, EVIDENCE_GUARD, EVIDENCE_MAX_BITS, EVIDENCE_RANGE_P, EVIDENCE_STAGES,
                           evidence_bound, frame_evidence, range_quantile)

DELIMITER_S = 12.5e-6
# Schmitt trigger and edge levels as fractions of (high - low) above the local low level.
# Kept low so that a tag reply that raises the local maximum above the carrier (seen in
# real captures) does not lift the rise threshold over short data-0 highs.
FALL_FRAC, RISE_FRAC, EDGE_FRAC = 0.30, 0.45, 0.42
# the shortest Gen2 command (QueryRep) has 4 bits: shorter frames are not reported
MIN_BITS = MIN_COMMAND_BITS
# accepted delimiter width of a complete frame, in units of the nominal 12.5 us (check_absolute)
DELIM_SPEC = (0.6, 1.6)
# a frame of the trigger path whose PW measures below this (its edge-level widths read ~10 %
# short at such rates) is kept only if the low-rate path
# decodes it (the trigger misses or merges pulses that short)
LOW_PW_TRIGGER = 0.8 * LOW_PW
GEN2_MIN_PW_S = 2e-6
# command heads outside Gen2's absolute timing remembered by PieDecoder.off_spec
OFF_SPEC_KEEP = 64


# =========================================================================== encoder
@dataclass(frozen=True)
class PieTiming:
    """Reader-to-tag timing (seconds). ``pw_s`` None -> 0.5 Tari (clipped to the spec range
    max(0.265 Tari, 2 us) .. 0.525 Tari); ``rtcal_s`` None -> Tari x (1 + data1_tari);
    ``trcal_s`` is needed for the Query preamble (see :meth:`with_blf`). ``rise_s``: 0 for
    ideal edges, else the full duration of a raised-cosine edge (centred on the edge time)."""

    tari_s: float = 12.5e-6
    data1_tari: float = 2.0
    pw_s: Optional[float] = None
    rtcal_s: Optional[float] = None
    trcal_s: Optional[float] = None
    delimiter_s: float = DELIMITER_S
    depth: float = 0.9
    rise_s: float = 0.0

    @staticmethod
    def with_blf(tari_s: float, dr: float, blf_hz: float, **kw) -> "PieTiming":
        """Timing whose TRcal = DR / BLF (e.g. DR 8, BLF 40 kHz -> TRcal 200 us)."""
        return PieTiming(tari_s=tari_s, trcal_s=float(dr) / float(blf_hz), **kw)

    @property
    def pw(self) -> float:
        if self.pw_s is not None:
            return float(self.pw_s)
        return float(np.clip(0.5 * self.tari_s, max(0.265 * self.tari_s, 2e-6), 0.525 * self.tari_s))

    @property
    def data1_s(self) -> float:
        return self.data1_tari * self.tari_s

    @property
    def rtcal(self) -> float:
        return float(self.rtcal_s) if self.rtcal_s is not None else self.tari_s + self.data1_s

    def problems(self) -> List[str]:
        """Departures from the Gen2 limits (empty when the timing is in spec)."""
        p = []
        t = self.tari_s
        if not 6.25e-6 * (1 - 1e-9) <= t <= 25e-6 * (1 + 1e-9):
            p.append(f"Tari {t * 1e6:.3g} us outside 6.25-25 us")
        if not 1.5 - 1e-9 <= self.data1_tari <= 2.0 + 1e-9:
            p.append(f"data-1 {self.data1_tari:.3g} Tari outside 1.5-2.0")
        if not max(0.265 * t, 2e-6) * (1 - 1e-6) <= self.pw <= 0.525 * t * (1 + 1e-6):
            p.append(f"PW {self.pw * 1e6:.3g} us outside max(0.265 Tari, 2 us)..0.525 Tari")
        if not 2.5 * t * (1 - 1e-9) <= self.rtcal <= 3.0 * t * (1 + 1e-9):
            p.append(f"RTcal {self.rtcal / t:.3g} Tari outside 2.5-3.0")
        if self.trcal_s is not None and not 1.1 * self.rtcal * (1 - 1e-9) <= self.trcal_s <= 3.0 * self.rtcal * (1 + 1e-9):
            p.append(f"TRcal {self.trcal_s / self.rtcal:.3g} RTcal outside 1.1-3.0")
        if not 0.8 - 1e-9 <= self.depth <= 1.0 + 1e-9:
            p.append(f"depth {self.depth:.3g} outside 0.8-1.0")
        if abs(self.delimiter_s - DELIMITER_S) > 0.05 * DELIMITER_S + 1e-12:
            p.append(f"delimiter {self.delimiter_s * 1e6:.3g} us outside 12.5 us +-5 %")
        return p


def pie_symbol_lengths(bits: BitsLike, timing: PieTiming, preamble: bool) -> np.ndarray:
    """Symbol lengths (s) after the delimiter: data-0, RTcal, [TRcal], then one per bit."""
    b = as_bits(bits)
    head = [timing.tari_s, timing.rtcal]
    if preamble:
        if timing.trcal_s is None:
            raise ValueError("a Query preamble needs trcal_s (use PieTiming.with_blf)")
        head.append(float(timing.trcal_s))
    return np.concatenate([head, np.where(b == 1, timing.data1_s, timing.tari_s)])


def pie_edges(bits: BitsLike, timing: PieTiming, preamble: bool) -> Tuple[np.ndarray, np.ndarray]:
    """Low intervals (fall times, rise times) in seconds from the delimiter's falling edge.

    Pulse 0 is the delimiter [0, delimiter); each symbol of length L ending at cumulative
    time T has its low pulse [T - PW, T). Times are cumulative sums (no per-symbol rounding).
    """
    lengths = pie_symbol_lengths(bits, timing, preamble)
    ends = timing.delimiter_s + np.cumsum(lengths)
    falls = np.concatenate([[0.0], ends - timing.pw])
    rises = np.concatenate([[timing.delimiter_s], ends])
    return falls, rises


@dataclass(frozen=True)
class PieWaveform:
    """A synthesised command envelope. ``samples``: float64 amplitude (1 high, 1-depth low) at
    ``rate``; ``start``/``end``: fractional sample positions (index 0 = samples[0]) of the
    delimiter's falling edge and of the last symbol's end; ``falls``/``rises``: every low
    pulse's edges, same units."""

    samples: np.ndarray
    rate: float
    start: float
    end: float
    falls: np.ndarray
    rises: np.ndarray


def _step(x: np.ndarray) -> np.ndarray:
    """Raised-cosine step from 0 (x <= -1/2) to 1 (x >= 1/2), 0.5 at x = 0."""
    return np.where(x <= -0.5, 0.0, np.where(x >= 0.5, 1.0, 0.5 * (1.0 + np.sin(np.pi * np.clip(x, -0.5, 0.5)))))


def pie_waveform(bits: BitsLike, rate: float, timing: PieTiming, preamble: bool,
                 lead_s: float = 50e-6, tail_s: float = 50e-6, t0_s: Optional[float] = None,
                 edges: str = "area") -> PieWaveform:
    """Envelope of one command at ``rate`` samples/s (any rate, fractional samples per symbol).

    ``t0_s``: time of the delimiter's falling edge after samples[0] (default ``lead_s``; may
    be fractional in samples). Edge times are exact cumulative sums; how they reach the
    samples (sample n is at time n / rate):

    * ``rise_s`` > 0: each edge is a raised cosine of that duration centred on its time;
    * ``edges="area"`` (default): sample n holds the fraction of [n - 1/2, n + 1/2) / rate
      that is low (an ideal edge, band-limited by the sample hold; the mid-level crossing
      is at the exact edge time);
    * ``edges="hard"``: sample n is low when fall <= n / rate < rise (two levels only; each
      edge is rounded up to the next sample).
    """
    if edges not in ("area", "hard"):
        raise ValueError(f"edges must be 'area' or 'hard', got {edges!r}")
    rate = float(rate)
    t0 = lead_s if t0_s is None else float(t0_s)
    falls, rises = pie_edges(bits, timing, preamble)
    falls = falls + t0
    rises = rises + t0
    t_end = rises[-1] + tail_s
    n = int(np.ceil(t_end * rate)) + 1  # +1: the sample straddling the final edge
    low = np.zeros(n)
    half = 0.5 * timing.rise_s
    for tf, tr in zip(falls, rises):  # loop over pulses, vectorized over their samples
        i0 = max(0, int(np.floor((tf - half) * rate)))
        i1 = min(n, int(np.ceil((tr + half) * rate)) + 1)
        t = np.arange(i0, i1) / rate
        if timing.rise_s > 0:
            g = _step((t - tf) / timing.rise_s) - _step((t - tr) / timing.rise_s)
        elif edges == "area":
            n_idx = np.arange(i0, i1, dtype=float)
            g = np.clip(np.minimum(n_idx + 0.5, tr * rate) - np.maximum(n_idx - 0.5, tf * rate), 0.0, 1.0)
        else:
            g = ((t >= tf) & (t < tr)).astype(float)
        low[i0:i1] = np.maximum(low[i0:i1], g)
    env = 1.0 - timing.depth * low
    return PieWaveform(samples=env, rate=rate, start=t0 * rate, end=rises[-1] * rate,
                       falls=falls * rate, rises=rises * rate)


def pie_command_waveform(command, rate: float, timing: PieTiming, **kw) -> PieWaveform:
    """Waveform of a command builder from :mod:`dsp.gen2.commands` (Query gets the preamble)."""
    return pie_waveform(command.bits(), rate, timing, preamble=(command.NAME == "Query"), **kw)


# =========================================================================== decoder
@dataclass(frozen=True)
class PieCommand:
    """One decoded PIE frame. Positions are fractional envelope sample indices (see module doc):
    ``start`` delimiter falling edge, ``end`` rising edge ending the last symbol. Durations in
    samples: ``delimiter`` (low width), ``tari`` (data-0 length), ``rtcal``, ``trcal`` (None
    without preamble), ``pw`` (mean low-pulse width of the symbols). ``high``/``low``:
    envelope levels; ``depth`` = 1 - low / high. ``symbols``: each data symbol's length.
    ``margin``: min over symbols of |symbol - RTcal / 2| / (RTcal - 2 Tari) (0.5 when ideal;
    near 0: a bit may be wrong; for a low-rate frame also bounded by its fit margin).
    ``lowrate``: True when the frame came from the low-rate (cumulative deficit) path.
    ``evidence``: nats by which the frame's pulses stand above its measured noise beyond the
    union bound of noise frames (see module doc; NaN for frames of more than 18 bits, or when
    not measurable)."""

    start: float
    end: float
    bits: str
    preamble: bool
    delimiter: float
    tari: float
    rtcal: float
    trcal: Optional[float]
    pw: float
    high: float
    low: float
    depth: float
    symbols: Tuple[float, ...] = field(default=(), repr=False)
    margin: float = 0.5
    lowrate: bool = False
    evidence: float = math.nan


def _sliding_max(a: np.ndarray, before: int, after: int, c0: int, c1: int) -> np.ndarray:
    """out[k] = max a[c - before .. c + after] (window clipped to ``a``) for c = c0 .. c1 - 1.

    Exact (van Herk / Gil-Werman: running maxima forward and backward inside blocks of the
    window length, a few array operations whatever the window)."""
    w = before + after + 1
    n_out = c1 - c0
    lo = c0 - before                        # window of output k: padded[lo + k .. lo + k + w - 1]
    hi = c1 - 1 + after + 1                 # one past the last element any window reads
    nb = -(-(hi - lo) // w)
    s = np.full(nb * w, -np.inf)
    a0, a1 = max(lo, 0), min(hi, a.size)
    if a1 > a0:
        s[a0 - lo:a1 - lo] = a[a0:a1]
    S = s.reshape(nb, w)
    g = np.maximum.accumulate(S, axis=1).ravel()
    h = np.maximum.accumulate(S[:, ::-1], axis=1)[:, ::-1].ravel()
    return np.maximum(h[:n_out], g[w - 1:w - 1 + n_out])


def _mean(a: np.ndarray) -> float:
    """Correctly rounded mean (math.fsum): independent of memory layout and SIMD summation order,
    so results are bit-identical for any chunking."""
    return math.fsum(a.tolist()) / a.size


# PieCommand fields in the order of the rows of _measure's "vals"
_VAL_KEYS = ("start", "end", "delimiter", "tari", "rtcal", "trcal", "pw", "high", "low", "depth", "margin", "lowrate",
             "evidence")
_new = object.__new__
_setattr = object.__setattr__

# pulse tuple fields
_TF, _TR, _LOW, _HIGH = 0, 1, 2, 3


# candidate status in the parser
_REJECT, _FAST, _SLOW = 0, 1, 2


class PieDecoder:
    """Streaming PIE decoder over a real envelope (|x| of the carrier) at ``rate`` samples/s.

    ``push(env)`` takes the next contiguous envelope samples and returns the commands that
    are complete; ``flush()`` ends the stream; ``reset(start_index)`` forgets everything and
    numbers the next sample ``start_index``. Output is identical for any chunking.

    Options: ``min_depth``: minimum (high - low) / high for a pulse (0.5; Gen2 requires 0.8);
    ``block_s``: level-tracking block (100 us); ``tari_range_s``: accepted Tari (5-30 us,
    i.e. 6.25-25 us with 20 % margin); ``check_absolute``: False to accept any Tari (a file
    of unknown sample rate: pass ``rate=1`` and ``block_samples``); ``floor_frac``: a block
    counts as carrier only if its maximum exceeds this fraction of the largest block maximum
    of the last ~25 ms (rejects noise when the carrier is off); ``min_pulse_s``: low pulses
    narrower than this (1 us; Gen2 PW >= 2 us) are noise glitches and ignored (only with
    ``check_absolute``).
    """

    HISTORY_BLOCKS = 256
    FAST_PARSE = True    # False: every candidate through the one-pulse-at-a-time parser (tests)
    DATA1_TOL = 0.25     # mean data-1 within this many Tari of RTcal - Tari
    MIN_DELIM_PW = 0.7   # the delimiter is at least this many PW wide (12.5 us; PW <= 0.525 Tari <= 13.1 us)

    def __init__(self, rate: float, min_depth: float = 0.5, block_s: float = 100e-6,
                 tari_range_s: Tuple[float, float] = (5e-6, 30e-6), check_absolute: bool = True,
                 block_samples: Optional[int] = None, floor_frac: float = 0.2, start_index: int = 0,
                 min_pulse_s: Optional[float] = 1.0e-6, evidence_target: Optional[float] = None):
        self.rate = float(rate)
        self.min_depth = float(min_depth)
        self.B = int(block_samples) if block_samples else max(4, int(round(block_s * self.rate)))
        self.check_absolute = bool(check_absolute)
        self.tari_lo = tari_range_s[0] * self.rate
        self.tari_hi = tari_range_s[1] * self.rate
        self.floor_frac = float(floor_frac)
        # delimiter (12.5 us nominal) as measured on a possibly band-limited envelope
        self.delim_lo, self.delim_hi = 0.4 * DELIMITER_S * self.rate, 2.5 * DELIMITER_S * self.rate
        # accepted delimiter width of a complete frame (samples), with check_absolute
        # (Gen2: 12.5 us +-5 %; the margin covers edge measurement at low rates and band-limited
        # envelopes: the real ibk23 capture measures 10.9-14.9 us)
        self.delim_spec = (DELIM_SPEC[0] * DELIMITER_S * self.rate, DELIM_SPEC[1] * DELIMITER_S * self.rate)
        # low pulses narrower than this (samples) are noise glitches and dropped (0: keep all)
        self.min_pulse = float(min_pulse_s) * self.rate if (min_pulse_s and check_absolute) else 0.0
        # longest wait for the data-0 / RTcal pulses after a delimiter (samples)
        self.max_head_wait = (12.5e-6 * 1.2 + 4.5 * tari_range_s[1]) * self.rate if check_absolute else 4.0 * self.B
        # the low-rate (cumulative deficit) path: only with absolute checks, at rates where a Gen2
        # PW (>= 2 us) can span fewer than LOW_PW_TRIGGER samples (below 1 MS/s; at and above it
        # the trigger path decodes every PW, and the 2 MS/s Gen2 budget pays nothing for it)
        self.lowrate = self.check_absolute and GEN2_MIN_PW_S * self.rate < LOW_PW_TRIGGER
        # carrier kept before the first pending pulse (frame_evidence reads RTcal before a delimiter)
        self._ev_scale = self.rate if check_absolute else 4.0 * self.B / 100e-6
        self._ev_pre = max(st[0] for st in EVIDENCE_STAGES) * self._ev_scale
        self._post_need = max(st[5] for st in EVIDENCE_STAGES)      # carrier after a frame (RTcal)
        self._range_q = range_quantile(self.B, EVIDENCE_RANGE_P / EVIDENCE_BLOCKS)
        self._ln_tests = math.log(1 + len(EVIDENCE_STAGES))
        self._delim_free = (self.delim_spec[1] - self.delim_spec[0]) if self.check_absolute else 4.0 * self.B
        self._tari_span = (self.tari_hi - self.tari_lo) if self.check_absolute else None
        self.evidence_target = math.log(self.rate * 3600.0) if evidence_target is None else float(evidence_target)
        self._pre_keep = max(3.3 * self.tari_hi if check_absolute else 4.0 * self.B, self._ev_pre) + EVIDENCE_GUARD + 8
        #: command heads whose relative timing is PIE but whose Tari or delimiter is outside
        #: Gen2's (check_absolute): {fall position: (Tari, delimiter)} in envelope samples, the
        #: first OFF_SPEC_KEEP since the decoder was made (kept across reset and flush: a reader
        #: at another rate, or a capture with a wrong sample rate)
        self.off_spec: dict = {}
        self.reset(start_index)

    # ------------------------------------------------------------------ state
    def reset(self, start_index: int = 0) -> None:
        """Forget all state; the next pushed sample has index ``start_index``."""
        self._s0 = int(start_index)
        self._buf = np.zeros(0, dtype=np.float32)
        self._buf0 = self._s0
        self._next_block = self._s0 // self.B        # first block whose stats are not known
        self._bfirst = self._next_block               # block number of _bmax[0]
        self._bmax = np.zeros(0)
        self._bmin = np.zeros(0)
        self._scan = self._s0                          # next sample to run the trigger on
        self._state = 1                                # +1 high, -1 low
        self._open: Optional[Tuple[float, int]] = None  # (fall position, fall index) of a pulse in progress
        self._last_rise_k: Optional[int] = None
        self._P = np.zeros((0, 4))                     # pending pulses: fall, rise, low mean, high mean
        self._prev_rise: Optional[float] = None        # rise of the pulse before _P[0]
        self._last_end = -math.inf                     # end of the last reported frame

    # ------------------------------------------------------------------ public
    def push(self, env: np.ndarray) -> List[PieCommand]:
        """Decode the next contiguous envelope samples; the commands now complete."""
        return [self._command(m, r) for m, r in self._push(env)]

    def flush(self) -> List[PieCommand]:
        """End the stream: the remaining commands; the decoder is reset after the last sample."""
        return [self._command(m, r) for m, r in self._flush()]

    def push_frames(self, env) -> List[Tuple[list, str]]:
        """As :meth:`push`, each command given as ``(row, bits)`` without building a
        ``PieCommand``: ``row`` lists the floats start, end, delimiter, tari, rtcal, trcal (NaN
        without preamble), pw, high, low, depth, margin (``PieCommand`` units), lowrate (1.0 for a
        frame of the low-rate path, else 0.0), evidence (nats, NaN for frames of > 18 bits); ``bits`` is the
        '0'/'1' text (the symbols are not given). ``env`` may also be a list of consecutive
        envelope pieces (the same as pushing their concatenation, one copy fewer)."""
        return [self._frame(m, r) for m, r in self._push(env)]

    def flush_frames(self) -> List[Tuple[list, str]]:
        """As :meth:`flush`, frames as in :meth:`push_frames`."""
        return [self._frame(m, r) for m, r in self._flush()]

    def _push(self, env) -> list:
        # env: one array or a list/tuple of consecutive pieces (joined to the held tail in one
        # concatenation: the pieces are copied once)
        pieces = list(env) if isinstance(env, (list, tuple)) else [env]
        for k, e in enumerate(pieces):
            e = np.asarray(e, dtype=np.float32).ravel()
            # float32 sum: an overflow to inf only sends a finite envelope through the (exact) slow path
            if e.size and not np.isfinite(e.sum()):
                # non-finite samples carry no envelope: NaN is ignored by the level statistics and
                # never crosses a threshold (a low pulse holding NaN samples stays low)
                e = np.where(np.isfinite(e), e, np.float32(np.nan))
            pieces[k] = e
        if self._buf.size:
            pieces.insert(0, self._buf)
        pieces = [e for e in pieces if e.size]
        if len(pieces) == 1:
            self._buf = pieces[0] if pieces[0] is self._buf else pieces[0].copy()
        elif pieces:
            self._buf = np.concatenate(pieces)
        end = self._buf0 + self._buf.size
        self._update_blocks(end // self.B)
        ready = max(self._scan, min(end, (self._next_block - 1) * self.B))
        self._run_trigger(ready, final=False)
        out = self._parse(final=False)
        self._add_evidence(out)
        self._trim()
        return out

    def _flush(self) -> list:
        end = self._buf0 + self._buf.size
        if end > self._next_block * self.B:
            self._update_blocks(-(-end // self.B), partial_end=end)
        self._run_trigger(end, final=True)
        out = self._parse(final=True)
        self._add_evidence(out)
        self.reset(end)
        return out

    def _bound_column(self, start, delim, tari, rtcal, trcal, pw, high, low, nbits) -> np.ndarray:
        """The evidence column of :meth:`_measure`'s rows: :func:`evidence_bound` (the frame's
        measured levels against the noise bound from the range of the level-tracking block before
        its delimiter) less ln(number of tests), for frames of at most EVIDENCE_MAX_BITS bits;
        NaN for longer frames. Frames below ``evidence_target`` are measured by
        :meth:`_add_evidence` once accepted."""
        nbits = np.asarray(nbits)
        out = np.full(nbits.size, np.nan)
        sel = nbits <= EVIDENCE_MAX_BITS
        if not sel.any():
            return out
        # the quietest of the EVIDENCE_BLOCKS level blocks before the delimiter's block (a tag
        # reply or the previous command widens the others); the bound's p is shared among them
        b0 = np.floor(start[sel] / self.B).astype(np.int64) - 1 - self._bfirst
        rng_ = np.full(b0.size, np.inf)
        for j in range(EVIDENCE_BLOCKS):
            bi = b0 - j
            ok = (bi >= 0) & (bi < self._bmax.size)
            if self._bmax.size:
                bi = np.clip(bi, 0, self._bmax.size - 1)
                rng_ = np.fmin(rng_, np.where(ok, self._bmax[bi] - self._bmin[bi], np.inf))
        rng_[~np.isfinite(rng_)] = np.nan
        vals = np.stack([start[sel], start[sel], delim[sel], tari[sel], rtcal[sel], trcal[sel], pw[sel],
                         high[sel], low[sel]], axis=1)
        b = evidence_bound(vals, nbits[sel], rng_, self._range_q, self._delim_free, self._tari_span)
        out[sel] = np.where(b == b, b, -np.inf) - self._ln_tests
        return out

    def _add_evidence(self, out: list) -> None:
        """Complete the evidence column (nats, see :func:`frame_evidence`) of the accepted frames
        whose cheap bound (:meth:`_bound_column`; -inf for low-rate frames) is below
        ``evidence_target``: the EVIDENCE_STAGES of :func:`frame_evidence` in turn, until one
        clears it (their samples are still in the buffer: :meth:`_trim` keeps the carrier before
        the first pending pulse). The value is the largest of the tests, less ln(number of
        tests). Frames of more than EVIDENCE_MAX_BITS bits keep NaN."""
        if not out:
            return
        rows = [m["vals"][r] for m, r in out]
        target = self.evidence_target
        todo = [i for i, row in enumerate(rows) if row[12] < target]
        if todo:
            after = np.array([rows[i - 1][1] if i else self._last_end for i in todo])
            bits = [out[i][0]["bits"][out[i][0]["offs"][out[i][1]]:out[i][0]["offs"][out[i][1] + 1]] for i in todo]
            sub = [rows[i] for i in todo]
            ev = np.array([row[12] for row in sub]) + self._ln_tests
            idx = np.arange(len(todo))
            for stage in EVIDENCE_STAGES:
                pre_s, budget = stage[0], stage[1:]
                e2 = frame_evidence(self._buf, self._buf0, [sub[k] for k in idx], [bits[k] for k in idx],
                                    self._delim_free, pre_s * self._ev_scale, *budget, after=after[idx],
                                    tari_span=self._tari_span)
                ev[idx] = np.fmax(ev[idx], e2)
                idx = idx[~(ev[idx] - self._ln_tests >= target)]
                if not idx.size:
                    break
            for row, e in zip(sub, (ev - self._ln_tests).tolist()):
                row[12] = e
        self._last_end = rows[-1][1]

    # ------------------------------------------------------------------ level tracking
    def _update_blocks(self, upto_block: int, partial_end: Optional[int] = None) -> None:
        """Compute max/min of blocks [next_block, upto_block) (the last may end at partial_end)."""
        nb = self._next_block
        if upto_block <= nb:
            return
        lo = max(nb * self.B, self._s0)
        hi = min(upto_block * self.B, partial_end if partial_end is not None else upto_block * self.B)
        seg = self._buf[lo - self._buf0:hi - self._buf0]
        if seg.size == 0:
            return
        got = None
        if lo == nb * self.B and (upto_block - nb - 1) * self.B < seg.size:   # whole blocks from lo
            got = _native.block_minmax(seg, self.B, upto_block - nb)
        if got is not None:
            bmax, bmin = got
        else:
            # block boundaries inside seg
            edges = np.arange(nb + 1, upto_block) * self.B - lo
            starts = np.concatenate([[0], edges]).astype(np.intp)      # reduceat's index type
            bmax = np.fmax.reduceat(seg, ix(starts))          # fmax/fmin: NaN samples are ignored
            bmin = np.fmin.reduceat(seg, ix(starts))
        self._bmax = np.concatenate([self._bmax, bmax])
        self._bmin = np.concatenate([self._bmin, bmin])
        self._next_block = upto_block

    def _levels(self, b0: int, b1: int):
        """Per-block (high, low, carrier floor) for blocks b0..b1-1 (stats must be known for b0-1..b1).

        high/low: max/min over the block and its two neighbours; floor: ``floor_frac`` x the
        largest block maximum over blocks b - HISTORY .. b + 1."""
        n = self._bmax.size
        i0, i1 = b0 - self._bfirst, b1 - self._bfirst
        if i0 < 0 or i1 > n:                    # not expected: stats always cover the region
            raise RuntimeError("PIE level statistics do not cover the trigger region")
        bmax, bmin = self._bmax, self._bmin
        lo_i, hi_i = max(0, i0 - 1), min(n, i1 + 1)
        pm = bmax[lo_i:hi_i]
        pn = bmin[lo_i:hi_i]
        if i0 == 0:
            pm = np.concatenate([[-np.inf], pm])
            pn = np.concatenate([[np.inf], pn])
        if i1 == n:
            pm = np.concatenate([pm, [-np.inf]])
            pn = np.concatenate([pn, [np.inf]])
        nb = i1 - i0
        hi = np.maximum(np.maximum(pm[:nb], pm[1:nb + 1]), pm[2:nb + 2])
        lo = np.minimum(np.minimum(pn[:nb], pn[1:nb + 1]), pn[2:nb + 2])
        H = self.HISTORY_BLOCKS
        f0 = max(0, i0 - H)
        seg = bmax[f0:min(n, i1 + 1)]
        # floor of block b = floor_frac x max bmax[b - H .. b + 1] (clipped to the known blocks)
        floor = self.floor_frac * _sliding_max(seg, H, 1, i0 - f0, i1 - f0)
        return hi, lo, floor

    # ------------------------------------------------------------------ trigger
    EDGE_SEARCH = 64   # samples searched back from a trigger point for the edge-level crossing

    def _run_trigger(self, ready: int, final: bool) -> None:
        """Run the Schmitt trigger over [scan, ready) and append the completed low pulses.

        Only blocks whose levels make them *valid* (high - low >= min_depth x high and a
        carrier above the floor) can hold a low state; the per-sample trigger runs on runs of
        valid blocks only (vectorized within each run), so carrier and tag-reply stretches
        cost one pass of block statistics. The look-back region (up to 5 blocks before
        ``scan``) serves edge interpolation and level means, so every pulse depends on its
        own neighbourhood, never on where chunks were cut.
        """
        a, b = self._scan, ready
        if b <= a:
            return
        B = self.B
        L = min(5 * B, a - self._buf0)
        a0 = a - L
        b0, b1 = a0 // B, -(-b // B)
        hi_b, lo_b, fl_b = self._levels(b0, b1)
        d_b = hi_b - lo_b
        valid_b = (d_b >= self.min_depth * hi_b) & (hi_b >= fl_b) & (hi_b > 0)
        fall_b = (lo_b + FALL_FRAC * d_b).astype(np.float32)     # compared with float32 samples
        rise_b = (lo_b + RISE_FRAC * d_b).astype(np.float32)
        edge_b = lo_b + EDGE_FRAC * d_b
        x = self._buf[a0 - self._buf0:b - self._buf0]       # region [a0, b), relative index r = abs - a0
        ta = a // B - b0                                     # first trigger block (relative)
        vt = valid_b[ta:]
        state = self._state
        self._scan = b
        if state == 1 and not vt.any():
            return
        # --- trigger over whole blocks: the valid blocks, the block after each valid run (forced
        # high: an invalid block ends any low pulse) and, with a pulse open, the first block
        tb0 = a // B
        sel_b = vt.copy()
        sel_b[1:] |= vt[:-1]
        if state == -1:
            sel_b[0] = True
        # trigger sample q (block q // B) is x[q + xoff]; present for q in [qlo, qhi) (NaN elsewhere)
        xoff = tb0 * B - a0
        pre = a - tb0 * B
        qhi = b - tb0 * B
        qlo = 0 if (pre <= L and qhi == vt.size * B) else pre
        W = min(self.EDGE_SEARCH, B)
        got = _native.trigger(x, xoff, qlo, qhi, B, sel_b, vt, fall_b[ta:], rise_b[ta:], edge_b, ta, W, float(a0),
                              state)
        if got is not None:
            q, kinds, pos, self._state = got
            trans = q + xoff
        else:
            found = self._trigger_numpy(x, xoff, qlo, qhi, sel_b, vt, fall_b[ta:], rise_b[ta:], edge_b[ta:], W,
                                        a0, state)
            if found is None:
                return
            trans, kinds, pos = found
        if trans.size == 0:
            return
        # --- pair falls with rises (they alternate); a leading rise closes the carried pulse
        fall_k, fall_t = trans[kinds == -1], pos[kinds == -1]
        rise_k, rise_t = trans[kinds == 1], pos[kinds == 1]
        f_t, f_k, r_t, r_k = [], [], [], []
        ri = 0
        if kinds[0] == 1:
            if self._open is not None:
                f_t, f_k = [self._open[0]], [self._open[1] - a0]
                r_t, r_k = [rise_t[0]], [rise_k[0]]
            ri = 1
        n_pairs = min(fall_k.size, rise_k.size - ri)
        tf = np.concatenate([np.array(f_t, float), fall_t[:n_pairs]])
        kf = np.concatenate([np.array(f_k, np.int64), fall_k[:n_pairs]])
        tr = np.concatenate([np.array(r_t, float), rise_t[ri:ri + n_pairs]])
        kr = np.concatenate([np.array(r_k, np.int64), rise_k[ri:ri + n_pairs]])
        self._open = (float(fall_t[-1]), int(fall_k[-1] + a0)) if kinds[-1] == -1 else None
        # previous rise of every pulse (start of its high-level segment)
        last_r = -10 ** 15 if self._last_rise_k is None else self._last_rise_k - a0
        all_r = np.concatenate([[last_r], rise_k])
        prev_r = all_r[np.searchsorted(all_r, kf, side="left") - 1] if kf.size else kf
        if rise_k.size:
            self._last_rise_k = int(rise_k[-1] + a0)
        if tf.size == 0:
            return
        # --- level means over interior samples (one excluded at each end): the high segment
        # before each fall and the low pulse, in one pass (segment sums depend on the segment's
        # own samples only, not on where the region started)
        w = 4 * B
        hs0 = np.maximum(np.maximum(prev_r, kf - w), 0)
        ls0, ls1 = np.maximum(kf, kr - w), kr
        hs1 = kf

        def inner(s0, s1):
            s0 = np.maximum(s0, 0)
            ins = s1 - s0 > 2
            return np.where(ins, s0 + 1, s0), np.where(ins, s1 - 1, s1)

        h0, h1 = inner(hs0, hs1)
        l0, l1 = inner(ls0, ls1)
        idx = np.minimum(np.maximum(np.column_stack([h0, h1, l0, l1]).ravel(), 0), x.size)
        sums = _native.segment_sums(x, idx[0::2], idx[1::2])     # high, low segment of each pulse
        if sums is None:
            if idx.size and idx.max() >= x.size:
                xs_ = np.concatenate([x, np.zeros(1, x.dtype)])
            else:
                xs_ = x
            sums = np.add.reduceat(xs_, ix(idx))[0::2].astype(np.float64)   # float32 sums (a casting reduceat is slow)
        nh, nl = h1 - h0, l1 - l0
        high = np.full(nh.size, np.nan)
        np.divide(sums[0::2], nh, out=high, where=nh > 0)
        low = np.full(nl.size, np.nan)
        np.divide(sums[1::2], nl, out=low, where=nl > 0)
        new = np.column_stack([tf, tr, low, high])
        if self.min_pulse > 0:            # noise glitches: narrower than any PIE low pulse (PW >= 2 us)
            new = new[(tr - tf) >= self.min_pulse]
        self._P = np.concatenate([self._P, new]) if self._P.size else new

    def _trigger_numpy(self, x, xoff, qlo, qhi, sel_b, vt, fall_t, rise_t, edge_t, W, a0, state):
        """numpy Schmitt trigger and edge search of :meth:`_run_trigger` (the fallback of
        :func:`dsp.native.pie.trigger`, same values): the scanned blocks ``sel_b`` (per trigger
        block, like ``vt``, ``fall_t``/``rise_t`` (float32) and ``edge_t``) as rows of B
        samples, trigger sample q being ``x[q + xoff]`` for q in [qlo, qhi) (NaN elsewhere).
        Returns (transitions as x indices, kinds -1/+1, edge positions as absolute indices)
        and updates ``_state``; None when nothing changes state."""
        B = self.B
        nt = vt.size
        rows = np.flatnonzero(sel_b)
        if rows.size == 0:
            return None
        nr = rows.size
        if qlo == 0 and qhi == nt * B:
            xr = x[xoff:xoff + nt * B]
        else:
            xr = np.full(nt * B, np.nan, dtype=np.float32)
            xr[qlo:qhi] = x[qlo + xoff:qhi + xoff]
        X = xr.reshape(nt, B)[rows]
        ev = (X > rise_t[rows][:, None]).view(np.int8) - (X < fall_t[rows][:, None]).view(np.int8)
        forced = ~vt[rows]
        if forced.any():
            ev[forced] = (X[forced] == X[forced]).view(np.int8)
        e = np.empty(nr * B + 1, dtype=np.int8)
        e[0] = state
        e[1:] = ev.ravel()
        c = np.flatnonzero(e[1:] != e[:-1]) + 1
        cv = e[c]
        nzc = cv != 0
        c, cv = c[nzc], cv[nzc]
        if c.size == 0:
            return None
        prevv = np.empty_like(cv)
        prevv[0] = state
        prevv[1:] = cv[:-1]
        chg = cv != prevv
        self._state = int(cv[-1])
        f = c[chg] - 1
        kinds = cv[chg]
        if f.size == 0:
            return None
        trans = (rows[f // B] * B + f % B + xoff).astype(np.int64)   # x indices
        # --- edge positions: last crossing of the edge level m at or before each trigger index
        pos = (trans + a0).astype(float)   # absolute positions (integer part exact: chunk-independent)
        falling = kinds == -1
        m_k = edge_t[(trans - xoff) // B]     # one edge level per edge: the level at its trigger sample
        active = np.arange(trans.size)
        for o in range(W + 1):            # step back one sample at a time; most edges resolve at o <= 2
            if active.size == 0:
                break
            j = trans[active] - o
            inside = j >= 1
            jc = np.maximum(j, 1)
            mm = m_k[active]
            y1, y0 = x[jc], x[jc - 1]
            fa = falling[active]
            hit = np.where(fa, (y0 >= mm) & (y1 < mm), (y0 < mm) & (y1 >= mm)) & inside
            if hit.any():
                hh = active[hit]
                y0h, y1h, mh = y0[hit].astype(float), y1[hit].astype(float), mm[hit]
                pos[hh] = (j[hit] - 1 + a0) + np.minimum(np.maximum((y0h - mh) / (y0h - y1h), 0.0), 1.0)
            active = active[~hit & inside]
        return trans, kinds, pos

    def _trim(self) -> None:
        keep_from = min(self._scan - 5 * self.B - 2, self._next_block * self.B,
                        int(self._scan - self.EDGE_SEARCH - self._pre_keep) - 2)
        if self._P.shape[0]:
            # the low-rate path reads the envelope of a pending frame from its delimiter on, and
            # frame_evidence the carrier up to RTcal (<= 3.3 x the largest Tari) before it
            keep_from = min(keep_from, int(math.floor(self._P[0, _TF] - self._pre_keep)) - 4)
        keep_from = max(keep_from, self._buf0)
        if keep_from > self._buf0:
            self._buf = self._buf[keep_from - self._buf0:]
            self._buf0 = keep_from
        # block statistics: the trigger needs blocks (scan block - HISTORY - 6) onwards
        drop = (self._scan // self.B - self.HISTORY_BLOCKS - 8) - self._bfirst
        if drop > 0:
            self._bmax = self._bmax[drop:]
            self._bmin = self._bmin[drop:]
            self._bfirst += drop

    # ------------------------------------------------------------------ parser
    MAX_PULSES = 600   # longest command considered: Select with a 255-bit mask is ~330 symbols

    def _closed_after(self, t_fall_prev: float, span: float, final: bool) -> bool:
        """True when no pulse can still fall before ``t_fall_prev + span`` (all scanned, or final)."""
        if final:
            return True
        if self._open is not None:
            return self._open[0] >= t_fall_prev + span
        return self._scan - 2 > t_fall_prev + span

    def _parse(self, final: bool) -> list:
        """Group the pending pulses into frames, measure and validate them; the accepted frames
        as (measurement dict, row) pairs.

        Every pulse ``i`` is a candidate delimiter. Its *structure* (TRcal pulse, symbol pulses)
        comes from :meth:`_fast_structures` (all candidates at once) or, for the few it cannot
        settle (a narrow glitch pulse to skip, a frame reaching the end of the pending pulses,
        the first pulse), from :meth:`_slow_structure`; both give the same structure. Frames are
        then measured and validated by :meth:`_measure` (vectorized over frames), and accepted
        in order, a frame starting inside an accepted one being skipped.
        """
        P = self._P
        n = P.shape[0]
        if n == 0:
            return []
        status, fast = self._fast_structures(P, final)
        gate = self._lowrate_gate(P) if self.lowrate else None
        keep = status != _REJECT
        lr_set = frozenset()
        if gate is not None and gate.any():
            keep = keep | gate
            lr_set = frozenset(np.flatnonzero(gate).tolist())
        cand = np.flatnonzero(keep).tolist()
        if not cand:
            self._consume(P, n)
            return []
        meas_fast = self._measure(P, *fast) if fast is not None else None
        fast_row = {}
        if fast is not None:
            for r, i in enumerate(fast[0].tolist()):
                fast_row[i] = r
        lr_res = {}
        if lr_set:
            # the low-rate frames of every candidate that may need one, decoded together; not
            # those inside a trigger frame that needs no low-rate decoding (the pulses of a
            # frame with wide pulses pass the gate too, and are skipped below; a candidate left
            # out but reached is decoded alone, with the same result)
            covered = np.zeros(n + 1, dtype=np.int64)
            trusted = np.zeros(n, dtype=bool)            # valid trigger frame with PW >= LOW_PW_TRIGGER
            if meas_fast is not None:
                ci = fast[0]
                good = meas_fast["trusted"]
                trusted[ci[good]] = True
                np.add.at(covered, ci[good] + 1, 1)
                np.add.at(covered, np.minimum(meas_fast["jend_a"][good], n), -1)
            skip = (np.cumsum(covered[:n]) > 0) | trusted
            lr_res = self._lowrate_many(P, np.flatnonzero(gate & ~skip).tolist(), final)
        accepted = []   # (measurement dict, row)
        nxt = 0
        stop = n
        for i in cand:
            if i < nxt:
                continue
            r = fast_row.get(i)
            meas, row = None, 0
            if r is not None:
                meas, row = meas_fast, r
            elif status[i] != _REJECT:
                st = self._slow_structure(P, i, final)
                if st is _NEED_MORE:
                    stop = i
                    break
                if st is not None:
                    trk, kk, pp = st
                    meas = self._measure(P, np.array([i]), np.array([trk]), np.array(kk, dtype=np.int64),
                                         np.array(pp, dtype=np.int64), np.array([0, len(kk)]))
            ok = meas is not None and meas["valid"][row]
            # few samples per PW: the frame's pulses come from the cumulative deficit instead
            if i in lr_set and (not ok or meas["vals"][row][6] < LOW_PW_TRIGGER):
                lr = lr_res[i] if i in lr_res else self._lowrate(P, i, final)
                if lr is _NEED_MORE:
                    stop = i
                    break
                if lr is not None:
                    meas, row, ok = lr, 0, True
                elif ok and meas["vals"][row][6] < LOW_PW_TRIGGER:
                    ok = False          # pulses this short: the trigger's frame is not trusted
            if not ok:
                continue
            if not final and meas["offs"][row + 1] - meas["offs"][row] <= EVIDENCE_MAX_BITS:
                v = meas["vals"][row]
                if v[1] + max(self._post_need * v[4], 4.0) + EVIDENCE_GUARD + 1.0 >= self._buf0 + self._buf.size:
                    stop = i                # frame_evidence reads carrier after the end: wait for it
                    break
            accepted.append((meas, row))
            nxt = meas["jend"][row]
        self._consume(P, stop)
        return accepted

    def _consume(self, P, i: int) -> None:
        if i:
            self._prev_rise = float(P[i - 1, _TR])
            self._P = P[i:]

    # ------------------------------------------------------------------ low-rate path
    LR_THR = 0.45      # deficit-peak detection level (samples of deficit in a 2-sample window)
    LR_END = 0.5       # a symbol exists when its window holds >= this x the reference pulse mass
    LR_GAIN = 0.7      # timing-loop gain per pulse (early-late correction)
    LR_ALPHA = 0.25    # smoothing of the data-0 / data-1 length estimates per symbol
    LR_MIN_MARGIN = 0.05  # frames with a weaker decision are not reported
    LR_MAX_VAR = 0.1   # largest noise variance of the deficit per sample (fit residual; carrier samples)
    LR_NOISE_K = 20.0  # margin 0.2 needs an SSE gain of >= 0.4 x this x the noise variance

    def _lowrate_gate(self, P) -> np.ndarray:
        """Pulses that may start a low-rate frame: delimiter width within the spec, carrier
        high for >= 2 x the smallest Tari before it, depth >= ``min_depth``."""
        tf, tr, lo, hi = P[:, _TF], P[:, _TR], P[:, _LOW], P[:, _HIGH]
        w = tr - tf
        pr = np.empty(tf.size)
        pr[0] = -np.inf if self._prev_rise is None else self._prev_rise
        pr[1:] = tr[:-1]
        with np.errstate(invalid="ignore"):
            g = (w >= self.delim_spec[0]) & (w <= self.delim_spec[1]) & (tf - pr >= 2.0 * self.tari_lo)
            g &= (hi > 0) & (hi - lo >= self.min_depth * hi)
        return g

    def _lowrate(self, P, i: int, final: bool):
        """The frame whose delimiter is pulse ``i``, decoded from the cumulative deficit; a
        one-frame :meth:`_measure`-style dict, None (no valid frame with PW < ``LOW_PW``
        samples) or ``_NEED_MORE``.

        With the delimiter's levels (``high`` before it, ``low`` inside it), the normalised
        deficit u = (high - env) / (high - low) integrates to exactly PW per low pulse whatever
        the sampling (box-integrated samples, or any unit-DC-gain filter: the mass is only
        spread). I(t), the integral of u from the region start, is exact at sample boundaries
        (sample n covers [n - 1/2, n + 1/2)) and linear inside a sample. See
        :meth:`_lowrate_decode` for the decoding."""
        f0, r0, lo, hi = (float(v) for v in P[i, :4][[_TF, _TR, _LOW, _HIGH]])
        prev = float(P[i - 1, _TR]) if i > 0 else self._prev_rise
        s = int(math.floor(f0)) - 2
        if s < self._buf0:
            return None
        buf_end = self._buf0 + self._buf.size
        avail = buf_end if final else min(buf_end, self._scan - 2)
        scale = 1.0 / (hi - lo)
        n = 256
        while True:
            e = min(avail, s + n)
            seg = self._buf[s - self._buf0:e - self._buf0]
            u = (hi - seg.astype(np.float64)) * scale
            bad = np.flatnonzero(u != u)
            hard = final or bad.size > 0
            if bad.size:
                u = u[:bad[0]]                 # no envelope at a NaN: the frame cannot go past it
            elif final:
                u = np.concatenate([u, np.zeros(64)])   # after the stream: carrier (no pulse)
            try:
                out = self._lowrate_decode(u, s, f0, r0, prev, hi, lo)
            except _More:
                if hard or e >= avail:
                    return None if hard else _NEED_MORE
                n *= 4
                continue
            if out is None:
                return None
            out["jend"] = [int(np.searchsorted(P[:, _TF], out["vals"][0][1], side="right"))]
            return out

    def _lowrate_decode(self, u: np.ndarray, s: int, f0: float, r0: float, prev, hi: float, lo: float):
        """Decode one frame from the deficit ``u`` of samples s, s+1, ... (raises ``_More`` when
        it needs samples past ``u``).

        Head: the data-0 and RTcal pulses are the first two deficit peaks after the delimiter
        (2-sample window mass >= ``LR_THR``, local maximum); each centre is the half-mass point
        of a window symmetric about it that holds no other pulse, PW the window's mass (mean of
        the two). Data: after a pulse at c, windows of width W = min(PW, data-1 - data-0)
        centred at c + data-0 and c + data-1 hold the next pulse's mass (A, B): the bit is
        B > A (a decision independent of the level calibration), the frame ends when neither
        holds ``LR_END`` x the reference mass (the head pulses' mass in such windows). The next
        centre is the predicted one moved by ``LR_GAIN`` x the early-late offset
        PW (L - E) / (2 (L + E)), E, L the masses in [p - PW, p], [p, p + PW]. Symbol lengths
        are centre differences (= fall-to-fall = rise-to-rise); ``margin`` is the smallest
        (winner - loser) / (2 x reference) over the symbols (0.5 ideal). A Query's TRcal pulse
        is the first peak after an RTcal pulse with no data symbol in either window."""
        ul = u.tolist()
        N = len(ul)
        Cl = [0.0]
        Cl += np.cumsum(u).tolist()
        off = 0.5 - s

        def I(t):
            j = t + off
            jf = int(j)
            if jf >= N:
                raise _More
            return Cl[jf] + (j - jf) * ul[jf]

        def cross(a, b, target):
            """first t in [a, b] where I reaches target (b when it never does)."""
            j = int(a + off)
            jb = int(b + off)
            if jb >= N:
                raise _More
            t = a
            while j <= jb:
                if Cl[j + 1] >= target:
                    v = ul[j]
                    t = j - off + ((target - Cl[j]) / v if v > 0 else 0.0)
                    break
                j += 1
            else:
                return b
            return min(max(t, a), b)

        def span(a, b):
            """(half-mass point, mass) of the deficit in [a, b]."""
            ia, ib = I(a), I(b)
            return cross(a, b, 0.5 * (ia + ib)), ib - ia

        def lo_edge(t):
            return math.floor(t + 0.5) - 0.5        # start of the sample holding t

        def hi_edge(t):
            return math.floor(t + 0.5) + 0.5        # end of the sample holding t

        def edges_fit(c, hp_, a, b):
            """centre of a lone pulse of half-width hp_ near c by two Gauss-Newton steps on its
            edges: the samples holding its fall and rise (inside [a, b]) fitted to a pulse of
            unit deficit (each step moves <= 0.3 sample)."""
            for _ in range(2):
                kl = int(math.floor(c - hp_ + 0.5))
                kr = int(math.floor(c + hp_ + 0.5))
                if kl == kr or kl - 0.5 < a or kr + 0.5 > b:
                    break
                if kr - s >= N:
                    raise _More
                ml = min(kl + 0.5, c + hp_) - (c - hp_)          # modelled deficit of those samples
                mr = (c + hp_) - max(kr - 0.5, c - hp_)
                d = 0.5 * ((ul[kr - s] - mr) - (ul[kl - s] - ml))
                c += min(max(d, -0.3), 0.3)
            return c

        def pulse(c, hp_, tari_):
            """a pulse near c of half-width hp_: window from the sample holding its fall (long
            high before it) to the end of the sample holding its rise, at most halfway to the
            next pulse (>= one data-0 later)."""
            return span(lo_edge(c - hp_ - 0.5), min(hi_edge(c + hp_), c + 0.5 * tari_ + 0.5 * hp_))

        thr = self.LR_THR

        def peak(t_from, t_to):
            """first sample n in [t_from, t_to] whose 2-sample mass is a local maximum >= thr."""
            n0 = int(math.ceil(t_from))
            n1 = int(math.floor(t_to))
            j0, j1 = n0 - s, n1 - s
            if j0 < 2 or j1 < j0:
                return None
            if j1 + 2 >= N:
                raise _More
            v = u[j0 - 2:j1 + 3]                     # samples n0 - 2 .. n1 + 2
            m = 0.5 * (v[:-2] + v[2:]) + v[1:-1]     # 2-sample masses of n0 - 1 .. n1 + 1
            k = np.flatnonzero((m[1:-1] >= thr) & (m[1:-1] >= m[:-2]) & (m[1:-1] > m[2:]))
            return None if k.size == 0 else float(n0 + k[0])

        # --- head: data-0 pulse (starts >= 0.475 Tari after the delimiter's rise), RTcal pulse
        # windows end on sample boundaries (where I is exact) in the highs around each pulse
        b0 = math.floor(r0 + 0.5) + 0.5              # end of the sample holding the delimiter's rise
        # data-0 pulse: from b0, the deficit reaches LR_THR, then two quiet samples follow
        jb = int(b0 + off)                           # first sample after b0
        je = jb + int(1.2 * self.tari_hi) + 4
        if je + 3 > N:
            raise _More
        uu = u[jb:je + 3]
        cum = np.cumsum(uu[:-2])
        k = np.flatnonzero(cum >= thr)
        if k.size == 0:
            return None
        q = np.flatnonzero(uu[k[0] + 1:-1] + uu[k[0] + 2:] < _LR_QUIET)
        if q.size == 0:
            return None
        e0 = b0 + k[0] + q[0] + 2.0                  # end of the first quiet sample after the pulse
        c0, m0 = span(b0, e0)
        if not m0 >= thr:
            return None
        tari_e = c0 + 0.5 * m0 - r0
        # RTcal pulse: where the mass counted from the end of the data-0 pulse reaches half
        # the data-0 mass (the carrier is high for >= 1.9 Tari between them)
        a1 = hi_edge(c0 + 0.5 * m0)
        n1 = cross(max(a1, c0 + 1.8 * tari_e), c0 + 3.6 * tari_e + 1.0, I(a1) + 0.5 * m0)
        c1, m1 = pulse(n1, 0.5 * m0, tari_e)
        c1, m1 = pulse(c1, 0.5 * m1, tari_e)
        pw = 0.5 * (m0 + m1)
        if not (0.0 < pw < LOW_PW) or min(m0, m1) < 0.4 * pw or max(m0, m1) > 1.8 * pw:
            return None
        c0 = edges_fit(c0, 0.5 * pw, b0, c0 + 2.0)
        c1 = edges_fit(c1, 0.5 * pw, c1 - 2.0, c1 + 0.5 * tari_e + 0.25 * pw)
        # delimiter edges from its own mass and half-mass point (from the carrier before it to
        # the end of the sample holding its rise)
        cd, md = span(lo_edge(f0 - 1.0), b0)
        if abs(md - (r0 - f0)) < 1.0:
            f0, r0 = cd - 0.5 * md, cd + 0.5 * md
        rtcal = c1 - c0
        # data-0 from the delimiter's rise to the data-0 pulse's rise, within Gen2's RTcal of
        # 2.5-3 Tari (the data symbols refine it; the frame is validated with their mean)
        tari = min(max(c0 + 0.5 * pw - r0, rtcal / 3.0), rtcal / 2.5)
        if prev is not None and f0 - prev < rtcal:
            return None
        if not abs(I(c1 - pw - 0.5) - I(c0 + pw + 0.5)) < 0.5 * pw:        # a pulse between data-0 and RTcal
            return None
        d1 = rtcal - tari
        hp = 0.5 * pw
        # edge smoothing of the envelope (0 for ideal edges integrated by the sample hold; an
        # anti-alias filter spreads them): the box width that best fits the two head pulses
        n_a, n_b = int(math.floor(c0 - hp - 1.5)), int(math.floor(c0 + hp + 2.5))
        n_c, n_d = int(math.floor(c1 - hp - 2.5)), int(math.floor(c1 + hp + 1.5))
        if max(n_b, n_d) - s >= N:
            raise _More
        beta, best = 0.0, math.inf
        for bt in _LR_BETAS:
            e2 = float(((u[n_a - s:n_b - s + 1] - _pulse_cells(n_a, n_b, np.array([c0]), hp, bt)) ** 2).sum()
                       + ((u[n_c - s:n_d - s + 1] - _pulse_cells(n_c, n_d, np.array([c1]), hp, bt)) ** 2).sum())
            if e2 < best:
                beta, best = bt, e2
        lr_gain = self.LR_GAIN

        def step(c, T, D1):
            """ML decision on the pulse after the one at c (data-0 at c + T, data-1 at c + D1,
            or none), over the samples either can touch, the pulse after it being data-0,
            data-1 or none too (it can reach the last samples). None (no pulse) or (bit, centre
            after one Gauss-Newton timing step, margin)."""
            n_lo = int(math.ceil(c + T - hp - 0.5))
            n_hi = int(math.floor(c + D1 + hp + 0.5))
            j0, j1 = n_lo - s, n_hi - s + 1
            if j1 > N:
                raise _More
            obs = u[j0:j1]
            # rows: next pulse data-0 (0..3k-1) / data-1 (3k..6k-1) at each timing offset, with
            # the pulse after it data-0 / data-1 / none (a pulse far before the samples)
            cen = np.empty((_LR_NH, 3))
            cen[:, 0] = c                                                    # the pulse at c
            cen[:-1, 1] = (c + _LR_OFF1) + np.array([T, D1])[_LR_SEL1]
            cen[-1, 1:] = -1e4                                              # last row: no next pulse
            cen[:-1, 2] = cen[:-1, 1] + np.array([T, D1, -1e4])[_LR_SEL2]
            model = _pulse_cells(n_lo, n_hi, cen, hp, beta)
            d = obs - model
            sse = np.einsum("ij,ij->i", d, d)
            k3 = 3 * _LR_OFFS.size
            i0 = int(sse[:k3].argmin())
            i1 = k3 + int(sse[k3:-1].argmin())
            s0, s1, sn = float(sse[i0]), float(sse[i1]), float(sse[-1])
            if not min(s0, s1) < sn:                                         # no pulse (or NaN)
                return None
            one = s1 < s0
            hb, other = (i1, i0) if one else (i0, i1)
            dd = float(((model[hb] - model[other]) ** 2).sum())     # separation of the two fits
            z = model[hb] <= _LR_ZERO                                  # samples the fit calls carrier
            mg = (abs(s1 - s0), dd, min(s0, s1), obs.size, float(np.dot(obs[z], obs[z])), int(z.sum()))
            p = float(cen[hb, 1])
            r = d[hb]
            kl = int(math.floor(p - hp + 0.5)) - n_lo
            kr = int(math.floor(p + hp + 0.5)) - n_lo
            if kl != kr and 0 <= kl < r.size and 0 <= kr < r.size:
                p += lr_gain * min(max(0.5 * float(r[kr] - r[kl]), -0.3), 0.3)
            return one, p, mg

        # --- TRcal (Query preamble): no symbol after the RTcal pulse, a pulse 1.1-3 RTcal later
        c = c1
        trcal = math.nan
        if step(c1, tari, d1) is None:
            aT = hi_edge(c1 + hp)
            nT = cross(max(aT, c1 + d1 + pw), c1 + 3.3 * rtcal + 1.0, I(aT) + hp)
            cT, mT = pulse(nT, hp, tari)
            cT, mT = pulse(cT, 0.5 * mT, tari)
            cT = edges_fit(cT, hp, cT - 2.0, cT + 0.5 * tari + 0.5 * hp)
            if not (0.4 * pw <= mT <= 1.8 * pw) or abs(I(cT - pw - 0.5) - I(c1 + pw + 0.5)) >= 0.5 * pw:
                return None
            trcal = cT - c1
            c = cT
        # --- data symbols: sequential ML decisions
        T, D1 = tari, d1
        alpha = self.LR_ALPHA
        bits: List[bool] = []
        syms: List[float] = []
        worst = math.inf
        fits: List[tuple] = []
        while len(bits) < self.MAX_PULSES:
            st = step(c, T, D1)
            if st is None:
                break
            one, p, mg = st
            L_sym = p - c
            # the symbol's distance from the pivot (as the trigger path's margin)
            mt = abs(L_sym - 0.5 * (T + D1)) / (D1 - T) if D1 > T else 0.0
            worst = min(worst, mt if (L_sym > 0.5 * (T + D1)) == one else 0.0)
            fits.append(mg)
            if one:
                D1 += alpha * (L_sym - D1)
            else:
                T += alpha * (L_sym - T)
            bits.append(one)
            syms.append(L_sym)
            c = p
        nb = len(bits)
        if nb < MIN_BITS or nb >= self.MAX_PULSES:
            return None
        # fit margin of each decision: SSE gain of the chosen bit over the other, in units of
        # their noise-free separation and, so that noise cannot pass for confidence, of
        # LR_NOISE_K x the frame's residual noise variance per sample
        fa = np.array(fits)
        var = float(fa[:, 2].sum() / fa[:, 3].sum())
        # the carrier between the pulses must be clean: mean square deficit where the fit has none
        if not (var <= self.LR_MAX_VAR and fa[:, 4].sum() <= self.LR_MAX_VAR * max(fa[:, 5].sum(), 1.0)):
            return None
        den = np.maximum(fa[:, 1], self.LR_NOISE_K * var)
        worst = min(worst, float((0.5 * fa[:, 0] / np.where(den > 0, den, np.inf)).min()))
        sym = np.array(syms)
        one_a = np.array(bits)
        n1_ = int(one_a.sum())
        nz = nb - n1_
        tari_m = float(sym[~one_a].mean()) if nz else tari
        mean1 = float(sym[one_a].mean()) if n1_ else math.nan
        delim = r0 - f0
        ok = (2.2 * tari_m <= rtcal <= 3.3 * tari_m) and (self.tari_lo <= tari_m <= self.tari_hi)
        ok = ok and (n1_ == 0 or abs(mean1 - (rtcal - tari_m)) <= self.DATA1_TOL * tari_m)
        lo_b = np.where(one_a, 1.2, 0.7) * tari_m
        hi_b = np.where(one_a, 2.5, 1.35) * tari_m
        ok = ok and bool(np.all((sym >= lo_b) & (sym <= hi_b)))
        ok = ok and pw <= 0.8 * tari_m and delim >= self.MIN_DELIM_PW * pw
        ok = ok and self.delim_spec[0] <= delim <= self.delim_spec[1]
        ok = ok and (math.isnan(trcal) or trcal <= 3.3 * rtcal)
        if not ok:
            return None
        end = c + 0.5 * pw
        depth = min(max(1.0 - lo / hi, 0.0), 1.0)
        margin = min(max(worst, 0.0), 0.5)
        if margin < self.LR_MIN_MARGIN:                 # a decision no better than a guess
            return None
        chars = "".join("1" if b else "0" for b in bits)
        return {"valid": [True], "bits": chars, "offs": [0, nb], "sym": syms, "has_tr": [not math.isnan(trcal)],
                "vals": [[float(v) for v in (f0, end, delim, tari_m, rtcal, trcal, pw, hi, lo, depth, margin)]
                         + [1.0, -math.inf if nb <= EVIDENCE_MAX_BITS else math.nan]]}

    # ------------------------------------------------------------------ low-rate path, batched
    LR_BATCH = True    # False: every low-rate candidate through the one-frame decoder (tests)

    def _lowrate_many(self, P, cands, final: bool) -> dict:
        """:meth:`_lowrate` of the candidate delimiters ``cands`` (pulse indices of ``P``), all
        at once: {i: result}. The same decisions as the one-frame decoder (each frame reads only
        its own samples), every step being a few array operations over all frames still
        decoding: the head stage by stage, then one ML symbol decision per step."""
        cands = [int(i) for i in cands]
        if not cands:
            return {}
        if not self.LR_BATCH:
            return {i: self._lowrate(P, i, final) for i in cands}
        ix = np.array(cands, dtype=np.int64)
        pr = P[np.maximum(ix - 1, 0), _TR]
        pr[ix == 0] = np.nan if self._prev_rise is None else self._prev_rise
        st = _LowrateBatch(self, P[ix, _TF], P[ix, _TR], P[ix, _LOW], P[ix, _HIGH], pr, final).run()
        out = {}
        tfs = P[:, _TF]
        for k, i in enumerate(cands):
            r = st[k]
            if isinstance(r, dict):
                r["jend"] = [int(np.searchsorted(tfs, r["vals"][0][1], side="right"))]
            out[i] = r
        return out

    def _fast_structures(self, P, final: bool = False):
        """Vectorized frame structure for every candidate delimiter.

        Returns (status per pulse, fast frames): status ``_REJECT`` (cannot start a command),
        ``_FAST`` (structure in the fast frames) or ``_SLOW`` (left to :meth:`_slow_structure`).
        Fast frames: (i, TRcal pulse or -1, symbol pulse indices, their previous pulses,
        per-frame offsets into those), symbol pulses being d0+1 .. brk-1 for each frame.
        """
        n = P.shape[0]
        status = np.full(n, _SLOW, dtype=np.int8)
        m = n - 3                       # candidates with pulses i..i+3 present
        if m <= 0 or not self.FAST_PARSE:
            return status, None
        tf, tr = P[:, _TF], P[:, _TR]
        w = tr - tf
        f0, r0, f1, r1, f2, r2 = tf[:m], tr[:m], tf[1:m + 1], tr[1:m + 1], tf[2:m + 2], tr[2:m + 2]
        delim = r0 - f0
        tari = r1 - r0
        rtcal = 0.5 * ((f2 - f1) + (r2 - r1))
        ok = (f2 - f0 <= self.max_head_wait) & (tari > 0) & (2.0 * tari <= rtcal) & (rtcal <= 3.8 * tari)
        ok &= (0.2 * tari <= delim) & (delim <= 3.0 * tari)
        if self.check_absolute:
            rel_ok = ok
            ok = ok & (0.8 * self.tari_lo <= tari) & (tari <= 1.2 * self.tari_hi)
            ok &= (self.delim_lo <= delim) & (delim <= self.delim_hi)
            if len(self.off_spec) < OFF_SPEC_KEEP:
                for k in np.nonzero(rel_ok & ~ok)[0][:OFF_SPEC_KEEP].tolist():
                    self.off_spec.setdefault(float(f0[k]), (float(tari[k]), float(delim[k])))
        wmin = 0.2 * (w[1:m + 1] + w[2:m + 2])
        st = np.where(ok, _SLOW, _REJECT).astype(np.int8)
        # carrier high for >= RTcal before the delimiter: decidable here when the previous
        # pulse is no glitch (else the slow path looks further back)
        prev_ok = np.empty(m, dtype=bool)
        prev_ok[0] = True                # pulse 0: the slow path compares with the consumed pulse's rise
        prev_ok[1:] = w[:m - 1] >= wmin[1:]
        gap_fail = np.empty(m, dtype=bool)
        gap_fail[0] = self._prev_rise is not None and f0[0] - self._prev_rise < rtcal[0]
        gap_fail[1:] = f0[1:] - tr[:m - 1] < rtcal[1:]
        st[ok & prev_ok & gap_fail] = _REJECT
        go = ok & prev_ok & ~gap_fail & (w[3:m + 3] >= wmin)
        ci = np.flatnonzero(go)
        status[:m] = st
        if ci.size == 0:
            return status, None
        rt, lim = rtcal[ci], 0.9 * rtcal[ci]
        ff3 = tf[ci + 3] - tf[ci + 2]
        has_tr = ff3 >= lim
        no_sym = has_tr & (ff3 > 3.3 * rt)             # neither TRcal nor a data symbol: no frame
        status[ci[no_sym]] = _REJECT
        keep = ~no_sym
        ci, lim, has_tr = ci[keep], lim[keep], has_tr[keep]
        if ci.size == 0:
            return status, None
        d0 = ci + 2 + has_tr
        # break: first pulse k > d0 whose fall is >= 0.9 RTcal after the previous fall
        g = np.empty(n)
        g[0] = np.inf
        g[1:] = tf[1:] - tf[:-1]
        brk = np.full(ci.size, -1, dtype=np.int64)
        # candidates grouped by limit (within 1.25x), one search of the long intervals per group
        order = np.argsort(lim, kind="stable")
        ls = lim[order]
        gstart = [0]
        while gstart[-1] < ls.size:     # a group ends before the first limit > 1.25x its first
            gstart.append(int(np.searchsorted(ls, 1.25 * ls[gstart[-1]], side="right")))
        for ga, gb in zip(gstart[:-1], gstart[1:]):
            grp = order[ga:gb]
            hits = np.flatnonzero(g >= ls[ga])
            pos = d0[grp] + 1
            todo = np.arange(grp.size)
            if hits.size == 0:
                brk[grp] = -2
            for _ in range(4):
                if todo.size == 0 or hits.size == 0:
                    break
                j = np.searchsorted(hits, pos[todo])
                found = j < hits.size
                k = hits[np.minimum(j, hits.size - 1)]
                good = found & (g[k] >= lim[grp[todo]])
                brk[grp[todo[good]]] = k[good]
                brk[grp[todo[~found]]] = -2                  # the run reaches the last pending pulse
                retry = found & ~good
                pos[todo[retry]] = k[retry] + 1
                todo = todo[retry]
        # a run reaching the last pulse ends there when no pulse can still come within its limit
        # (the test of the pulse-by-pulse parser)
        end_run = brk == -2
        if end_run.any():
            t_last = tf[n - 1]
            if final:
                closed = np.ones(ci.size, dtype=bool)
            elif self._open is not None:
                closed = self._open[0] >= t_last + lim
            else:
                closed = self._scan - 2 > t_last + lim
            brk = np.where(end_run & closed, n, np.where(end_run, -1, brk))
        nsym = brk - d0 - 1
        fine = (brk >= 0) & (brk <= ci + 2 + self.MAX_PULSES)
        # no glitch to skip among the pulses up to and including the break pulse
        if fine.any():
            s0 = ci[fine] + 3
            s1 = np.minimum(brk[fine] + 1, n)         # through the break pulse (if any)
            idx = np.column_stack([s0, s1]).ravel()
            wz = np.concatenate([w, [np.inf]])
            wmin_seg = np.minimum.reduceat(wz, ix(idx))[0::2]
            f_idx = np.flatnonzero(fine)
            fine[f_idx[wmin_seg < wmin[ci[fine]]]] = False
        few = fine & (nsym < MIN_BITS)
        status[ci[few]] = _REJECT
        fine &= ~few
        if not fine.any():
            return status, None
        ci, has_tr, d0, brk, nsym = ci[fine], has_tr[fine], d0[fine], brk[fine], nsym[fine]
        status[ci] = _FAST
        offs = np.concatenate([[0], np.cumsum(nsym)])
        kk = np.arange(offs[-1]) - np.repeat(offs[:-1] - (d0 + 1), ix(nsym))
        trk = np.where(has_tr, ci + 3, -1)
        return status, (ci, trk, kk, kk - 1, offs)

    def _slow_structure(self, P, i, final):
        """Structure of the frame whose delimiter is pulse ``i``, one pulse at a time: None (no
        frame), ``_NEED_MORE`` (pulses may still arrive) or (TRcal pulse or -1, symbol pulse
        indices, previous-pulse indices). Pulses narrower than 0.4 x the head's PW are noise
        glitches inside a high and are skipped (not consumed)."""
        n = P.shape[0]
        head = P[i:i + 4, :2].tolist()
        if len(head) < 3:
            return None if self._closed_after(head[0][0], self.max_head_wait, final) else _NEED_MORE
        (f0, r0), (f1, r1), (f2, r2) = head[0], head[1], head[2]
        if f2 - f0 > self.max_head_wait:
            return None
        delim = r0 - f0
        tari = r1 - r0
        rtcal = 0.5 * ((f2 - f1) + (r2 - r1))
        if not (tari > 0 and 2.0 * tari <= rtcal <= 3.8 * tari):
            return None
        if self.check_absolute and not (0.8 * self.tari_lo <= tari <= 1.2 * self.tari_hi):
            return None
        if not (0.2 * tari <= delim <= 3.0 * tari):
            return None
        if self.check_absolute and not (self.delim_lo <= delim <= self.delim_hi):
            return None
        wmin = 0.2 * ((r1 - f1) + (r2 - f2))
        gi = i - 1
        while gi >= 0 and gi >= i - 8 and P[gi, _TR] - P[gi, _TF] < wmin:
            gi -= 1
        gap_ref = float(P[gi, _TR]) if gi >= 0 else self._prev_rise
        if gap_ref is not None and f0 - gap_ref < rtcal:
            return None
        limit = 0.9 * rtcal
        lo_k = i + 2                                  # list index 0 = the RTcal pulse
        cap = min(n, lo_k + 1 + self.MAX_PULSES)
        top = min(cap, lo_k + 41)                     # convert pulses to floats in growing windows
        tfl = P[lo_k:top, _TF].tolist()
        trl = P[lo_k:top, _TR].tolist()
        kk: List[int] = []
        pp: List[int] = []
        trcal_k = -1
        first = True
        prev = 0
        k = 1
        ended = False
        while True:
            while k < len(tfl):
                if trl[k] - tfl[k] < wmin:
                    k += 1
                    continue
                ff = tfl[k] - tfl[prev]
                if first:
                    first = False
                    if ff >= limit:
                        if ff <= 3.3 * rtcal:
                            trcal_k = lo_k + k
                            prev = k
                            k += 1
                            continue
                        ended = True
                        break
                if ff >= limit:
                    ended = True
                    break
                kk.append(lo_k + k)
                pp.append(lo_k + prev)
                prev = k
                k += 1
            if ended or top >= cap:
                break
            new_top = min(cap, top + 4 * (top - lo_k))
            tfl += P[top:new_top, _TF].tolist()
            trl += P[top:new_top, _TR].tolist()
            top = new_top
        if not ended and top == n:
            span = 3.3 * rtcal if first else limit
            if not self._closed_after(tfl[prev], span, final):
                return _NEED_MORE
        if len(kk) < MIN_BITS:
            return None
        return trcal_k, kk, pp

    def _measure(self, P, ci, trk, kk, pp, offs):
        """Measure and validate frames (vectorized over frames).

        ``ci``: delimiter pulse of each frame; ``trk``: its TRcal pulse or -1; ``kk``/``pp``:
        concatenated symbol pulses and the pulse before each; ``offs``: frame f owns
        kk[offs[f]:offs[f+1]]. Every quantity is a function of the frame's own pulses only
        (sums per segment), so results do not depend on which frames share a call.

        Validity (all must hold): RTcal 2.2-3.3 Tari; Tari within ``tari_range_s`` (with
        ``check_absolute``); data-0 symbols within 0.7-1.35 Tari and data-1 within 1.2-2.5
        Tari; the mean data-1 within ``DATA1_TOL`` Tari of RTcal - Tari (PIE: RTcal = data-0
        + data-1); PW <= 0.8 Tari, every pulse within 0.4-1.8 x PW; the delimiter within
        ``delim_spec`` (with ``check_absolute``) and at least ``MIN_DELIM_PW`` x PW.
        ``margin``: the smallest |symbol - RTcal/2| / (RTcal - 2 Tari) (0.5 for ideal symbols).
        """
        tf, tr, lo_v, hi_v = P[:, _TF], P[:, _TR], P[:, _LOW], P[:, _HIGH]
        nf = ci.size
        nsym = offs[1:] - offs[:-1]
        seg = offs[:-1]
        fid = np.repeat(np.arange(nf), ix(nsym))          # frame of each symbol
        rtcal = 0.5 * ((tf[ci + 2] - tf[ci + 1]) + (tr[ci + 2] - tr[ci + 1]))
        tari_head = tr[ci + 1] - tr[ci]
        sym = 0.5 * ((tf[kk] - tf[pp]) + (tr[kk] - tr[pp]))
        pivot = (0.5 * rtcal)[fid]
        one = sym > pivot
        n1 = np.add.reduceat(one.astype(np.int64), ix(seg))
        nz = nsym - n1
        s1 = np.add.reduceat(np.where(one, sym, 0.0), ix(seg))
        sz = np.add.reduceat(np.where(one, 0.0, sym), ix(seg))
        tari = np.where(nz > 0, sz / np.maximum(nz, 1), tari_head)
        valid = (2.2 * tari <= rtcal) & (rtcal <= 3.3 * tari)
        if self.check_absolute:
            valid &= (self.tari_lo <= tari) & (tari <= self.tari_hi)
        # data-0 symbols within 0.7-1.35 Tari, data-1 within 1.2-2.5 Tari
        tr_s = tari[fid]
        bad = (sym < np.where(one, 1.2, 0.7) * tr_s) | (sym > np.where(one, 2.5, 1.35) * tr_s)
        valid &= ~np.logical_or.reduceat(bad, ix(seg))
        mean1 = s1 / np.maximum(n1, 1)
        valid &= (n1 == 0) | (np.abs(mean1 - (rtcal - tari)) <= self.DATA1_TOL * tari)
        # pulse widths, low and high levels over each frame's rows: data-0, RTcal, [TRcal], symbols
        has_tr = trk >= 0
        trs = np.where(has_tr, trk, ci + 1)
        hc = 2 + has_tr.astype(np.int64)
        cnt = hc + nsym
        ro = np.zeros(nf + 1, dtype=np.int64)
        np.cumsum(cnt, out=ro[1:])
        r0 = ro[:-1]
        rows = np.empty(ro[-1], dtype=np.int64)
        rows[r0] = ci + 1
        rows[r0 + 1] = ci + 2
        rows[r0[has_tr] + 2] = trk[has_tr]
        rows[np.arange(kk.size) + np.repeat(r0 + hc - seg, ix(nsym))] = kk
        w = tr - tf
        wr = w[rows]
        pw = np.add.reduceat(wr, ix(r0)) / cnt
        valid &= (pw <= 0.8 * tari) & (np.minimum.reduceat(wr, ix(r0)) >= 0.4 * pw) & (np.maximum.reduceat(wr, ix(r0)) <= 1.8 * pw)
        delim = w[ci]
        valid &= delim >= self.MIN_DELIM_PW * pw
        if self.check_absolute:
            valid &= (self.delim_spec[0] <= delim) & (delim <= self.delim_spec[1])

        def level(v):
            vr = v[rows]
            ok = vr == vr
            den = np.add.reduceat(ok.astype(np.int64), ix(r0))
            num = np.add.reduceat(np.where(ok, vr, 0.0), ix(r0))
            return np.where(den > 0, num / np.maximum(den, 1), np.nan)

        high = level(hi_v)
        low = level(lo_v)
        ratio = np.full(nf, np.nan)
        np.divide(low, high, out=ratio, where=high > 0)
        depth = np.clip(1.0 - ratio, 0.0, 1.0)                      # NaN stays NaN
        trcal = np.where(has_tr, 0.5 * ((tf[trs] - tf[ci + 2]) + (tr[trs] - tr[ci + 2])), np.nan)
        spread = (rtcal - 2.0 * tari)[fid]
        dist = np.zeros(sym.size)
        np.divide(np.abs(sym - pivot), spread, out=dist, where=spread > 0)
        margin = np.minimum.reduceat(dist, ix(seg))
        last = kk[offs[1:] - 1]
        chars = (one.astype(np.uint8) + 48).tobytes().decode("ascii")
        ev0 = self._bound_column(tf[ci], delim, tari, rtcal, trcal, pw, high, low, nsym)
        vals = np.stack([tf[ci], tr[last], delim, tari, rtcal, trcal, pw, high, low, depth, margin,
                         np.zeros(nf), ev0], axis=1).tolist()
        return {"valid": valid.tolist(), "jend": (last + 1).tolist(), "bits": chars, "offs": offs.tolist(),
                "sym": sym.tolist(), "has_tr": has_tr.tolist(), "vals": vals,
                "trusted": valid & (pw >= LOW_PW_TRIGGER), "jend_a": last + 1}

    @staticmethod
    def _frame(m, r) -> Tuple[list, str]:
        o0, o1 = m["offs"][r], m["offs"][r + 1]
        return m["vals"][r], m["bits"][o0:o1]

    @staticmethod
    def _command(m, r) -> "PieCommand":
        o0, o1 = m["offs"][r], m["offs"][r + 1]
        d = dict(zip(_VAL_KEYS, m["vals"][r]))        # one frame's row of measurements
        d["lowrate"] = d["lowrate"] == 1.0
        if d["evidence"] != d["evidence"]:
            d["evidence"] = math.nan                 # one NaN object: equal commands compare equal
        d["bits"] = m["bits"][o0:o1]
        d["preamble"] = has_tr = m["has_tr"][r]
        if not has_tr:
            d["trcal"] = None
        d["symbols"] = tuple(m["sym"][o0:o1])
        c = _new(PieCommand)
        _setattr(c, "__dict__", d)                   # frozen dataclass filled without __init__
        return c



def decode_pie(envelope: np.ndarray, rate: float, start_index: int = 0, **options) -> List[PieCommand]:
    """Decode every PIE command in a whole envelope array (one-shot ``PieDecoder``)."""
    dec = PieDecoder(rate, start_index=start_index, **options)
    return dec.push(envelope) + dec.flush()
