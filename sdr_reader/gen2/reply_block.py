"""Block that cuts the reply window after each reader command and decodes the tag reply.

Ports: ``in`` = the capture's IQ stream (complex64, *input rate*: its absolute indices are the
ones records use), ``commands`` = :class:`~sdr_reader.gen2.records.Gen2Command` messages (from
the command decoder, each with ``sample`` and ``end_sample`` at the same rate); ``out`` =
:class:`~sdr_reader.gen2.records.Gen2Read` records plus ``WarningRecord`` / ``StreamHealth``.

Which commands expect a reply: Query, QueryRep, QueryAdjust -> RN16; ACK -> PC + EPC + CRC;
Req_RN -> RN16 + CRC; Read (WordCount >= 1) -> header, the words or an error code, the
handle, CRC-16 (per window through ``decode_reply``, kind "read"). The link (encoding,
TRext, BLF = DR / TRcal, RTcal) comes from the last Query (``default_link`` until one is seen). The window runs from the command's end to
the next command's start, or to T1max + the longest possible reply when no command follows.
The carrier leakage (DC) is measured in the gap before the earliest reply start (from 4 us
after the command's end) and subtracted; that gap, pooled with the gaps of the previous 7
windows, is the decoder's noise reference (thresholds, SNR, collision test): each gap's
statistics (``dsp.gen2.reply.noise_stats``) are computed once and pooled by sample count.
Every ``Gen2Read`` carries ``status`` ("ok", "partial", "collided", "crc_fail", "undecoded").

When windows are decoded: a window is *ready* once its samples are in and the next command
has closed it, or, when no command follows, once ``HISTORY_S`` of stream has passed its end
(the command decoder reports a command at most its ``batch_s`` < ``HISTORY_S`` late, so no
command can still land inside it). Ready windows are decoded at *drains*, every ``DRAIN_S``
(0.5 s) of stream, at the end of the data, at a sample gap, or when ``MAX_PENDING`` windows
wait: so the windows and their reads do not depend on the chunking or on when commands are
reported (a window decoded before its closing command arrived used to run into that command).
Decoding is batched (``batch=True``, the default): the ready windows of a drain, of every
reply kind, go through one :func:`dsp.gen2.batch.decode_replies` call (stacked windows, one
search for all, one Viterbi / fit per kind; windows it is not confident about go to
:func:`dsp.gen2.reply.decode_reply`);
``batch=False`` decodes each through ``decode_reply`` at the same drains. Per drain the
carrier of every window comes from one row mean over its stacked gaps, the gap statistics from one
:func:`dsp.gen2.batch.noise_stats_batch` call, and their pooling (in window order, each
window: its gap and the previous ones, by sample count, the same sums as
``pool_noise_stats``) is vectorized, so every window gets the noise reference it would get
alone. Records and warnings leave in window order. Only reply windows are touched, never the
whole stream, and the stream is never copied: the block holds the chunks' own arrays.

Latency and memory: a read leaves at most ``DRAIN_S`` + ``HISTORY_S`` (1.1 s of stream) after
its window's end (a window closed by the next command: ``DRAIN_S`` plus the command decoder's
latency, ``batch_s`` + 1 ms); the block holds ``HISTORY_S`` of stream plus the pending
windows (at most ``DRAIN_S`` + ``HISTORY_S`` + one window + one chunk: 1.1 s x rate x 8 bytes,
17.6 MB at 2 MS/s), the same for any capture length. These are the defaults (``HISTORY_S``,
``DRAIN_S``: the throughput setting for files); a live reader asks for a latency bound
through ``history_s``/``drain_s`` (:func:`latency_settings`; ``process --gen2-latency``).
A reply cut by the end of the stream or by a gap yields a ``WarningRecord`` (code
``reply_truncated``) and no read. A reply overlapped by the *next command* (a reader that
does not wait for the reply's end) is decoded again over its whole length with the
command's carrier dips masked out (the tag keeps backscattering while the carrier is up);
a valid frame then comes with a ``WarningRecord`` ``reply_under_command``. Otherwise it yields a ``Gen2Read`` with ``rn16``/``epc`` None (phase, RSSI, BLF
and T1 measured on the part received; ``bits`` the whole data bits before the cut) and a
``WarningRecord`` ``reply_cut_by_command``.
"""

import bisect
import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from dsp.gen2 import tag_encoding as te
from dsp.gen2.batch import decode_replies, noise_stats_batch
from dsp.gen2.reply import (READ_ERROR_BITS, LinkParams, NoiseStats, ReplyDecode, decode_reply, noise_stats,
                            pool_noise_stats, read_frame_bits, t1_search_range_s, template_blf_step)
from ..records import WarningRecord, make_record
from ..runtime import Block, Chunk, Messages, Stream
from .records import Gen2Command, Gen2Read

REPLY_KIND = {"Query": "rn16", "QueryRep": "rn16", "QueryAdjust": "rn16", "ACK": "epc",
              "Req_RN": "rn16crc", "Read": "read"}
