"""Block that cuts the reply window after each reader command and decodes the tag reply.

Ports: ``in`` = the capture's IQ stream (complex64, *input rate*: its absolute indices are the
ones records use), ``commands`` = :class:`~sdr_reader.gen2.records.Gen2Command` messages (from
the command decoder, each with ``sample`` and ``end_sample`` at the same rate); ``out`` =
:class:`~sdr_reader.gen2.records.Gen2Read` records plus ``WarningRecord`` / ``StreamHealth``.

Which commands expect a reply: Query, QueryRep, QueryAdjust -> RN16; ACK -> PC + EPC + CRC;
Req_RN -> RN16 + CRC. The link (encoding, TRext, BLF = DR / TRcal, RTcal) comes from the
last Query (``default_link`` until one is seen). The window runs from the command's end to
the next command's start, or to T1max + the longest possible reply when no command follows.
The carrier leakage (DC) is measured in the gap before the earliest reply start (from 4 us
after the command's end) and subtracted; that gap, pooled with the gaps of the previous 7
windows, is the decoder's noise reference (thresholds, SNR, collision test): each gap's
statistics (``dsp.gen2.reply.noise_stats``) are computed once and pooled by sample count.
Every ``Gen2Read`` carries ``status`` ("ok", "partial", "collided", "crc_fail", "undecoded").
Decoding is batched (``batch=True``, the default): windows are decoded when a chunk arrives,
all those complete by then together, through :func:`dsp.gen2.batch.decode_replies` (stacked
windows, one search / Viterbi / fit for all; windows it is not confident about go to
:func:`dsp.gen2.reply.decode_reply`). Waiting for the chunk also means the next command
has been reported, so a window always ends at the next command's start (decoding at each
command message, ``batch=False``, can decode a window before a late-reported command closes it).
The gap statistics of the batch are computed together and pooled in window order, so every
window gets the noise reference it would get alone. Only reply windows are touched, never
the whole stream.

Held memory is one window plus 50 ms of history (bounded: about 14 ms at BLF 40 kHz FM0 for a 496-bit EPC).
A reply cut by the end of the stream or by a gap yields a ``WarningRecord`` (code
``reply_truncated``) and no read. A reply overlapped by the *next command* (a reader that
does not wait for the reply's end) is decoded again over its whole length with the
command's carrier dips masked out (the tag keeps backscattering while the carrier is up);
a valid frame then comes with a ``WarningRecord`` ``reply_under_command``. Otherwise it yields a ``Gen2Read`` with ``rn16``/``epc`` None (phase, RSSI, BLF
and T1 measured on the part received; ``bits`` the whole data bits before the cut) and a
``WarningRecord`` ``reply_cut_by_command``.
"""

from typing import Dict, List, Optional

import numpy as np
from scipy.ndimage import maximum_filter1d

from dsp.gen2 import tag_encoding as te
from dsp.gen2.batch import decode_replies, noise_stats_batch
from dsp.gen2.reply import (LinkParams, NoiseStats, ReplyDecode, decode_reply, noise_stats, pool_noise_stats,
                            t1_search_range_s)
from ..records import WarningRecord
from ..runtime import Block, Chunk, Messages, Stream
from .records import Gen2Command, Gen2Read

REPLY_KIND = {"Query": "rn16", "QueryRep": "rn16", "QueryAdjust": "rn16", "ACK": "epc",
              "Req_RN": "rn16crc"}
_M_TO_ENC = {1: "FM0", 2: "M2", 4: "M4", 8: "M8", 0: "FM0", 3: "M8"}
DC_GUARD_S = 4e-6
HISTORY_S = 0.05
NOISE_GAPS = 8
MASK_GUARD_S = 6e-6
#: batched mode: drain on a command message too once this many windows wait
MAX_PENDING = 256


