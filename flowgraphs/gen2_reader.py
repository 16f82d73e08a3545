"""Protocol module ``gen2`` for ``sdr-reader process CAPTURE --protocol gen2 --out reads.jsonl``.

Graph (one thread, see ``sdr_reader.runtime``)::

    source --> Gen2CommandBlock ("commands") --+--> Gen2ReplyBlock --> on_record (Gen2Read, warnings)
       |              |                        +--> on_record (Gen2Command, with --commands)
       |              +-- "health" --> on_record (WarningRecord no_commands / commands_out_of_spec)
       +-----> Gen2ReplyBlock.in (IQ at the input rate)
       +-----> CarrierMonitor --> on_record (StreamHealth "clipping", WarningRecord no_carrier / carrier_dropout)

Every output record goes to ``on_record``. The summary (:class:`Summary`) lists, per EPC,
the number of reads, the circular-mean phase (records.py convention), the mean RSSI (dBFS
and dBm when ``--gen2-gain-db`` is given, averaged in dB) and the mean SNR.
"""

import math
from typing import Any, Callable, Dict, List, Optional

import numpy as np

from dsp.gen2.channel_fit import circular_mean
from dsp.gen2.reply import LinkParams
from sdr_reader.errors import InputError
from sdr_reader.gen2.command_block import Gen2CommandBlock
from sdr_reader.gen2.reply_block import DRAIN_S, HISTORY_S, MIN_LATENCY_S, Gen2ReplyBlock, latency_settings
from sdr_reader.records import StreamHealth, WarningRecord
from sdr_reader.runtime import Block, Chunk, Flowgraph, FunctionSink, Messages, Stream

ENCODINGS = ("FM0", "M2", "M4", "M8")
#: read latency bound of the reply block's defaults (files: throughput first)
FILE_LATENCY_S = DRAIN_S + HISTORY_S
#: default read latency bound for a live device (``Source.live``)
LIVE_LATENCY_S = 0.25
#: CarrierMonitor estimates each chunk's median carrier amplitude from every 8th sample
MEDIAN_STRIDE = 8
#: CarrierMonitor screens drop-outs on the strided magnitudes only when a drop-out holds at
#: least this many consecutive strided samples (``dropout_s`` at >= 4 x 8 samples: 620 kS/s
#: and up at 50 us); at lower rates runs of two strided samples are PIE pulses and the
#: full-rate scan is the cheaper one
SCREEN_MIN_STRIDED = 4


def add_arguments(group) -> None:
    group.add_argument("--commands", action="store_true",
                       help="also write one record per decoded reader command")
    group.add_argument("--gen2-gain-db", type=float, default=None, metavar="DB",
                       help="receive-chain calibration: dBm at the antenna = dBFS + this (enables rssi_dbm)")
    group.add_argument("--gen2-pfa", type=float, default=1e-3, metavar="P",
                       help="false-alarm bound of the reply presence detector per window (default 1e-3)")
    group.add_argument("--gen2-blf-range", type=float, default=0.22, metavar="FRAC",
                       help="tag BLF search half-width as a fraction of the Query's BLF (default 0.22)")
    group.add_argument("--gen2-link", default=None, metavar="ENC:TREXT:BLF",
                       help="tag link to assume until the first Query is decoded, ENC:TREXT:BLF with ENC one of "
                            "FM0/M2/M4/M8, TREXT 0/1 and BLF in Hz (e.g. M2:1:40000); default: replies are "
                            "decoded only after a Query")
    group.add_argument("--gen2-bits", action="store_true",
                       help="records carry the decoded payload bits as 0/1 text (bits field)")
    group.add_argument("--gen2-no-batch", action="store_true",
                       help="decode every reply window on its own (dsp.gen2.reply.decode_reply) instead of "
                            "the batched fast path that decodes the windows ready at each drain together (same reads; "
                            "for comparison and debugging)")
    group.add_argument("--gen2-latency", type=float, default=None, metavar="S",
                       help="longest delay (stream seconds) from the end of a reply to its record, >= "
                            f"{MIN_LATENCY_S:g}; default {FILE_LATENCY_S:g} s for files (large batches: "
                            f"fastest), {LIVE_LATENCY_S:g} s for live devices. Shorter costs CPU "
                            "(smaller decoding batches)")
    group.add_argument("--gen2-carrier-min", type=float, default=None, metavar="AMP",
                       help="median carrier amplitude per chunk (full scale = 1) below which the capture "
                            "counts as having no carrier (no_carrier warning; default 1e-3). Drop-outs are "
                            "runs below 20 %% of the running carrier level for more than 50 us")