#: Gen2Read.kind per window kind (a Req_RN's handle is an "rn16" read)
_RECORD_KIND = {"epc": "epc", "read": "read"}
_M_TO_ENC = {1: "FM0", 2: "M2", 4: "M4", 8: "M8", 0: "FM0", 3: "M8"}
DC_GUARD_S = 4e-6
#: stream history held for commands reported late (the command decoder batches up to its
#: batch_s; Flowgraph.start refuses a graph whose command latency, batch_s + 1 ms, is not
#: below it). 0.6 s x 2 MS/s x 8 bytes = 9.6 MB of IQ.
HISTORY_S = 0.6
#: stream seconds between drains (windows ready by then are decoded together: the kernel's
#: fixed cost is per drain; 1 tag, 1 s at 2 MS/s: 0.08 s drains ~100 ms CPU, 0.3 s ~94,
#: 0.5 s ~86, 0.9 s ~83)
DRAIN_S = 0.5
NOISE_GAPS = 8
MASK_GUARD_S = 6e-6
#: a window closed by the next command ends this long before the command's delimiter
#: (its mid-level crossing, ``Gen2Command.sample``): times the command's Tari, the half of
#: Gen2's fall-time limit (t_f <= 0.33 Tari) that precedes the crossing, and at least
#: CLOSE_GUARD_MIN samples (the sample holding the crossing and the one before it: a receive
#: filter spreads the edge). Without it the window's last samples hold the carrier falling,
#: which the presence search takes for a reply cut by the command.
CLOSE_GUARD_TARI = 0.165
CLOSE_GUARD_MIN = 2
#: a reply cut by the next command is decoded again through it (masked) with the template
#: search's BLF range narrowed to +-MASKED_SEARCH_STEPS BLF steps (``reply.template_blf_step``:
#: 1.5 / template chips) around the BLF located by the first decode, the starts still over
#: T1's range. The search's candidates lie along the template's BLF ridge, about 1 / template
#: chips wide, so a narrower band loses RN16s; this one keeps those of the full search
#: (``benchmarks/gen2_masked.py``: FM0 at 6 dB, 190 windows: +-2 steps 148 right, +-6 163, full
#: 160) at a third of its cost for Miller (a Miller-2 reply with pilot at 400 kS/s searches 13
#: of 157 BLF steps)
MASKED_SEARCH_STEPS = 6
#: batched mode: drain on a command message too once this many windows wait (a dense
#: inventory at 2 MS/s opens ~400 windows per second: ~200 per drain)
MAX_PENDING = 1024
#: the shortest read latency :func:`latency_settings` accepts (s): the command decoder's
#: batches stay >= 10 ms, BATCH_MARGIN_S inside the history
MIN_LATENCY_S = 0.06


def latency_settings(latency_s: float) -> Tuple[float, float, float]:
    """(history_s, drain_s, command batch_s) bounding a read's delay after its window's end by
    ``latency_s`` stream seconds, in the proportions of the defaults (history : drain = 6 : 5;
    the command decoder's batch from ``command_block.default_batch_s`` of that history, so the
    default latency gives the default settings). Shorter latency means smaller batches, hence
    more CPU per stream second (``benchmarks/gen2_speed.py --latency``). ValueError below
    ``MIN_LATENCY_S``."""
    from .command_block import default_batch_s
    latency_s = float(latency_s)
    if not latency_s >= MIN_LATENCY_S:
        raise ValueError(f"latency must be at least {MIN_LATENCY_S:g} s (got {latency_s:g})")
    history = latency_s * 6.0 / 11.0
    drain = latency_s - history
    return history, drain, default_batch_s(history)


def _dilate(flags: np.ndarray, g: int) -> np.ndarray:
    """uint8 array: 1 where any of ``flags[k - g .. k + g]`` (clipped to the array) is set
    (a binary dilation by 2 g + 1 samples through one cumulative sum)."""
    n = len(flags)
    c = np.concatenate(([0], np.cumsum(flags, dtype=np.int64)))
    k = np.arange(n)
    return (c[np.minimum(k + g + 1, n)] - c[np.maximum(k - g, 0)] > 0).astype(np.uint8)


def link_from_query(cmd: Gen2Command) -> Optional[LinkParams]:
    """Link parameters of a decoded Query record (None when a field is missing)."""
    m = dr = trext = None
    seen = 0                          # one pass, stopped once the three keys are found; the
    for k, v in cmd.fields:           # first value of a key, as Record.field
        if k == "M":
            if not seen & 1:
                m, seen = v, seen | 1
        elif k == "DR":
            if not seen & 2:
                dr, seen = v, seen | 2
        elif k == "TRext":
            if not seen & 4:
                trext, seen = v, seen | 4
        else:
            continue
        if seen == 7:
            break
    if m is None or dr is None or cmd.trcal_s is None or not cmd.trcal_s > 0:
        return None
    try:
        dr = float(dr)
    except (TypeError, ValueError):
        return None
    if dr in (0.0, 1.0):          # a raw DR bit rather than the ratio
        dr = 8.0 if dr == 0.0 else 64.0 / 3.0
    enc = _M_TO_ENC.get(int(m))
    if enc is None:
        return None
    return LinkParams(encoding=enc, trext=bool(trext), blf_hz=dr / cmd.trcal_s,
                      rtcal_s=cmd.rtcal_s, dr=dr)


