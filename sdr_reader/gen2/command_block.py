"""Streaming block: IQ stream in, one ``Gen2Command`` record per decoded reader command out.

``Gen2CommandBlock`` takes the complex64 RX stream at any rate, forms the envelope |x|
(averaged over groups of ``D`` input samples aligned on absolute indices, where
``D = max(1, floor(rate / env_rate_hz))``, so the PIE decoder runs at about 1-2 MS/s; one
compiled pass, :func:`dsp.native.pie.envelope`, when built and its |x| is numpy's bit for bit),
runs :class:`dsp.gen2.pie.PieDecoder` (which carries its own tail, so a command spanning a
chunk seam is decoded exactly once and the output does not depend on the chunking; its
``push_frames`` rows feed the records directly, no ``PieCommand`` per frame), parses the bits
(:func:`dsp.gen2.commands.parse_command`, cached) and emits records (filled without the
frozen dataclass ``__init__``: they equal constructed ones).

Index convention: envelope sample k covers input samples [k D, (k + 1) D) and sits at
input position k D + (D - 1) / 2; every position below is converted back to absolute
*input-rate* indices.

Record (:class:`sdr_reader.gen2.records.Gen2Command`) contents:

* ``sample``: first input sample at or after the delimiter's falling edge (ceil of the
  edge position); ``time_s``/``utc`` of that sample.
* ``end_sample``: input sample nearest to the end of the command's last symbol (the rising
  edge closing its last low pulse; T1 of a reply is measured from here).
* ``name``, ``bits`` ('0'/'1' text), ``crc_ok`` (Query CRC-5, Select/Req_RN/Read CRC-16;
  None for commands without a CRC).
* ``tari_s`` (data-0 length), ``rtcal_s``, ``trcal_s`` (Query preamble only, else None),
  ``pw_s`` (mean low-pulse width at the edge level), ``depth`` (1 - low/high, measured on
  the envelope: a band-limited capture reads shallower than the transmitted depth).
* ``fields`` (tuple of (name, value) pairs; ``record.field(name)``):

  - every command: ``start_pos``, ``end_pos`` (fractional input-rate indices of the
    delimiter's falling edge and of the command's end), ``delimiter_s`` (delimiter width).
  - Query: ``DR`` (8.0 or 21.333...), ``DR_code``, ``M`` (1/2/4/8), ``encoding`` ("FM0",
    "M2", "M4", "M8"), ``TRext`` (0/1), ``Sel``, ``Session``, ``Target`` ("A"/"B"), ``Q``,
    ``CRC5``; and, when the CRC passes and the measured TRcal gives a usable BLF:
    ``BLF_hz`` (= DR / TRcal), ``FT`` (tolerance fraction), ``T1_nom_s``, ``T1_min_s``,
    ``T1_max_s`` (per the standard, :func:`dsp.gen2.timing.link_timing`), ``T2_max_s``,
    ``window_start_s``/``window_end_s`` (:func:`dsp.gen2.timing.reply_window`, seconds
    after ``end_pos``), ``blf_in_spec`` (bool).
  - QueryRep: ``Session``. QueryAdjust: ``Session``, ``UpDn`` (+1/0/-1; other codes are dropped), ``UpDn_code``.
    ACK: ``RN16`` (int). Req_RN: ``RN16``, ``CRC16``. Read: ``MemBank``, ``WordPtr``,
    ``WordCount``, ``RN16``, ``CRC16``. Select: ``Target``, ``TargetName``, ``Action``,
    ``MemBank``, ``Pointer``, ``Length``, ``Mask``, ``Truncate``, ``CRC16``.
  - unknown: ``nbits`` (and ``code`` for 11xxxxxx prefixes).

Validity: a frame is emitted only when it is a command. Frames whose bits fit no layout
(``name`` "unknown") are dropped unless their last 16 bits are a valid CRC-16 (an 8-bit-code
command this parser does not decode, e.g. Write or Lock: emitted as "unknown" with
``crc_ok`` True); commands without a CRC (ACK, QueryRep, QueryAdjust, NAK) are dropped when a
symbol lies near the data-0/data-1 pivot (``PieCommand.margin`` < ``min_margin``, 0.2; frames of
the decoder's low-rate path, ``PieCommand.lowrate``, < ``min_margin_lowrate``, also 0.2: a lower
one recovers some commands at 20 dB but lets noise through, see
``benchmarks/gen2_commands.py --lowrate-margin``) and a QueryAdjust with an undefined UpDn code
is dropped; commands with a CRC that fails are emitted with
``crc_ok`` False (flagged). ``Gen2CommandBlock.rejected`` counts the drops by reason.

Commands without a CRC also need their frame's ``evidence`` (:func:`dsp.gen2.pie_evidence.frame_evidence`:
the pulses' matched-filter statistic against the frame's own measured noise, less the union
bound over the placements a noise frame could take) >= ln(envelope rate x ``false_alarm_s``)
(default FALSE_ALARM_S: one hour), which bounds the expected false commands from a carrier or
noise to one per ``false_alarm_s`` of stream; NaN (not measurable) leaves the margin rule alone.
The margin rule alone let ~11 false QueryReps per minute through on 0.4-0.5 MS/s carrier at
6-12 dB (``benchmarks/gen2_commands.py --false``: 32 in 8.6 min of carrier/noise over all rates,
0 with the evidence test); the test costs the weakest commands a few (10 of 4712 decoded in its noisy
command streams, all at 0.5-1 MS/s, Tari 6.25 us, 8-12 dB). Drops are counted in
``rejected["evidence"]``.

Stream health (``warn_no_commands``, on in the gen2 flowgraph): when 1 s of stream (or all of
a shorter one, from 50 ms) decodes without a single command, one ``WarningRecord`` on the
"health" port. Its code is ``commands_out_of_spec`` when the decoder saw PIE command heads
whose Tari or delimiter is outside Gen2's (:attr:`dsp.gen2.pie.PieDecoder.off_spec`: a reader
outside the standard, or a capture whose sample rate is wrong; the message gives the rate
at which they would fit), else ``no_commands``. Without it a wrong rate would give no records
at all.

Latency: the envelope is handed to the decoder in batches of at least ``batch_s`` (default
0.5 s, kept 15 ms inside the reply block's history; the decoder's fixed cost is ~0.5 ms per
call, so 0.1 s batches cost ~3.2 ms per 0.22 s of dense 2 MS/s traffic and 0.5 s ~2.5 ms), so
a record leaves at most ``batch_s`` plus one chunk and a few 100 us blocks after its command's
last sample arrived. Consumers that hold history for late commands must cover that; the block
declares it as ``latency_s`` and ``Flowgraph.start`` checks it against their ``history_s``.

On a chunk with ``lost_before`` > 0 the commands complete before the gap are emitted and
the decoder restarts at the new chunk (a command cut by the gap is dropped).
"""