def _runs(low: np.ndarray):
    """(starts, ends) of the runs of True in a boolean array (end exclusive)."""
    d = np.diff(np.concatenate(([0], low.view(np.int8), [0])))
    return np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]


def _runs_that_matter(runs, n: int, min_len: int):
    """The runs (starts, ends) of a chunk of ``n`` samples that can change the drop-out state
    (``CarrierMonitor._track_runs``): one at the chunk's start or end, or longer than
    ``min_len``. A short run inside the chunk only resets a state that the first run already
    reset, and at low rates every PIE pulse is such a run (walking them was the monitor's cost)."""
    starts, ends = runs
    keep = (starts == 0) | (ends == n) | (ends - starts > min_len)
    return starts[keep], ends[keep]


def _median_f32(a: np.ndarray):
    """``np.median(a)`` of a 1-D float32 array of >= 2 values (the same float32), from one
    single-kth partition (numpy's two-kth partition costs 6x as much)."""
    n = len(a)
    k = n // 2
    p = np.partition(a, k)
    hi = p[k:].max()
    if np.isnan(hi):
        return hi                       # np.median of data holding NaN
    if n % 2:
        return p[k]
    return (p[:k].max() + p[k]) / np.float32(2)


def _has_run(low: np.ndarray, k: int) -> bool:
    """True when ``low`` holds >= ``k`` consecutive True values (doubling ANDs of shifts)."""
    if k <= 1:
        return bool(low.any())
    b, w = low, 1                       # b[i]: low[i .. i + w - 1] all True
    while 2 * w <= k:
        if len(b) <= w:
            return False
        b = b[:-w] & b[w:]
        w *= 2
    r = k - w                           # remaining length, < w: combine with a shift of r
    if r:
        if len(b) <= r:
            return False
        b = b[:-r] & b[r:]
    return bool(b.any())


def _parse_link(text: Optional[str]) -> Optional[LinkParams]:
    if not text:
        return None
    parts = text.split(":")
    try:
        enc, trext, blf = parts[0].upper(), bool(int(parts[1])), float(parts[2])
    except (IndexError, ValueError):
        raise InputError(f"--gen2-link {text!r}: expected ENC:TREXT:BLF, e.g. M2:1:40000") from None
    if enc not in ENCODINGS or not (blf > 0 and math.isfinite(blf)):
        raise InputError(f"--gen2-link {text!r}: encoding must be one of {ENCODINGS} and BLF > 0")
    return LinkParams(encoding=enc, trext=trext, blf_hz=blf)


def _check(args) -> None:
    pfa = getattr(args, "gen2_pfa", 1e-3)
    if not (0 < pfa < 1):
        raise InputError(f"--gen2-pfa must be in (0, 1) (got {pfa})")
    br = getattr(args, "gen2_blf_range", 0.22)
    if not (0 < br < 0.5):
        raise InputError(f"--gen2-blf-range must be in (0, 0.5) (got {br})")
    g = getattr(args, "gen2_gain_db", None)
    if g is not None and not math.isfinite(g):
        raise InputError("--gen2-gain-db must be finite")
    lat = getattr(args, "gen2_latency", None)
    if lat is not None and not (math.isfinite(lat) and lat >= MIN_LATENCY_S):
        raise InputError(f"--gen2-latency must be at least {MIN_LATENCY_S:g} s (got {lat})")