class _Window:
    __slots__ = ("cmd", "kind", "link", "consts", "start", "end", "closed", "mask_from", "result", "words",
                 "figures", "located_blf")

    def __init__(self, cmd, kind, link, consts, start, end, words=0):
        self.cmd, self.kind, self.link, self.start, self.end = cmd, kind, link, start, end
        self.words = words         # Read: the WordCount asked (the reply's length follows from it)
        self.consts = consts       # (t_lo, t_hi, g0, g1, ell0) of the link, see _gap_consts
        self.closed = False
        self.mask_from = None      # window offset where an overlapping command begins
        # once decoded: (ReplyDecode / error text / None, dc, cut, warning (code, text) or None)
        self.result = None
        # (phase_rad, rssi_dbfs, snr_db) of result's ReplyDecode when computed with its batch
        self.figures = None
        # a masked window: the BLF (Hz) of the reply its first decode located (the masked
        # decode searches around it, MASKED_SEARCH_STEPS)
        self.located_blf = None


class _SampleStore:
    """IQ history of one stream by absolute sample index, ``[start, end)``, without copying.

    Holds the chunks' own arrays (sources hand every chunk out as a new array, and blocks
    never write into chunk data), trimmed by whole chunks: memory is the history plus at most
    one chunk. ``view(a, b)`` is a view when ``[a, b)`` lies inside one chunk, else a copy.
    """

    def __init__(self):
        self._parts: List[np.ndarray] = []
        self._starts: List[int] = []       # absolute index of each part's first sample
        self.start = 0
        self.end = 0

    def restart(self, start: int) -> None:
        """Drop everything; the next sample appended has absolute index ``start``."""
        self._parts, self._starts = [], []
        self.start = self.end = int(start)

    def append(self, x: np.ndarray) -> None:
        if len(x):
            self._parts.append(x)
            self._starts.append(self.end)
            self.end += len(x)

    def trim(self, keep_from: int) -> None:
        """Forget the chunks that end at or before absolute index ``keep_from``."""
        k = 0
        while k < len(self._parts) and self._starts[k] + len(self._parts[k]) <= keep_from:
            k += 1
        if k:
            del self._parts[:k], self._starts[:k]
        self.start = self._starts[0] if self._parts else self.end

    def view(self, a: int, b: int) -> np.ndarray:
        """Samples ``[a, b)`` (absolute, inside ``[start, end]``)."""
        k = bisect.bisect_right(self._starts, a) - 1
        s = self._starts[k]
        x = self._parts[k]
        if b - s <= len(x):
            return x[a - s:b - s]
        pieces = [x[a - s:]]
        while s + len(x) < b:
            k += 1
            s, x = self._starts[k], self._parts[k]
            pieces.append(x[:b - s])
        return np.concatenate(pieces)


_NAN = float("nan")
_TWO_PI = 2 * np.pi


def _h_figures(h: complex, noise_var: float):
    """(phase_rad, rssi_dbfs, snr_db) of a reply's channel ``h``: ``ReplyDecode``'s
    ``phase_rad``/``rssi_dbfs``/``snr_db`` (``dsp.gen2.channel_fit`` conventions: arg(h) in
    [0, 2 pi), 10 log10 |h|^2, |h|^2 / noise variance in dB), the same numpy operations on
    the same values without the property and wrapper calls (NaN when h is not finite)."""
    ah = abs(h)
    if not math.isfinite(ah):
        return _NAN, _NAN, _NAN
    ph = float(np.arctan2(h.imag, h.real)) % _TWO_PI          # np.angle(h)'s arctan2
    if ph >= _TWO_PI:
        ph = 0.0
    p = ah ** 2
    rssi = float(10 * np.log10(p)) if p > 0 else _NAN
    if noise_var is None or not math.isfinite(noise_var) or noise_var <= 0:
        snr = _NAN
    else:
        snr = float(10 * np.log10(ah ** 2 / noise_var)) if ah > 0 else _NAN
    return ph, rssi, snr


def _h_figures_many(hs: Sequence[complex], noise_vars: Sequence[float]) -> List[tuple]:
    """:func:`_h_figures` of several replies, the same floats from one ``np.arctan2`` and one
    ``np.log10`` call over all of them (numpy's element-wise results do not depend on the
    array's length or position; magnitudes and squares stay Python ``abs`` / ``** 2`` as in
    ``_h_figures``)."""
    n = len(hs)
    ahs = [abs(h) for h in hs]
    fin = [math.isfinite(a) for a in ahs]
    # arguments of the two log10 per reply: |h|^2 and |h|^2 / noise variance (1.0 where unused)
    sq = [a ** 2 if f else 0.0 for a, f in zip(ahs, fin)]
    pw = [p if p > 0 else 1.0 for p in sq]
    snr_ok = [f and a > 0 and nv is not None and math.isfinite(nv) and nv > 0
              for a, f, nv in zip(ahs, fin, noise_vars)]
    q = [a ** 2 / nv if ok else 1.0 for a, nv, ok in zip(ahs, noise_vars, snr_ok)]
    at = np.arctan2([h.imag if f else 0.0 for h, f in zip(hs, fin)],
                    [h.real if f else 1.0 for h, f in zip(hs, fin)]).tolist()
    lg = (10 * np.log10(np.array(pw + q, dtype=np.float64))).tolist()
    out = []
    for k in range(n):
        if not fin[k]:
            out.append((_NAN, _NAN, _NAN))
            continue
        ph = at[k] % _TWO_PI
        if ph >= _TWO_PI:
            ph = 0.0
        out.append((ph, lg[k] if sq[k] > 0 else _NAN, lg[n + k] if snr_ok[k] else _NAN))
    return out