import math
from fractions import Fraction
from typing import Dict, List, Optional, Tuple

import numpy as np

from dsp import crc as _crc
from dsp.gen2 import commands as _cmd
from dsp.gen2 import timing as _timing
from dsp.gen2.pie import PieCommand, PieDecoder
from dsp.indexing import ix
from dsp.native import pie as _native_pie

from ..records import WarningRecord, make_record
from ..runtime import Block, Chunk, Messages, Stream
from .records import Gen2Command

# commands without a CRC: a bit error cannot be detected, so their frames must also pass the
# decoder's timing margin (every symbol clear of the data-0/data-1 pivot)
_NO_CRC = frozenset(("ACK", "QueryRep", "QueryAdjust", "NAK"))
# smallest accepted distance of any symbol from the pivot, as a fraction of (data-1 - data-0)
MIN_NO_CRC_MARGIN = 0.2
# the same for frames of the PIE decoder's low-rate path (``PieCommand.lowrate``), whose margin
# is also bounded by the frame's noise level
MIN_NO_CRC_MARGIN_LOWRATE = 0.2
# stream time per expected false command without CRC (s) by the union bound of
# dsp.gen2.pie_evidence.frame_evidence: such a frame needs evidence >= ln(envelope rate x FALSE_ALARM_S)
FALSE_ALARM_S = 3600.0
# envelope held before each decoder call (s): the decoder's fixed cost is per call, so chunks
# are gathered; a record leaves at most this long (plus the decoder's look-ahead of a few
# blocks) after its command's samples arrived. The default is BATCH_S, or less so that it stays
# BATCH_MARGIN_S inside the history the reply block holds (sdr_reader.gen2.reply_block.HISTORY_S).
BATCH_S = 0.5
BATCH_MARGIN_S = 0.015


#: with warn_no_commands: stream decoded without any command before the warning (s), and the
#: shortest stream that gets the warning at its end
NO_COMMANDS_S = 1.0
NO_COMMANDS_MIN_S = 0.05
#: out-of-spec command heads (PieDecoder.off_spec) needed for commands_out_of_spec, and the
#: largest interquartile range of their Tari as a fraction of its median
OFF_SPEC_MIN = 8
OFF_SPEC_SPREAD = 0.15