class CarrierMonitor(Block):
    """Stream health for a monostatic Gen2 capture, vectorized per chunk.

    * ``StreamHealth(event="clipping")`` for every chunk with samples whose I or Q reaches
      ``clip_level`` (full scale 1), with the count in ``detail``;
    * ``WarningRecord(code="no_carrier")`` once when the first ``settle_s`` of stream has no
      carrier (median |x| below ``carrier_min``, default 1e-3 full scale; the median of every
      ``MEDIAN_STRIDE``-th sample for chunks of >= 32768 samples), and
      ``code="carrier_back"`` when it appears;
    * ``WarningRecord(code="carrier_dropout")`` for each run of the envelope below
      ``dropout_frac`` x the running carrier level that lasts longer than ``dropout_s``
      (longer than any PIE low pulse, 12.5 us delimiter x 4).

    Cost per 65536-sample chunk: two reductions for clipping, |x| of the strided samples and
    one partition for the median; the drop-out runs are screened on those strided magnitudes
    (a run longer than ``dropout_s`` holds that many consecutive low strided samples) and
    measured at full rate only around candidates and the chunk's ends, with the same runs and
    records as a full-rate scan.
    """

    inputs = {"in": Stream(np.complex64)}
    outputs = {"out": Messages(object)}

    def __init__(self, clip_level: float = 0.999, carrier_min: Optional[float] = None,
                 dropout_frac: float = 0.2, dropout_s: float = 50e-6):
        super().__init__()
        self.clip_level = clip_level
        self.carrier_min = carrier_min if carrier_min is not None else 1e-3
        self.dropout_frac = dropout_frac
        self.dropout_s = dropout_s
        self.reset()

    def reset(self) -> None:
        self._level: Optional[float] = None
        self._carrier = None           # None unknown, True on, False off
        self._low_since: Optional[int] = None
        self._reported_drop = False

    def process(self, port: str, chunk: Chunk) -> None:
        x = chunk.data
        n = len(x)
        if n == 0:
            return
        if chunk.lost_before:
            self.reset()
        rate = float(chunk.rate)
        xf = x.view(np.float32)
        # clipping: two SIMD reductions; the count only when some |I|/|Q| reaches the level
        # (or a NaN makes the comparison fail)
        if not (xf.max() < self.clip_level and -xf.min() < self.clip_level):
            n_clip = int(np.count_nonzero(np.abs(xf) >= self.clip_level))
            if n_clip:
                self.emit("out", StreamHealth(sample=chunk.start, time_s=chunk.time_s(),
                                              utc=chunk.anchor.utc_at(chunk.start),
                                              event="clipping", detail=f"{n_clip} I/Q values at full scale"))
        # carrier level: median of every MEDIAN_STRIDE-th |x| (>= 4096 of a 65536-sample chunk;
        # only those magnitudes are computed), of every |x| for shorter chunks
        strided = n >= 4096 * MEDIAN_STRIDE
        a = np.abs(x[::MEDIAN_STRIDE]) if strided else np.abs(x)
        med = float(_median_f32(a) if strided else np.median(a))
        on = med >= self.carrier_min
        if on != self._carrier:
            if not on:
                self.emit("out", WarningRecord(sample=chunk.start, time_s=chunk.time_s(),
                                               utc=chunk.anchor.utc_at(chunk.start), code="no_carrier",
                                               message=f"no carrier: median |x| = {med:.2e} full scale"))
            elif self._carrier is False:
                self.emit("out", WarningRecord(sample=chunk.start, time_s=chunk.time_s(),
                                               utc=chunk.anchor.utc_at(chunk.start), code="carrier_back",
                                               message=f"carrier present: median |x| = {med:.3g}"))
            self._carrier = on
        if not on:
            return
        self._level = med if self._level is None else 0.9 * self._level + 0.1 * med
        thr = self.dropout_frac * self._level
        min_len = int(self.dropout_s * rate)
        if strided and (min_len + 1) // MEDIAN_STRIDE >= SCREEN_MIN_STRIDED:
            runs = self._low_runs_screened(x, a, thr, min_len)
        else:
            runs = _runs_that_matter(_runs(np.abs(x) < thr if strided else a < thr), n, min_len)
        self._track_runs(chunk, runs, n, min_len, rate)

    def _low_runs_screened(self, x: np.ndarray, a_s: np.ndarray, thr: float, min_len: int):
        """(starts, ends) of the runs of ``|x| < thr`` that can matter, from the strided
        magnitudes ``a_s`` = ``|x[::MEDIAN_STRIDE]|``: every run longer than ``min_len``
        (it holds >= (min_len + 1) // stride consecutive low strided samples), the run that
        reaches the chunk's end and, when a run is carried in, the one at its start. Each is
        measured at full rate between non-low strided samples (so exactly); the runs left
        out are short and inside the chunk, which change nothing."""
        n = len(x)
        S = MEDIAN_STRIDE
        k_min = (min_len + 1) // S
        low_s = a_s < thr
        regions = []
        if _has_run(low_s, k_min):
            s8, e8 = _runs(low_s)
            regions = [(max(0, S * s - (S - 1)), min(n, S * e)) for s, e in zip(s8.tolist(), e8.tolist())
                       if e - s >= k_min]
        if self._low_since is not None and low_s[0]:
            high = np.flatnonzero(~low_s[:k_min + 1])     # the first run ends before k_min + 1 ...
            e0 = int(high[0]) if len(high) else len(low_s)  # ... or it is long (a region already)
            regions.append((0, min(n, S * e0)))
        if abs(x[n - 1:n])[0] < thr:
            # after the last strided sample that is not low (none: from the start)
            high = np.flatnonzero(~low_s)
            regions.append((S * int(high[-1]) + 1 if len(high) else 0, n))
        if not regions:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        regions.sort()
        merged = [list(regions[0])]
        for r0, r1 in regions[1:]:
            if r0 <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], r1)
            else:
                merged.append([r0, r1])
        starts, ends = [], []
        for r0, r1 in merged:
            s, e = _runs(np.abs(x[r0:r1]) < thr)
            starts.append(s + r0)
            ends.append(e + r0)
        return np.concatenate(starts), np.concatenate(ends)

    def _track_runs(self, chunk: Chunk, runs, n: int, min_len: int, rate: float) -> None:
        """Drop-out state machine over the low runs of a chunk (in order; chunk offsets),
        carrying a run that reaches the chunk's end into the next chunk."""
        starts, ends = runs
        for s, e in zip(starts.tolist(), ends.tolist()):          # loop over runs, not samples
            s_abs = chunk.start + s
            if s == 0 and self._low_since is not None:
                s_abs = self._low_since
            if e == n:
                self._low_since = s_abs
                if chunk.start + e - s_abs > min_len and not self._reported_drop:
                    self._dropout(chunk, s_abs, chunk.start + e - s_abs, rate)
                    self._reported_drop = True
                break
            if chunk.start + e - s_abs > min_len and not (self._reported_drop and s == 0):
                self._dropout(chunk, s_abs, chunk.start + e - s_abs, rate)
            self._low_since = None
            self._reported_drop = False
        else:
            self._low_since = None
            self._reported_drop = False

    def _dropout(self, chunk: Chunk, sample: int, n: int, rate: float) -> None:
        self.emit("out", WarningRecord(sample=int(sample), time_s=chunk.anchor.seconds(sample),
                                       utc=chunk.anchor.utc_at(sample), code="carrier_dropout",
                                       message=f"carrier below {self.dropout_frac:.0%} of its level for "
                                               f">= {n / rate * 1e6:.0f} us"))