def _seconds(anchor, sample: int) -> float:
    """``anchor.seconds(sample)`` for an integer sample, the same float without Fraction
    arithmetic when the anchor sits on a whole sample (int / int true division is correctly
    rounded, as is ``float(Fraction)``)."""
    s0 = anchor.sample
    if s0.denominator != 1:
        return anchor.seconds(sample)
    r = anchor.rate
    return anchor.t_s + ((int(sample) - s0.numerator) * r.denominator) / r.numerator


def _pool_rows(var: np.ndarray, bvar: np.ndarray, blen: np.ndarray, n: np.ndarray, first: int) -> List[NoiseStats]:
    """``pool_noise_stats`` of the NOISE_GAPS records ending at each of ``first``, ``first+1``,
    ... ``len(var)-1`` (fewer at the start), vectorized over those ends: the same terms summed
    left to right (``cumsum`` along the lags, oldest first; records left out add 0.0), so the
    same floats as the Python sums."""
    L = NOISE_GAPS
    pad = np.zeros(L - 1)
    ok = (n >= 16) & np.isfinite(var)
    okb = ok & np.isfinite(bvar)
    nf = n.astype(np.float64)
    idx = np.arange(first, len(var))[:, None] + np.arange(L)[None, :]      # into the padded arrays
    okp = np.concatenate((np.zeros(L - 1, dtype=bool), ok))[idx]
    nv = np.concatenate((pad, np.where(ok, nf, 0.0)))[idx]
    acc_n = np.cumsum(nv, axis=1)[:, -1]
    acc_v = np.cumsum(np.concatenate((pad, np.where(ok, var * nf, 0.0)))[idx], axis=1)[:, -1]
    acc_b = np.cumsum(np.concatenate((pad, np.where(okb, bvar * nf, 0.0)))[idx], axis=1)[:, -1]
    acc_nb = np.cumsum(np.concatenate((pad, np.where(okb, nf, 0.0)))[idx], axis=1)[:, -1]
    bl = np.concatenate((pad, blen))[idx][np.arange(len(idx)), np.argmax(okp, axis=1)]
    out = []
    nan = float("nan")
    for v, nk, b, nb, l0 in zip(acc_v.tolist(), acc_n.tolist(), acc_b.tolist(), acc_nb.tolist(), bl.tolist()):
        if nk == 0:
            out.append(NoiseStats(nan, nan, nan, 0))
        else:
            out.append(NoiseStats(v / int(nk), b / int(nb) if nb else nan, l0, int(nk)))
    return out


