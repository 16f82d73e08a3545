"""Streaming block: IQ stream in, one ``Gen2Command`` record per decoded reader command out.

``Gen2CommandBlock`` takes the complex64 RX stream at any rate, forms the envelope |x|
(averaged over groups of ``D`` input samples aligned on absolute indices, where
``D = max(1, floor(rate / env_rate_hz))``, so the PIE decoder runs at about 1-2 MS/s),
runs :class:`dsp.gen2.pie.PieDecoder` (which carries its own tail, so a command spanning a
chunk seam is decoded exactly once and the output does not depend on the chunking),
parses the bits (:func:`dsp.gen2.commands.parse_command`) and emits records.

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
  - QueryRep: ``Session``. QueryAdjust: ``Session``, ``UpDn`` (+1/0/-1/None), ``UpDn_code``.
    ACK: ``RN16`` (int). Req_RN: ``RN16``, ``CRC16``. Read: ``MemBank``, ``WordPtr``,
    ``WordCount``, ``RN16``, ``CRC16``. Select: ``Target``, ``TargetName``, ``Action``,
    ``MemBank``, ``Pointer``, ``Length``, ``Mask``, ``Truncate``, ``CRC16``.
  - unknown: ``nbits`` (and ``code`` for 11xxxxxx prefixes).

On a chunk with ``lost_before`` > 0 the commands complete before the gap are emitted and
the decoder restarts at the new chunk (a command cut by the gap is dropped).
"""

from fractions import Fraction
from typing import Dict, List, Optional

import numpy as np

from dsp.gen2 import commands as _cmd
from dsp.gen2 import timing as _timing
from dsp.gen2.pie import PieCommand, PieDecoder

from ..runtime import Block, Chunk, Messages, Stream
from .records import Gen2Command


class Gen2CommandBlock(Block):
    """Reader-command decoder block (see module docstring for the record contents).

    ``env_rate_hz``: target envelope rate (default 1 MS/s: ``D = floor(rate / 1e6)``);
    ``freq_hz``/``channel``: copied into every record; ``reply_margin_s``: margin of the
    reply window given in Query fields; ``decoder_options``: passed to ``PieDecoder``
    (``min_depth``, ``block_s``, ``tari_range_s``, ``floor_frac``).
    """

    inputs = {"in": Stream(np.complex64)}
    outputs = {"out": Messages(Gen2Command)}

    def __init__(self, env_rate_hz: float = 1e6, freq_hz: Optional[float] = None,
                 channel: Optional[int] = None, reply_margin_s: float = 20e-6, **decoder_options):
        super().__init__()
        self.env_rate_hz = float(env_rate_hz)
        self.freq_hz = freq_hz
        self.channel = channel
        self.reply_margin_s = float(reply_margin_s)
        self.decoder_options = decoder_options
        self.rate: Optional[Fraction] = None
        self.D = 1
        self._dec: Optional[PieDecoder] = None
        self._anchor = None
        self._pend = np.zeros(0, dtype=np.float32)
        self._pend_start: Optional[int] = None

    # ------------------------------------------------------------------ lifecycle
    def start(self, rates: Dict[str, Optional[Fraction]]):
        self.rate = Fraction(rates["in"])
        self.D = max(1, int(float(self.rate) // self.env_rate_hz))
        return {}

    def reset(self) -> None:
        self._dec = None
        self._pend = np.zeros(0, dtype=np.float32)
        self._pend_start = None

    def finish(self) -> None:
        if self._dec is not None:
            self._emit_all(self._dec.flush())
        self.reset()

    def process(self, port: str, chunk: Chunk) -> None:
        expected = None if self._pend_start is None else self._pend_start + self._pend.size
        if self._dec is not None and (chunk.lost_before or chunk.start != expected):
            self._emit_all(self._dec.flush())          # a gap: end the stream segment here
            self.reset()
        self._anchor = chunk.anchor
        start = chunk.start
        D = self.D
        if self._pend_start is None:
            first = -(-start // D) * D                  # first group boundary at/after start
            if first >= start + len(chunk.data):
                return                                  # no complete group can start yet
            a = np.abs(chunk.data[first - start:]).astype(np.float32, copy=False)
            start = first
            self._pend_start = first
            env_rate = float(self.rate) / D
            self._dec = PieDecoder(env_rate, start_index=first // D, **self.decoder_options)
        else:
            a = np.abs(chunk.data).astype(np.float32, copy=False)
        if D == 1:
            env = a
            self._pend_start = start + a.size
        else:
            buf = np.concatenate([self._pend, a]) if self._pend.size else a
            ng = buf.size // D
            env = buf[0:ng * D:D].copy()
            for k in range(1, D):                       # strided adds: faster than reshape().mean(1)
                env += buf[k:ng * D:D]
            env *= np.float32(1.0 / D)
            self._pend = buf[ng * D:].copy()
            self._pend_start += ng * D
        self._emit_all(self._dec.push(env))

    # ------------------------------------------------------------------ records
    def _emit_all(self, cmds: List[PieCommand]) -> None:
        for c in cmds:
            self.emit("out", self.to_record(c))

    def _in_pos(self, env_pos: float) -> float:
        return env_pos * self.D + (self.D - 1) / 2.0

    def to_record(self, c: PieCommand) -> Gen2Command:
        """Turn a decoded PIE frame (envelope positions) into a record (input-rate indices)."""
        D, rate = self.D, float(self.rate)
        s_dur = D / rate                                   # seconds per envelope sample
        start_pos, end_pos = self._in_pos(c.start), self._in_pos(c.end)
        sample = int(np.ceil(start_pos - 1e-9))
        end_sample = int(np.floor(end_pos + 0.5))
        p = _cmd.parse_command(c.bits)
        fields = [("start_pos", float(start_pos)), ("end_pos", float(end_pos)),
                  ("delimiter_s", c.delimiter * s_dur)]
        fields += list(p.fields.items())
        rtcal_s = c.rtcal * s_dur
        trcal_s = c.trcal * s_dur if c.trcal is not None else None
        if p.name == "Query" and p.crc_ok and trcal_s:
            t = _timing.link_timing(p.fields["DR"], rtcal_s, trcal_s)
            w0, w1 = _timing.reply_window(t, self.reply_margin_s)
            fields += [("BLF_hz", t.blf_hz), ("FT", t.ft), ("T1_nom_s", t.t1_nom_s), ("T1_min_s", t.t1_min_s),
                       ("T1_max_s", t.t1_max_s), ("T2_max_s", t.t2_max_s), ("window_start_s", w0),
                       ("window_end_s", w1), ("blf_in_spec", t.in_spec)]
        anchor = self._anchor
        return Gen2Command(
            sample=sample, time_s=anchor.seconds(sample), utc=anchor.utc_at(sample),
            name=p.name, bits=c.bits, fields=tuple(fields), crc_ok=p.crc_ok,
            tari_s=c.tari * s_dur, rtcal_s=rtcal_s, trcal_s=trcal_s, pw_s=c.pw * s_dur,
            depth=c.depth, end_sample=end_sample, freq_hz=self.freq_hz, channel=self.channel)