def build(source, args, on_record: Callable[[Any], None]) -> Flowgraph:
    """Source -> command decoder -> reply decoder -> ``on_record`` (plus carrier health)."""
    _check(args)
    freq = getattr(source, "center_freq", None)
    latency = getattr(args, "gen2_latency", None)
    if latency is None and getattr(source, "live", False):
        latency = LIVE_LATENCY_S
    history = drain = batch = None          # None: the blocks' defaults (FILE_LATENCY_S)
    if latency is not None:
        history, drain, batch = latency_settings(latency)
    cmd = Gen2CommandBlock(freq_hz=freq, batch_s=batch, warn_no_commands=True)
    # the command block's records trail their samples by up to its batch_s: Flowgraph.start
    # checks that against the reply block's history (Block.latency_s / history_s)
    rep = Gen2ReplyBlock(history_s=history, drain_s=drain,
                         default_link=_parse_link(getattr(args, "gen2_link", None)),
                         gain_db=getattr(args, "gen2_gain_db", None), freq_hz=freq,
                         pfa=getattr(args, "gen2_pfa", 1e-3), blf_range=getattr(args, "gen2_blf_range", 0.22),
                         keep_bits=bool(getattr(args, "gen2_bits", False)),
                         batch=not getattr(args, "gen2_no_batch", False))
    mon = CarrierMonitor(carrier_min=getattr(args, "gen2_carrier_min", None))
    fg = Flowgraph(source)
    fg.connect(Flowgraph.SOURCE, cmd)
    fg.connect(Flowgraph.SOURCE, rep)
    fg.connect(Flowgraph.SOURCE, mon)
    fg.connect(cmd, rep, "out", "commands")
    sink = FunctionSink(on_record, Messages(object))
    fg.connect(rep, sink)
    fg.connect(mon, sink)
    fg.connect(cmd, sink, "health")
    if getattr(args, "commands", False):
        fg.connect(cmd, FunctionSink(on_record, Messages(object)))
    return fg