#: the decoder's look-ahead past a command's end before it is reported (s)
LOOKAHEAD_S = 1e-3


def default_batch_s(history_s: Optional[float] = None) -> float:
    """BATCH_S, reduced to ``history_s - BATCH_MARGIN_S`` when that is shorter (never below
    10 ms); ``history_s`` None: the reply block's default ``HISTORY_S``."""
    if history_s is None:
        from .reply_block import HISTORY_S as history_s
    return max(0.01, min(BATCH_S, float(history_s) - BATCH_MARGIN_S))




class _Parser:
    """:func:`dsp.gen2.commands.parse_command` with a bounded cache and an ACK fast path.

    Returns (name, fields tuple, crc_ok) exactly as ``parse_command`` gives them. Unknown
    frames whose last 16 bits are a valid CRC-16 (an 8-bit-prefix command this parser does
    not decode: Write, Kill, Lock, ...) get ``crc_ok`` True; other unknown frames ``False``
    (the block drops those)."""

    MAX = 4096

    def __init__(self):
        self._cache: Dict[str, Tuple[str, tuple, Optional[bool]]] = {}

    def __call__(self, bits: str) -> Tuple[str, tuple, Optional[bool]]:
        if len(bits) == 18 and bits[1] == "1" and bits[0] == "0":
            return "ACK", (("RN16", int(bits[2:], 2)),), None
        r = self._cache.get(bits)
        if r is None:
            p = _cmd.parse_command(bits)
            ok = p.crc_ok
            if p.name == "unknown":
                ok = len(bits) >= 24 and bool(_crc.crc16_gen2_ok(_cmd.as_bits(bits)))
            r = (p.name, tuple(p.fields.items()), ok)
            if len(self._cache) >= self.MAX:
                self._cache.clear()
            self._cache[bits] = r
        return r


class _Clock:
    """Exact sample -> seconds for one anchor: the same value as ``TimeAnchor.seconds`` (one
    correctly rounded integer division instead of Fraction arithmetic)."""

    def __init__(self, anchor):
        self.anchor = anchor
        s = Fraction(anchor.sample)
        r = Fraction(anchor.rate)
        # (index - s) / r = (index * s.den - s.num) * r.den / (s.den * r.num)
        self._sd, self._sn = s.denominator, s.numerator
        self._rd = r.denominator
        self._den = s.denominator * r.numerator
        self.t_s = anchor.t_s
        self.utc = anchor.utc

    def offset(self, index: int) -> float:
        return ((index * self._sd - self._sn) * self._rd) / self._den