def link_from_query(cmd: Gen2Command) -> Optional[LinkParams]:
    """Link parameters of a decoded Query record (None when a field is missing)."""
    m = cmd.field("M")
    dr = cmd.field("DR")
    trext = cmd.field("TRext")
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
    __slots__ = ("cmd", "kind", "link", "start", "end", "closed", "mask_from", "result")

    def __init__(self, cmd, kind, link, start, end):
        self.cmd, self.kind, self.link, self.start, self.end = cmd, kind, link, start, end
        self.closed = False
        self.mask_from = None      # window offset where an overlapping command begins
        self.result = None         # (ReplyDecode or error text or None, dc, cut) once batch-decoded


class Gen2ReplyBlock(Block):
    """Decode the tag reply after every command that expects one (see module docstring).

    Options: ``default_link`` (LinkParams used before the first Query), ``gain_db`` (receive
    chain calibration: dBm = dBFS + gain_db; None -> no dBm), ``freq_hz``/``channel``
    (copied into records), ``pfa`` (presence-detector false-alarm bound per window),
    ``blf_range`` (BLF search half-width, default 0.22), ``keep_bits`` (records carry the bits),
    ``batch`` (decode the windows that are complete in a chunk together through
    :func:`dsp.gen2.batch.decode_replies`, which falls back to ``decode_reply`` per window
    when not confident; False: every window through ``decode_reply``).
    """

    inputs = {"in": Stream(np.complex64), "commands": Messages(Gen2Command)}
    outputs = {"out": Messages(object)}

    def __init__(self, default_link: Optional[LinkParams] = None, gain_db: Optional[float] = None,
                 freq_hz: Optional[float] = None, channel: Optional[int] = None, pfa: float = 1e-3,
                 blf_range: float = 0.22, keep_bits: bool = False, max_epc_words: int = 31,
                 batch: bool = True):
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
        self._buf = np.zeros(0, dtype=np.complex64)
        self._buf_start = 0
        self._anchor = None
        self._link = self.default_link
        self._pending: List[_Window] = []
        self._gaps: List[tuple] = []     # (gap samples, NoiseStats)

    def process(self, port: str, item) -> None:
        if port == "commands":
            self._on_command(item)
            # batched: windows are decoded when a chunk arrives (all that completed in it at
            # once); a long run of commands without a chunk still drains
            if not self.batch or len(self._pending) > MAX_PENDING:
                self._drain(final=False)
        else:
            self._on_chunk(item)
            self._drain(final=False)

    def finish(self) -> None:
        self._drain(final=True)

    # ---------------------------------------------------------------- inputs
    def _on_chunk(self, chunk: Chunk) -> None:
        if self.rate is None:
            self.rate = float(chunk.rate)
        if chunk.lost_before and self._pending:
            for w in self._pending:
                self._warn(w.start, "reply_truncated", f"samples lost inside the reply window after {w.cmd.name}")
            self._pending = []
        if chunk.lost_before or chunk.start != self._buf_start + len(self._buf):
            self._buf = np.zeros(0, dtype=np.complex64)
            self._buf_start = chunk.start
        self._anchor = chunk.anchor
        self._buf = np.concatenate((self._buf, np.asarray(chunk.data, dtype=np.complex64)))
        self._trim()

    def _on_command(self, cmd: Gen2Command) -> None:
        for w in self._pending:           # the next command closes open windows
            if not w.closed and cmd.sample > w.start:
                w.end = min(w.end, int(cmd.sample))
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
        link = self._link
        rate = self.rate
        n_bits = {"rn16": 16, "rn16crc": 32}.get(kind, 16 + 32 + 16 * self.max_epc_words + 16)
        _, t_hi = t1_search_range_s(link)
        span = t_hi + te.reply_duration_s(link.encoding, n_bits, link.blf_hz * (1 - self.blf_range),
                                          link.trext) + 20e-6
        start = int(cmd.end_sample)
        self._pending.append(_Window(cmd, kind, link, start, start + int(np.ceil(span * rate))))

    # ---------------------------------------------------------------- work
    def _trim(self) -> None:
        # keep HISTORY_S of samples even without a pending window: the command decoder may
        # report a command a chunk after its samples went by.
        hist = int(HISTORY_S * (self.rate or 0.0))
        keep_from = min([w.start for w in self._pending] + [self._buf_start + len(self._buf) - hist])
        drop = keep_from - self._buf_start
        if drop > 0:
            drop = min(drop, len(self._buf))
            self._buf = self._buf[drop:]
            self._buf_start += drop

    def _drain(self, final: bool) -> None:
        buf_end = self._buf_start + len(self._buf)
        while self._pending:
            w = self._pending[0]
            if w.end > buf_end and not final:
                break
            if w.result is not None:
                self._pending.pop(0)
                r, dc, cut = w.result
                if isinstance(r, str):
                    self._warn(w.start, "reply_undecodable", r)
                elif r is not None:
                    self._handle(w, r, dc, cut)
                continue
            if not self.batch or w.mask_from is not None:
                self._pending.pop(0)
                self._decode(w, min(w.end, buf_end), cut=w.end > buf_end)
                continue
            self._decode_batch(buf_end, final)
        self._trim()

    def _decode_batch(self, buf_end: int, final: bool) -> None:
        """Decode the leading run of ready, unmasked windows together; results are stored on
        the windows and handled in order by ``_drain`` (so records keep the window order)."""
        ready = []
        for v in self._pending:
            if (v.end > buf_end and not final) or v.result is not None or v.mask_from is not None:
                break
            ready.append(v)
        # carrier removal per window, then the gap statistics of all windows in one batch,
        # pooled in window order (each window's reference: its own gap + the previous ones)
        pre = [(v, v.end > buf_end, self._carrier_removed(v, min(v.end, buf_end))) for v in ready]
        todo = [(k, p[2]) for k, p in enumerate(pre) if p[2] is not None]
        stats = noise_stats_batch([p[4] for _, p in todo], [p[5] for _, p in todo]) if todo else []
        st_of = {k: st for (k, _), st in zip(todo, stats)}
        groups: Dict[str, list] = {}
        for k, (v, cut, prep) in enumerate(pre):
            v.result = (None, 0j, cut)
            if prep is None:
                continue
            xd, dc, t_lo, t_hi, gap, ell0 = prep
            self.n_windows += 1
            self._gaps.append((gap, st_of[k]))
            del self._gaps[:-NOISE_GAPS]
            v.result = (None, dc, cut)
            groups.setdefault(v.kind, []).append((v, xd, self._noise_ref(ell0), (t_lo, t_hi)))
        for kind, items in groups.items():
            res = decode_replies([it[1] for it in items], self.rate, [it[0].link for it in items], kind,
                                 [it[2] for it in items], search_s=[it[3] for it in items], pfa=self.pfa,
                                 blf_range=self.blf_range, max_epc_words=self.max_epc_words, fallback=False)
            for (v, xd, noise_ref, (t_lo, t_hi)), r in zip(items, res):
                if r is None:
                    try:
                        r = decode_reply(xd, self.rate, v.link, kind=kind, search_s=(t_lo, t_hi), pfa=self.pfa,
                                         blf_range=self.blf_range, max_epc_words=self.max_epc_words,
                                         noise_ref=noise_ref)
                    except ValueError as e:
                        r = f"after {v.cmd.name}: {e}"
                v.result = (r, v.result[1], v.result[2])

    def _carrier_removed(self, w: _Window, end: int):
        """(xd, dc, t_lo, t_hi, gap, ell0) of a window: IQ minus the carrier leakage measured in
        the gap before the earliest reply start, or None (after a warning) when the window
        cannot be decoded."""
        rate = self.rate
        link = w.link
        i0 = w.start - self._buf_start
        i1 = end - self._buf_start
        if i0 < 0 or i1 <= i0:
            self._warn(w.start, "reply_truncated", f"no samples for the reply window after {w.cmd.name}")
            return None
        x = self._buf[i0:i1]
        t_lo, t_hi = t1_search_range_s(link)
        g0 = int(round(DC_GUARD_S * rate))
        g1 = int(t_lo * rate) - 1
        if g1 - g0 < 16 or len(x) < g1:
            self._warn(w.start, "reply_truncated", f"window after {w.cmd.name} too short to measure the carrier")
            return None
        dc = complex(np.mean(x[g0:g1]))
        xd = x - np.complex64(dc)
        return xd, dc, t_lo, t_hi, xd[g0:g1].copy(), rate / (2.0 * link.blf_hz)

    def _prepare(self, w: _Window, end: int):
        """Carrier removal and noise reference of a window: (xd, dc, noise_ref, t_lo, t_hi),
        or None (after a warning) when the window cannot be decoded."""
        prep = self._carrier_removed(w, end)
        if prep is None:
            return None
        xd, dc, t_lo, t_hi, gap, ell0 = prep
        self.n_windows += 1
        # noise reference: this gap pooled with the last NOISE_GAPS gaps (each around its own
        # DC), so the collision test compares the residual with a precise noise level
        if w.mask_from is None:
            self._gaps.append((gap, noise_stats(gap, ell0)))
            del self._gaps[:-NOISE_GAPS]
        return xd, dc, self._noise_ref(ell0), t_lo, t_hi

    def _decode(self, w: _Window, end: int, cut: bool) -> None:
        prep = self._prepare(w, end)
        if prep is None:
            return
        xd, dc, noise_ref, t_lo, t_hi = prep
        mask = self._mask(self._buf[w.start - self._buf_start:end - self._buf_start], w.mask_from, dc) if w.mask_from is not None else None
        try:
            r = decode_reply(xd, self.rate, w.link, kind=w.kind, search_s=(t_lo, t_hi),
                             pfa=self.pfa, blf_range=self.blf_range, max_epc_words=self.max_epc_words,
                             mask=mask, noise_ref=noise_ref)
        except ValueError as e:
            self._warn(w.start, "reply_undecodable", f"after {w.cmd.name}: {e}")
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
                n_bits = self._frame_bits(w.kind, r)
                if n_bits is not None:
                    dur = te.reply_duration_s(link.encoding, n_bits, r.blf_hz, link.trext)
                    w2 = _Window(w.cmd, w.kind, link, w.start,
                                 w.start + int(np.ceil(r.reply_start + (dur + 40e-6) * rate)))
                    w2.closed = True
                    w2.mask_from = w.end - w.start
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
    def _frame_bits(kind: str, r: ReplyDecode) -> Optional[int]:
        """Data bits of the whole frame when known from the kind (and a decoded PC)."""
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
        low = (np.abs(x[start:]) < 0.5 * level).astype(np.uint8)
        g = max(1, int(round(MASK_GUARD_S * self.rate)))
        low = maximum_filter1d(low, size=2 * g + 1)
        mask[start:] = 1 - low
        return mask

    def _record(self, w: _Window, r: ReplyDecode, dc: complex) -> Gen2Read:
        sample = int(w.start + int(np.floor(r.start + 0.5)))
        anchor = self._anchor
        rssi = r.rssi_dbfs
        return Gen2Read(
            sample=sample, time_s=anchor.seconds(sample), utc=anchor.utc_at(sample),
            kind="epc" if w.kind == "epc" else "rn16", epc=r.epc, rn16=r.rn16, pc=r.pc, xpc=r.xpc,
            crc_ok=r.crc_ok, collided=r.collided, status=self._status(r), phase_rad=r.phase_rad, rssi_dbfs=rssi,
            rssi_dbm=(rssi + self.gain_db) if self.gain_db is not None and np.isfinite(rssi) else None,
            snr_db=r.snr_db, blf_hz=r.blf_hz, encoding=w.link.encoding, trext=w.link.trext,
            freq_hz=self.freq_hz, channel=self.channel, t1_s=r.reply_start / self.rate,
            dc_i=dc.real, dc_q=dc.imag,
            bits="".join(str(int(b)) for b in r.bits) if (self.keep_bits and r.bits is not None) else None)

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
        t = anchor.seconds(sample) if anchor is not None else 0.0
        utc = anchor.utc_at(sample) if anchor is not None else None
        self.emit("out", WarningRecord(sample=int(sample), time_s=t, utc=utc, code=code, message=message))