class Summary:
    """Per-EPC summary: reads, circular-mean phase, mean RSSI (dB average), mean SNR; counts of
    RN16s, CRC failures, collisions, commands and warnings."""

    def __init__(self):
        self._epc: Dict[str, Dict[str, List[float]]] = {}
        self.n_rn16 = 0
        self.n_crc_fail = 0
        self.n_partial = 0
        self.n_collided = 0
        self.n_commands = 0
        self.n_read = 0                      # valid replies to Read (CRC ok)
        self.n_read_error = 0                # of which error replies (header bit 1)
        self._warnings: Dict[str, int] = {}

    def add(self, record) -> None:
        t = getattr(record, "TYPE", "")
        if t == "gen2_command":
            self.n_commands += 1
        elif t in ("warning", "health"):
            key = getattr(record, "code", None) or getattr(record, "event", "")
            if key and key != "summary":
                self._warnings[key] = self._warnings.get(key, 0) + 1
        elif t == "gen2":
            if record.collided:
                self.n_collided += 1
            if record.kind == "rn16":
                if record.rn16 is not None:
                    self.n_rn16 += 1
                return
            if record.kind == "read":
                if record.crc_ok and not record.collided:
                    self.n_read += 1
                    self.n_read_error += record.error_code is not None
                elif record.crc_ok is False:
                    self.n_crc_fail += 1
                return
            if record.crc_ok is None:
                self.n_partial += 1          # a reply cut by the next command or the file end
                return
            if not record.crc_ok or record.epc is None:
                self.n_crc_fail += 1
                return
            d = self._epc.setdefault(record.epc, {"phase": [], "rssi": [], "dbm": [], "snr": []})
            d["phase"].append(record.phase_rad)
            d["rssi"].append(record.rssi_dbfs)
            if record.rssi_dbm is not None:
                d["dbm"].append(record.rssi_dbm)
            if record.snr_db is not None:
                d["snr"].append(record.snr_db)

    def text(self) -> str:
        lines = [f"gen2: {sum(len(d['phase']) for d in self._epc.values())} EPC reads of {len(self._epc)} tags, "
                 f"{self.n_rn16} RN16, {self.n_crc_fail} failed CRC, {self.n_partial} partial EPC, {self.n_collided} collided"
                 + (f", {self.n_commands} commands" if self.n_commands else "")
                 + (f", {self.n_read} Read replies ({self.n_read_error} error codes)" if self.n_read else "")]
        lines.append(f"{'EPC':<34}{'reads':>6}{'phase rad':>11}{'RSSI dBFS':>11}{'RSSI dBm':>10}{'SNR dB':>8}")
        for epc in sorted(self._epc):
            d = self._epc[epc]
            ph = circular_mean(d["phase"])
            rssi = float(np.mean(d["rssi"]))
            dbm = f"{np.mean(d['dbm']):>10.1f}" if d["dbm"] else f"{'-':>10}"
            snr = f"{np.mean(d['snr']):>8.1f}" if d["snr"] else f"{'-':>8}"
            lines.append(f"{epc:<34}{len(d['phase']):>6}{ph:>11.3f}{rssi:>11.1f}{dbm}{snr}")
        if not self._epc:
            lines.append("(no EPC decoded)")
        for code, n in sorted(self._warnings.items()):
            lines.append(f"{code}: {n}")
        return "\n".join(lines)