class Gen2CommandBlock(Block):
    """Reader-command decoder block (see module docstring for the record contents).

    ``env_rate_hz``: target envelope rate (default 1 MS/s: ``D = floor(rate / 1e6)``);
    ``batch_s``: envelope gathered before each decoder call (None: :func:`default_batch_s`);
    ``freq_hz``/``channel``: copied into every record; ``reply_margin_s``: margin of the
    reply window given in Query fields; ``min_margin`` / ``min_margin_lowrate``: smallest
    ``PieCommand.margin`` of a command without CRC from the decoder's trigger / low-rate path;
    ``false_alarm_s``: stream time per expected false command without CRC (the evidence
    test, see module docstring); ``decoder_options``: passed to ``PieDecoder`` (``min_depth``,
    ``block_s``, ``tari_range_s``, ``floor_frac``).

    ``rejected`` counts the decoded frames that were not emitted, by reason: "unknown" (no
    command layout matches the bit count/prefix and no valid CRC-16), "margin" (a command
    without CRC with a symbol too close to the data-0/data-1 decision pivot), "updn" (a
    QueryAdjust with an UpDn code the standard does not define), "evidence" (a command without
    CRC whose evidence is below ``min_evidence``).
    """

    inputs = {"in": Stream(np.complex64)}
    outputs = {"out": Messages(Gen2Command), "health": Messages(WarningRecord)}

    def __init__(self, env_rate_hz: float = 1e6, freq_hz: Optional[float] = None,
                 channel: Optional[int] = None, reply_margin_s: float = 20e-6, batch_s: Optional[float] = None,
                 min_margin: float = MIN_NO_CRC_MARGIN, min_margin_lowrate: float = MIN_NO_CRC_MARGIN_LOWRATE,
                 false_alarm_s: float = FALSE_ALARM_S, warn_no_commands: bool = False,
                 **decoder_options):
        super().__init__()
        self.warn_no_commands = bool(warn_no_commands)
        self._n_emitted = 0
        self._decoded_n = 0                    # input samples handed to the decoder so far
        self._warned = False
        self.batch_s = default_batch_s() if batch_s is None else float(batch_s)
        self._held: List[np.ndarray] = []      # envelope not yet pushed to the decoder
        self._held_n = 0
        self.env_rate_hz = float(env_rate_hz)
        self.freq_hz = freq_hz
        self.channel = channel
        self.reply_margin_s = float(reply_margin_s)
        self.min_margin = float(min_margin)
        self.min_margin_lowrate = float(min_margin_lowrate)
        self.false_alarm_s = float(false_alarm_s)
        self.decoder_options = decoder_options
        self.rate: Optional[Fraction] = None
        self.D = 1
        self._dec: Optional[PieDecoder] = None
        self._anchor = None
        self._clock: Optional[_Clock] = None
        self._parse = _Parser()
        self.rejected: Dict[str, int] = {"unknown": 0, "margin": 0, "updn": 0, "evidence": 0}
        self._pend = np.zeros(0, dtype=np.float32)
        self._pend_start: Optional[int] = None

    # ------------------------------------------------------------------ lifecycle

    @property
    def latency_s(self):
        """Records trail their command's samples by at most ``batch_s`` plus the look-ahead,
        counted from the start of the chunk during which they leave (``runtime.Block``)."""
        return {"out": self.batch_s + LOOKAHEAD_S}
    def start(self, rates: Dict[str, Optional[Fraction]]):
        self.rate = Fraction(rates["in"])
        self.D = max(1, int(float(self.rate) // self.env_rate_hz))
        self._s_dur = self.D / float(self.rate)
        self._half = (self.D - 1) / 2.0
        # frames without CRC: evidence >= ln(envelope samples per false alarm), see frame_evidence
        self.min_evidence = math.log(float(self.rate) / self.D * self.false_alarm_s)
        return {}

    def reset(self) -> None:
        self._dec = None
        self._held = []
        self._held_n = 0
        self._pend = np.zeros(0, dtype=np.float32)
        self._pend_start = None

    def finish(self) -> None:
        self._end_segment()
        if self._decoded_n >= NO_COMMANDS_MIN_S * float(self.rate or 0):
            self._check_commands(final=True)
        self.reset()

    def _end_segment(self) -> None:
        if self._dec is not None:
            self._push_held()
            self._emit_all(self._dec.flush_frames())

    def _push_held(self) -> None:
        if self._held:
            env = self._held                     # the decoder joins the pieces to its tail at once
            self._decoded_n += self._held_n * self.D
            self._held = []
            self._held_n = 0
            self._emit_all(self._dec.push_frames(env))
            self._check_commands(final=False)

    def process(self, port: str, chunk: Chunk) -> None:
        expected = None if self._pend_start is None else self._pend_start + self._pend.size
        if self._dec is not None and (chunk.lost_before or chunk.start != expected):
            self._end_segment()                         # a gap: end the stream segment here
            self.reset()
        if chunk.anchor is not self._anchor:
            self._anchor = chunk.anchor
            self._clock = _Clock(chunk.anchor)
        start = chunk.start
        D = self.D
        if self._pend_start is None:
            first = -(-start // D) * D                  # first group boundary at/after start
            if first >= start + len(chunk.data):
                return                                  # no complete group can start yet
            iq = chunk.data[first - start:]
            self._pend_start = first
            env_rate = float(self.rate) / D
            self._dec = PieDecoder(env_rate, start_index=first // D, evidence_target=self.min_evidence,
                                   **self.decoder_options)
        else:
            iq = chunk.data
        env = self._envelope(iq)
        # hold the envelope until batch_s of it is pending (the decoder's cost is mostly per call)
        if env.size:
            self._held.append(env)
            self._held_n += env.size
        if self._held_n * D >= self.batch_s * float(self.rate):
            self._push_held()

    def _envelope(self, iq: np.ndarray) -> np.ndarray:
        """The envelope samples complete with the IQ samples ``iq`` (which follow the pending
        ones): |x| (float32, ``np.abs``) averaged over groups of D (:meth:`_group_means`). The
        compiled kernel (:func:`dsp.native.pie.envelope`, the same float32 values bit for bit)
        forms |x| and the group means of the whole groups in one pass; numpy otherwise."""
        D = self.D
        p = self._pend.size
        k = (D - p) % D                                 # samples completing the pending group
        if iq.size >= k:
            body = iq[k:]
            n = body.size - body.size % D
            env = _native_pie.envelope(body[:n], D)
            if env is not None:
                if p:                                   # the group straddling the last chunk: numpy
                    head = self._group_means(np.abs(iq[:k]).astype(np.float32, copy=False))
                    env = np.concatenate([head, env]) if head.size else env
                self._pend = np.abs(body[n:]).astype(np.float32, copy=False)
                self._pend_start += n
                return env
        a = np.abs(iq).astype(np.float32, copy=False)
        if D == 1:
            self._pend_start += a.size
            return a
        return self._group_means(a)

    def _group_means(self, a: np.ndarray) -> np.ndarray:
        """Means of the complete groups of D envelope samples in (pending samples + ``a``).

        Every group's sum is formed from its own D samples in a fixed order (strided adds for
        D < 4, one pairwise reduction per group otherwise), so the result does not depend on
        where chunks were cut; only the group straddling the previous chunk is copied."""
        D = self.D
        p = self._pend.size
        head = None
        if p:
            k = D - p
            if a.size < k:
                self._pend = np.concatenate([self._pend, a])
                return a[:0]
            head = np.concatenate([self._pend, a[:k]])
            a = a[k:]
        ng = a.size // D
        n = ng * D
        if D < 4:
            env = np.add(a[0:n:D], a[1:n:D]) if D > 1 else a[:n].copy()
            for j in range(2, D):                       # strided adds: faster than reshape().mean(1)
                env += a[j:n:D]
            if head is not None:
                h = head[0:1].copy()
                for j in range(1, D):
                    h += head[j:j + 1]
                env = np.concatenate([h, env])
        else:
            env = np.add.reduceat(a[:n], ix(np.arange(0, n, D))) if ng else a[:0].copy()
            if head is not None:
                env = np.concatenate([np.add.reduceat(head, [0]), env])
        env *= np.float32(1.0 / D)
        self._pend = a[n:].copy()
        self._pend_start += (ng + (head is not None)) * D
        return env

    # ------------------------------------------------------------------ records
    def _emit_all(self, frames: List[Tuple[list, str]]) -> None:
        rec = self._record
        for row, bits in frames:
            r = rec(row, bits)
            if r is not None:
                self._n_emitted += 1
                self.emit("out", r)

    def _check_commands(self, final: bool) -> None:
        """With ``warn_no_commands``: once NO_COMMANDS_S of stream (or, at the end, all of a
        shorter one) has been decoded without a single command, one ``WarningRecord`` on
        "health": ``commands_out_of_spec`` when at least OFF_SPEC_MIN command heads had PIE's
        relative timing but a Tari or delimiter outside Gen2's, clustered (a reader outside
        the standard, or a capture whose sample rate is wrong: the message gives the rates at
        which their median delimiter would be Gen2's 12.5 us and their Tari 25 us), else
        ``no_commands``."""
        if (not self.warn_no_commands or self._warned or self._n_emitted
                or (not final and self._decoded_n < NO_COMMANDS_S * float(self.rate))):
            return
        self._warned = True
        rate = float(self.rate)
        secs = self._decoded_n / rate
        sample = int(self._pend_start or 0)
        env_rate = rate / self.D
        heads = np.array(list(self._dec.off_spec.values()) if self._dec is not None else [], dtype=np.float64)
        code = "no_commands"
        msg = (f"no reader command decoded in the first {secs:.2f} s of stream: no Gen2 reads without the "
               "reader's commands (a capture without them, a reader outside Gen2 timing, or a wrong sample rate)")
        if len(heads) >= OFF_SPEC_MIN:
            tari, delim = np.median(heads, axis=0) / env_rate
            q1, q3 = np.percentile(heads[:, 0], [25, 75])
            if (q3 - q1) <= OFF_SPEC_SPREAD * np.median(heads[:, 0]):
                code = "commands_out_of_spec"
                msg = (f"no reader command decoded in the first {secs:.2f} s, but {len(heads)} PIE command heads "
                       f"with Tari {tari * 1e6:.3g} us and delimiter {delim * 1e6:.3g} us, outside Gen2 (Tari "
                       f"6.25-25 us, delimiter 12.5 us): is the sample rate right ({rate:.6g} S/s)? Gen2's "
                       f"12.5 us delimiter would mean about {rate * delim / 12.5e-6:.3g} S/s, a 25 us Tari "
                       f"{rate * tari / 25e-6:.3g} S/s")
        anchor = self._anchor
        self.emit("health", WarningRecord(sample=sample, time_s=anchor.seconds(sample) if anchor else 0.0,
                                          utc=anchor.utc_at(sample) if anchor else None, code=code, message=msg))

    def _in_pos(self, env_pos: float) -> float:
        return env_pos * self.D + (self.D - 1) / 2.0

    def to_record(self, c: PieCommand) -> Optional[Gen2Command]:
        """Turn a decoded PIE frame (envelope positions) into a record (input-rate indices);
        None for a frame that is not a valid command (counted in ``rejected``)."""
        row = [c.start, c.end, c.delimiter, c.tari, c.rtcal, math.nan if c.trcal is None else c.trcal, c.pw,
               c.high, c.low, c.depth, c.margin, 1.0 if c.lowrate else 0.0, c.evidence]
        return self._record(row, c.bits)

    def _record(self, row: list, bits: str) -> Optional[Gen2Command]:
        """:meth:`to_record` of a frame given as :meth:`dsp.gen2.pie.PieDecoder.push_frames`
        rows it: start, end, delimiter, tari, rtcal, trcal (NaN: no preamble), pw, high, low,
        depth, margin, lowrate (1.0: the decoder's low-rate path)."""
        start, end, delimiter, tari, rtcal, trcal, pw, _high, _low, depth, margin, lowrate, evidence = row
        name, pfields, crc_ok = self._parse(bits)
        if crc_ok is None:
            if name in _NO_CRC:
                if margin < (self.min_margin_lowrate if lowrate else self.min_margin):
                    self.rejected["margin"] += 1
                    return None
                if evidence < self.min_evidence:           # NaN (not measurable): margin rule only
                    self.rejected["evidence"] += 1
                    return None
                if name == "QueryAdjust" and pfields[1][1] is None:
                    self.rejected["updn"] += 1
                    return None
        elif not crc_ok and name == "unknown":
            self.rejected["unknown"] += 1
            return None
        D = self.D
        s_dur = self._s_dur                                # seconds per envelope sample
        half = self._half
        start_pos, end_pos = start * D + half, end * D + half
        sample = math.ceil(start_pos - 1e-9)
        fields = (("start_pos", start_pos), ("end_pos", end_pos), ("delimiter_s", delimiter * s_dur)) + pfields
        rtcal_s = rtcal * s_dur
        trcal_s = None
        if trcal == trcal:                                 # not NaN: the frame has a preamble
            trcal_s = trcal * s_dur
            if name == "Query" and crc_ok and trcal_s:
                fields += self._query_timing(pfields[0][1], rtcal_s, trcal_s)
        clk = self._clock
        off = clk.offset(sample)
        utc = clk.utc
        values = {
            "sample": sample, "time_s": clk.t_s + off, "utc": None if utc is None else utc + off,
            "name": name, "bits": bits, "fields": fields, "crc_ok": crc_ok,
            "tari_s": tari * s_dur, "rtcal_s": rtcal_s, "trcal_s": trcal_s, "pw_s": pw * s_dur,
            "depth": depth, "end_sample": math.floor(end_pos + 0.5), "freq_hz": self.freq_hz,
            "channel": self.channel}
        return make_record(Gen2Command, values)

    def _query_timing(self, dr, rtcal_s: float, trcal_s: float) -> tuple:
        """The link-timing fields of a Query with a valid CRC (see the module docstring): the
        values of :func:`dsp.gen2.timing.link_timing` and :func:`dsp.gen2.timing.reply_window`,
        composed from the same timing functions without building a ``LinkTiming``."""
        T = _timing
        d = T.dr_value(dr)
        blf = T.blf_hz(d, trcal_s)
        ft = T.frequency_tolerance(d, blf)
        t1n, t1lo, t1hi = T.t1_bounds(rtcal_s, 1.0 / blf, ft)
        m = self.reply_margin_s
        w0 = max(0.0, T.t1_bounds(rtcal_s, 1.0 / (blf * (1 + ft)), ft)[1] - m)
        w1 = T.t1_bounds(rtcal_s, 1.0 / (blf * (1 - ft)), ft)[2] + m
        return (("BLF_hz", blf), ("FT", ft), ("T1_nom_s", t1n), ("T1_min_s", t1lo), ("T1_max_s", t1hi),
                ("T2_max_s", T.t2_bounds(1.0 / blf)[1]), ("window_start_s", w0), ("window_end_s", w1),
                ("blf_in_spec", T.blf_in_spec(d, blf)))