class Gen2ReplyBlock(Block):
    """Decode the tag reply after every command that expects one (see module docstring).

    Options: ``default_link`` (LinkParams used before the first Query), ``gain_db`` (receive
    chain calibration: dBm = dBFS + gain_db; None -> no dBm), ``freq_hz``/``channel``
    (copied into records), ``pfa`` (presence-detector false-alarm bound per window),
    ``blf_range`` (BLF search half-width, default 0.22), ``keep_bits`` (records carry the bits),
    ``batch`` (decode the windows ready at a drain together through
    :func:`dsp.gen2.batch.decode_replies`, which falls back to ``decode_reply`` per window
    when not confident; False: every window through ``decode_reply``, at the same drains),
    ``drain_s`` (stream seconds between drains, default ``DRAIN_S``; 0: at every chunk),
    ``history_s`` (stream seconds held for late commands and unclosed windows, default
    ``HISTORY_S``; must exceed ``drain_s``). A read leaves at most ``drain_s + history_s``
    after its window's end (:func:`latency_settings` picks both for a latency bound).
    """

    inputs = {"in": Stream(np.complex64), "commands": Messages(Gen2Command)}
    outputs = {"out": Messages(object)}
    #: a command may point this far behind the stream position and still get its window
    history_s = {"commands": HISTORY_S}

    def __init__(self, default_link: Optional[LinkParams] = None, gain_db: Optional[float] = None,
                 freq_hz: Optional[float] = None, channel: Optional[int] = None, pfa: float = 1e-3,
                 blf_range: float = 0.22, keep_bits: bool = False, max_epc_words: int = 31,
                 batch: bool = True, drain_s: Optional[float] = None, history_s: Optional[float] = None):
        super().__init__()
        self.batch = batch
        self.default_link = default_link
        self.gain_db = gain_db
        self.freq_hz = freq_hz
        self.channel = channel
        self.pfa = pfa
        self.blf_range = blf_range
        self.keep_bits = keep_bits
        self.max_epc_words = max_epc_words
        self.history = float(HISTORY_S if history_s is None else history_s)
        self.drain_s = DRAIN_S if drain_s is None else float(drain_s)
        if not (0.0 <= self.drain_s < self.history):
            raise ValueError(f"drain_s must be in [0, history_s = {self.history:g}) s (got {drain_s})")
        #: per instance: Flowgraph.start checks the command decoder's latency against it
        self.history_s = {"commands": self.history}
        self.rate: Optional[float] = None
        self.n_windows = 0
        self.n_truncated = 0
        self.reset()

    # ---------------------------------------------------------------- lifecycle
    def start(self, rates):
        r = rates.get("in")
        if r is not None:
            self.rate = float(r)
        return {}

    def reset(self) -> None:
        self._store = _SampleStore()
        self._drained_at = 0
        self._anchor = None
        self._link = self.default_link
        self._lc = None                  # (link, its _gap_consts, {kind: window span})
        self._pending: List[_Window] = []
        self._gaps: List[tuple] = []     # (gap samples, NoiseStats), the last NOISE_GAPS

    def process(self, port: str, item) -> None:
        if port == "commands":
            self._on_command(item)
            if len(self._pending) > MAX_PENDING:     # a long run of commands without a chunk
                self._drain(final=False)
        else:
            self._on_chunk(item)
            if (self._store.end - self._drained_at >= self.drain_s * self.rate
                    or len(self._pending) > MAX_PENDING):
                self._drain(final=False)

    def finish(self) -> None:
        self._drain(final=True)

    # ---------------------------------------------------------------- inputs
    def _on_chunk(self, chunk: Chunk) -> None:
        if self.rate is None:
            self.rate = float(chunk.rate)
        st = self._store
        if chunk.lost_before and self._pending:
            # every command before the gap has been reported (the command decoder flushes at a
            # gap before this chunk reaches us): complete windows are decoded now, the others
            # are lost with the gap
            self._drain(final=False, flush=True)
            for w in self._pending:
                self._warn(w.start, "reply_truncated", f"samples lost inside the reply window after {w.cmd.name}")
            self._pending = []
        if chunk.lost_before or chunk.start != st.end:
            st.restart(chunk.start)
            self._drained_at = chunk.start
        self._anchor = chunk.anchor
        st.append(np.asarray(chunk.data, dtype=np.complex64))
        self._trim()

    def _on_command(self, cmd: Gen2Command) -> None:
        # the next command closes the open windows that began before it (open windows are
        # always the newest: a command closes every earlier open window at once), a guard
        # before its delimiter's fall (CLOSE_GUARD_TARI)
        close = int(cmd.sample) - self._close_guard(cmd)
        for w in reversed(self._pending):
            if w.closed:
                break
            if cmd.sample > w.start:
                w.end = max(w.start, min(w.end, close))
                w.closed = True
        if cmd.name == "Query" and cmd.crc_ok is not False:
            link = link_from_query(cmd)
            if link is not None:
                self._link = link
        kind = REPLY_KIND.get(cmd.name)
        if kind is None or cmd.end_sample is None or self._link is None or self.rate is None:
            return
        if cmd.name == "Query" and cmd.crc_ok is False:
            return
        words = 0
        if kind == "read":
            # the reply's length follows from WordCount; WordCount 0 ("to the end of the bank")
            # gives no length to check the CRC at, so such replies are not decoded
            words = cmd.field("WordCount") or 0
            if cmd.crc_ok is False or not 1 <= words <= 255:
                return
        link = self._link
        lc = self._lc
        if lc is None or lc[0] is not link:       # a new Query: its link's constants once
            lc = self._lc = (link, self._gap_consts(link), {})
        n = lc[2].get((kind, words))
        if n is None:
            n = lc[2][(kind, words)] = self._span(link, kind, words, lc[1][1])
        start = int(cmd.end_sample)
        self._pending.append(_Window(cmd, kind, link, lc[1], start, start + n, words))

    def _close_guard(self, cmd: Gen2Command) -> int:
        """Samples a window closed by ``cmd`` stops before ``cmd.sample`` (CLOSE_GUARD_TARI)."""
        g = CLOSE_GUARD_TARI * (cmd.tari_s or 0.0) * (self.rate or 0.0)
        return max(CLOSE_GUARD_MIN, int(math.ceil(g)))

    def _span(self, link: LinkParams, kind: str, words: int = 0, t_hi: Optional[float] = None) -> int:
        """Window length in samples when no command follows: T1max + the longest reply.
        ``t_hi``: the link's ``t1_search_range_s`` upper end when already known (its
        ``_gap_consts``), else computed here."""
        if kind == "read":
            n_bits = max(1 + 16 * words + 32, READ_ERROR_BITS)
        else:
            n_bits = {"rn16": 16, "rn16crc": 32}.get(kind, 16 + 32 + 16 * self.max_epc_words + 16)
        if t_hi is None:
            t_hi = t1_search_range_s(link)[1]
        span = t_hi + te.reply_duration_s(link.encoding, n_bits, link.blf_hz * (1 - self.blf_range),
                                          link.trext) + 20e-6
        return int(np.ceil(span * self.rate))

    def _gap_consts(self, link: LinkParams) -> tuple:
        """(t_lo, t_hi, g0, g1, ell0) of a link: T1 search range (s), the DC/noise gap
        [g0, g1) in window samples and the nominal chip length (samples)."""
        rate = self.rate
        t_lo, t_hi = t1_search_range_s(link)
        return t_lo, t_hi, int(round(DC_GUARD_S * rate)), int(t_lo * rate) - 1, rate / (2.0 * link.blf_hz)

    # ---------------------------------------------------------------- work
    def _trim(self) -> None:
        # keep history_s of samples even without a pending window: the command decoder may
        # report a command up to its batch_s (< history_s) after its samples went by.
        st = self._store
        hist = int(self.history * (self.rate or 0.0))
        keep_from = st.end - hist
        for w in self._pending:
            if w.start < keep_from:
                keep_from = w.start
        st.trim(keep_from)

    def _ready(self, w: _Window, buf_end: int, flush: bool = False) -> bool:
        """A window is decoded once its samples are in and it is closed by the next command,
        or, without one, once ``history_s`` of stream has passed its end (no command can still
        be reported inside it): the same windows whatever the chunking and drain times.
        ``flush``: every command is known (a gap follows): complete windows are ready."""
        return w.end <= buf_end and (w.closed or flush or w.end + self.history * self.rate <= buf_end)

    def _drain(self, final: bool, flush: bool = False) -> None:
        """Decode the ready windows (all when ``final``: those cut by the end of the data are
        flagged) and hand out their records in window order."""
        buf_end = self._store.end
        while self._pending:
            w = self._pending[0]
            if w.result is None and not final and not self._ready(w, buf_end, flush):
                break
            if w.result is not None:
                self._pending.pop(0)
                r, dc, cut, warn = w.result
                if warn is not None:
                    self._warn(w.start, warn[0], warn[1])
                elif isinstance(r, str):
                    self._warn(w.start, "reply_undecodable", r)
                elif r is not None:
                    self._handle(w, r, dc, cut)
                continue
            if w.mask_from is not None:
                self._pending.pop(0)
                self._decode(w, min(w.end, buf_end), cut=w.end > buf_end)
                continue
            self._decode_batch(buf_end, final, flush)
        self._drained_at = buf_end
        self._trim()

    def _decode_batch(self, buf_end: int, final: bool, flush: bool = False) -> None:
        """Decode the leading run of ready, unmasked windows together; results are stored on
        the windows and handed out in order by ``_drain`` (records keep the window order).

        Per batch: the carrier (DC) of every window from one row mean over the stacked gaps, the gaps'
        noise statistics in one :func:`dsp.gen2.batch.noise_stats_batch` call and their
        pooling (each window: its own gap and the NOISE_GAPS - 1 before it) vectorized; then
        one :func:`dsp.gen2.batch.decode_replies` call per reply kind."""
        st = self._store
        todo = []           # (window, its samples), window order
        for v in self._pending:
            if v.result is not None or v.mask_from is not None or not (final or self._ready(v, buf_end, flush)):
                break
            cut = v.end > buf_end
            end = buf_end if cut else v.end
            g0, g1 = v.consts[2], v.consts[3]
            if v.start < st.start or end <= v.start:
                v.result = (None, 0j, cut, ("reply_truncated", f"no samples for the reply window after {v.cmd.name}"))
            elif g1 - g0 < 16 or end - v.start < g1:
                v.result = (None, 0j, cut, ("reply_truncated",
                                            f"window after {v.cmd.name} too short to measure the carrier"))
            else:
                v.result = (None, 0j, cut, None)
                todo.append((v, st.view(v.start, end)))
        if not todo:
            return
        # carrier (DC): the mean of each gap, one row reduction per gap length (the values of
        # np.mean per window); those rows minus their DC are the noise records (2-D, one
        # noise_stats_batch call per gap length)
        n_todo = len(todo)
        dcs = [None] * n_todo
        gaps = [None] * n_todo
        stats = [None] * n_todo
        ell0s = [v.consts[4] for v, _ in todo]
        by_len: Dict[int, list] = {}
        for k, (v, _) in enumerate(todo):
            by_len.setdefault(v.consts[3] - v.consts[2], []).append(k)
        for ks in by_len.values():
            rows = np.stack([x[v.consts[2]:v.consts[3]] for v, x in (todo[k] for k in ks)])
            dc = rows.mean(axis=1)
            rows -= dc[:, None]
            for k, d, g, st in zip(ks, dc, rows, noise_stats_batch(rows, [ell0s[k] for k in ks])):
                dcs[k], gaps[k], stats[k] = d, g, st
        xds = [x - dc for (_, x), dc in zip(todo, dcs)]
        refs = self._pool(gaps, stats, ell0s)
        self.n_windows += len(todo)
        if not self.batch:
            for (v, _), xd, dc, ref in zip(todo, xds, dcs, refs):
                v.result = (self._decode_one(v, xd, ref, v.consts[:2]), complex(dc), v.result[2], None)
            return
        # one kernel call for every kind: RN16 and EPC windows share the search pass (replies
        # to Read, rare and of any length, go to decode_reply one by one)
        ws = [v for v, _ in todo]
        search = [v.consts[:2] for v in ws]
        fast = [k for k, v in enumerate(ws) if v.kind != "read"]
        res = [None] * len(ws)
        if fast:
            got = decode_replies([xds[k] for k in fast], self.rate, [ws[k].link for k in fast],
                                 [ws[k].kind for k in fast], [refs[k] for k in fast],
                                 search_s=[search[k] for k in fast], pfa=self.pfa, blf_range=self.blf_range,
                                 max_epc_words=self.max_epc_words, fallback=False, truncated=True)
            for k, r in zip(fast, got):
                res[k] = r
        for v, xd, dc, ref, sr, r in zip(ws, xds, dcs, refs, search, res):
            if r is None:
                r = self._decode_one(v, xd, ref, sr)
            v.result = (r, complex(dc), v.result[2], None)
        self._batch_figures(ws)

    @staticmethod
    def _batch_figures(ws: List[_Window]) -> None:
        """Phase, RSSI and SNR of every decoded window of a batch (``_Window.figures``), from
        one vectorized :func:`_h_figures_many` call instead of three numpy scalar calls per
        record."""
        done = [v for v in ws if isinstance(v.result[0], ReplyDecode)]
        if done:
            figs = _h_figures_many([v.result[0].h for v in done], [v.result[0].noise_var for v in done])
            for v, f in zip(done, figs):
                v.figures = f

    def _decode_one(self, v: _Window, xd: np.ndarray, noise_ref: NoiseStats, search, mask=None,
                    search_blf=None):
        """``decode_reply`` of one window (its error text when it cannot be decoded)."""
        try:
            return decode_reply(xd, self.rate, v.link, kind=v.kind, search_s=search, pfa=self.pfa,
                                blf_range=self.blf_range, max_epc_words=self.max_epc_words,
                                mask=mask, noise_ref=noise_ref, read_words=v.words, search_blf=search_blf)
        except ValueError as e:
            return f"after {v.cmd.name}: {e}"

    def _pool(self, gaps, stats: List[NoiseStats], ell0s: List[float]) -> List[NoiseStats]:
        """Noise reference of every window of a batch, in window order: its gap pooled with
        the previous NOISE_GAPS - 1 gaps (``pool_noise_stats``); updates the gap history.
        Vectorized unless a gap's chip length differs from a window's by 2 % or more (a new
        link: then window by window, recomputing those gaps' statistics as ``_noise_ref``)."""
        hist = self._gaps
        allst = [s for _, s in hist] + list(stats)
        ell = np.asarray(ell0s, dtype=np.float64)
        blen = np.array([s.block_len for s in allst], dtype=np.float64)
        H = len(hist)
        # every gap a window pools must have been measured for (about) its chip length
        lagged = H + np.arange(len(stats))[:, None] - np.arange(NOISE_GAPS)[None, :]
        inside = lagged >= 0
        rel = blen[np.where(inside, lagged, 0)] / ell[:, None] - 1.0
        if np.all(~inside | (np.abs(rel) < 0.02)):
            var = np.array([s.var for s in allst], dtype=np.float64)
            bvar = np.array([s.block_var for s in allst], dtype=np.float64)
            n = np.array([s.n for s in allst], dtype=np.int64)
            refs = _pool_rows(var, bvar, blen, n, H)
            self._gaps = (hist + list(zip(gaps, stats)))[-NOISE_GAPS:]
            return refs
        refs = []
        for g, s, e in zip(gaps, stats, ell0s):
            self._gaps.append((g, s))
            del self._gaps[:-NOISE_GAPS]
            refs.append(self._noise_ref(e))
        return refs

    def _carrier_removed(self, w: _Window, end: int):
        """(xd, dc, t_lo, t_hi, gap, ell0) of a window: IQ minus the carrier leakage measured in
        the gap before the earliest reply start, or None (after a warning) when the window
        cannot be decoded."""
        t_lo, t_hi, g0, g1, ell0 = w.consts
        if w.start < self._store.start or end <= w.start:
            self._warn(w.start, "reply_truncated", f"no samples for the reply window after {w.cmd.name}")
            return None
        x = self._store.view(w.start, end)
        if g1 - g0 < 16 or len(x) < g1:
            self._warn(w.start, "reply_truncated", f"window after {w.cmd.name} too short to measure the carrier")
            return None
        dc = np.mean(x[g0:g1])
        xd = x - dc
        return xd, complex(dc), t_lo, t_hi, xd[g0:g1].copy(), ell0

    def _decode(self, w: _Window, end: int, cut: bool) -> None:
        """A masked window (a reply decoded again through the next command): on its own
        through ``decode_reply``; its gap does not join the noise history (already in it)."""
        prep = self._carrier_removed(w, end)
        if prep is None:
            return
        xd, dc, t_lo, t_hi, gap, ell0 = prep
        self.n_windows += 1
        mask = self._mask(self._store.view(w.start, end), w.mask_from, dc)
        search_blf = None
        blf = w.located_blf
        if blf is not None and math.isfinite(blf) and blf > 0:
            span = MASKED_SEARCH_STEPS * template_blf_step(w.link)
            search_blf = (blf * (1.0 - span), blf * (1.0 + span))
        r = self._decode_one(w, xd, self._noise_ref(ell0), (t_lo, t_hi), mask, search_blf)
        if isinstance(r, str):
            self._warn(w.start, "reply_undecodable", r)
            return
        self._handle(w, r, dc, cut)

    def _handle(self, w: _Window, r: ReplyDecode, dc: complex, cut: bool) -> None:
        """Records and warnings for a decoded window (may queue a masked re-decode first)."""
        rate = self.rate
        link = w.link
        if r.status == "truncated" and not cut:
            # the next command began inside a detected reply (seen in real captures whose
            # reader ACKs before the RN16 ends): decode again through that command with its
            # carrier dips masked; if that fails, report the partial reply, never as valid
            if w.mask_from is None and np.isfinite(r.reply_start):
                n_bits = self._frame_bits(w, r)
                if n_bits is not None:
                    dur = te.reply_duration_s(link.encoding, n_bits, r.blf_hz, link.trext)
                    w2 = _Window(w.cmd, w.kind, link, w.consts, w.start,
                                 w.start + int(np.ceil(r.reply_start + (dur + 40e-6) * rate)), w.words)
                    w2.closed = True
                    w2.mask_from = w.end - w.start
                    w2.located_blf = float(r.blf_hz)
                    self._pending.insert(0, w2)
                    return
            if np.isfinite(r.start) and np.isfinite(abs(r.h)):
                self.emit("out", self._record(w, r, dc))
                self._warn(w.start + int(r.start), "reply_cut_by_command",
                           f"reply after {w.cmd.name} cut by the next command "
                           f"({0 if r.bits is None else len(r.bits)} data bits before it)")
            return
        if cut and r.status in ("truncated", "rejected"):
            self.n_truncated += 1
            self._warn(w.start, "reply_truncated",
                       f"reply after {w.cmd.name} at sample {w.start} cut by the end of the data")
            return
        if r.status != "ok":
            return
        self.emit("out", self._record(w, r, dc))
        if w.mask_from is not None:
            self._warn(w.start + int(r.start), "reply_under_command",
                       f"reply after {w.cmd.name} decoded through the reader's next command "
                       f"(its carrier dips left out)")

    def _noise_ref(self, ell0: float) -> NoiseStats:
        """Pooled noise statistics of the last NOISE_GAPS gaps; each gap's statistics are
        computed once (again only when a new Query changes the chip length by > 2 %)."""
        for k, (gap, st) in enumerate(self._gaps):
            # each Query's measured TRcal moves ell0 slightly: recompute only on a real change
            if not abs(st.block_len / ell0 - 1.0) < 0.02:
                self._gaps[k] = (gap, noise_stats(gap, ell0))
        return pool_noise_stats([st for _, st in self._gaps])

    @staticmethod
    def _frame_bits(w: "_Window", r: ReplyDecode) -> Optional[int]:
        """Data bits of the whole frame when known from the kind (and a decoded PC or Read
        header bit)."""
        kind = w.kind
        if kind == "read":
            return read_frame_bits(r.bits, w.words) if r.bits is not None and len(r.bits) >= 1 else None
        if kind == "rn16":
            return 16
        if kind == "rn16crc":
            return 32
        if r.bits is not None and len(r.bits) >= 16:
            n_words = int("".join(str(int(b)) for b in r.bits[:5]), 2)
            n_x = 1 if r.bits[6] else 0
            return 16 + 16 * n_x + 16 * n_words + 16
        return None

    def _mask(self, x: np.ndarray, start: int, dc: complex) -> np.ndarray:
        """1 where the carrier is up, from sample ``start`` of ``x`` on (0 inside command dips,
        widened by MASK_GUARD_S on both sides)."""
        mask = np.ones(len(x), dtype=np.uint8)
        level = abs(dc)
        if level <= 0 or start >= len(x):
            return mask
        low = np.abs(x[start:]) < 0.5 * level
        g = max(1, int(round(MASK_GUARD_S * self.rate)))
        mask[start:] = 1 - _dilate(low, g)
        return mask

    def _record(self, w: _Window, r: ReplyDecode, dc: complex) -> Gen2Read:
        """The ``Gen2Read`` of a decoded window (built by ``records.make_record``: equal to
        the constructed record, without the frozen ``__init__``)."""
        sample = int(w.start + math.floor(r.start + 0.5))
        anchor = self._anchor
        if w.figures is not None and w.result is not None and w.result[0] is r:
            phase, rssi, snr = w.figures
        else:
            phase, rssi, snr = _h_figures(r.h, r.noise_var)
        gain = self.gain_db
        link = w.link
        return make_record(Gen2Read, {
            "sample": sample, "time_s": _seconds(anchor, sample), "utc": anchor.utc_at(sample),
            "kind": _RECORD_KIND.get(w.kind, "rn16"), "epc": r.epc, "rn16": r.rn16, "pc": r.pc, "xpc": r.xpc,
            "data": r.data, "error_code": r.error_code,
            "crc_ok": r.crc_ok, "collided": r.collided, "status": self._status(r), "phase_rad": phase,
            "rssi_dbfs": rssi,
            "rssi_dbm": (rssi + gain) if gain is not None and math.isfinite(rssi) else None,
            "snr_db": snr, "blf_hz": r.blf_hz, "encoding": link.encoding, "trext": link.trext,
            "freq_hz": self.freq_hz, "channel": self.channel, "t1_s": r.reply_start / self.rate,
            "dc_i": dc.real, "dc_q": dc.imag,
            "bits": "".join(str(int(b)) for b in r.bits) if (self.keep_bits and r.bits is not None) else None})

    @staticmethod
    def _status(r: ReplyDecode) -> str:
        """``Gen2Read.status``: "partial" (cut by a command or the end of the data), else
        "collided", "crc_fail" (EPC / RN16+CRC failing its CRC), "ok" for a valid read and
        "undecoded" for anything else (detected but no valid payload)."""
        if r.status == "truncated":
            return "partial"
        if r.collided:
            return "collided"
        if r.crc_ok is False:
            return "crc_fail"
        return "ok" if r.valid else "undecoded"

    def _warn(self, sample: int, code: str, message: str) -> None:
        anchor = self._anchor
        t = _seconds(anchor, sample) if anchor is not None else 0.0
        utc = anchor.utc_at(sample) if anchor is not None else None
        self.emit("out", WarningRecord(sample=int(sample), time_s=t, utc=utc, code=code, message=message))
