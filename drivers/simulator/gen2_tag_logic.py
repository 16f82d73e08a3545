"""EPC Gen2 tag protocol emulator and a simulated air interface with timing checks.

``TagLogic`` is one tag's MAC state machine (states ready / arbitrate / reply /
acknowledged / open): slot counter, RN16 draws, inventoried flags S0-S3 (A/B) with S1
persistence, the SL flag, Select actions 0-7 on the EPC/TID/User banks, Query Sel/Session/
Target matching, QueryRep / QueryAdjust slot handling, ACK (matching RN16 -> PC + EPC +
CRC-16; a wrong RN16 sends the tag back to arbitrate silently), NAK, Req_RN (handle) and
Read. Simplifications: no access/kill passwords (Req_RN moves straight to open); Select's
Truncate bit is ignored; S0 and SL persist while powered; S2/S3 never decay (powered).

``SimulatedAir`` implements the reader-device interface of
:mod:`sdr_reader.gen2.inventory` (``now_s``, ``transmit``, ``receive``) over a population of
tags. Each tag has its own BLF error (the tag's BLF = nominal x (1 + blf_error)) and T1
jitter; a reply starts T1 = max(RTcal, 10 Tpri) x (1 + jitter) after the command end
(Tpri nominal, from the Query's TRcal; jitter = the tag's constant ``t1_jitter`` plus, per
reply, a normal draw of std ``t1_jitter_std``; |jitter| <= FT keeps it in spec) and lasts
(pilot + preamble + bits + dummy) symbols at the tag's BLF and encoding. The air logs every
transmission (``air.log``: the command builders and each reply's tag, BLF and T1, enough to
render the exchange as IQ with :func:`drivers.simulator.gen2_capture.simulate_closed_loop`)
and checks:

* T1: every reply starts within [T1min, T1max] of the standard (nominal BLF, FT table);
* T2: the next command starts 3..20 Tpri (of the replying tag) after a reply ends (earlier:
  the reader talks over the tag; later: the tag times out and returns to arbitrate);
* T4: two reader commands are at least 2 RTcal apart (end to start) when no reply came;
* no command overlaps a tag reply on the air.

Violations land in ``air.violations``. Commands reach the tags either as bits (``phy=
"bits"``) or through the PIE path (``phy="pie"``: the command is synthesised with
:func:`dsp.gen2.pie.pie_waveform` at ``rate``, noise added, decoded with
:class:`dsp.gen2.pie.PieDecoder` and parsed; a command that fails to decode reaches no tag).
Replies are decoded by ``reply_decoder(transmissions, expect) -> Reception``; the default
is the ideal bit-level decoder (one reply -> its bits, flipped with probability ``ber``; two
or more overlapping replies -> "collision"), replaceable by a waveform-level decoder.
"""

from dataclasses import dataclass, field
from typing import Any, Callable, List, Optional, Sequence, Tuple

import numpy as np

from dsp.crc import crc16_gen2, int_to_bits
from dsp.gen2 import commands as C
from dsp.gen2 import timing as T
from dsp.gen2.pie import PieDecoder, PieTiming, pie_command_waveform, pie_edges
from sdr_reader.gen2.inventory import Reception, ReplyExpectation

S1_PERSISTENCE_S = 2.0


def _hex_bits(hex_str: str) -> np.ndarray:
    v = int(hex_str, 16)
    return int_to_bits(v, 4 * len(hex_str))


def pc_for_epc(n_epc_bits: int) -> int:
    """PC word for an EPC of ``n_epc_bits`` (a multiple of 16, <= 496): length in bits 15..11."""
    if n_epc_bits % 16 or not 0 <= n_epc_bits <= 496:
        raise ValueError(f"EPC length {n_epc_bits} bits is not a multiple of 16 up to 496")
    return (n_epc_bits // 16) << 11


@dataclass
class TagReply:
    """A tag's backscatter: ``kind`` ("rn16", "epc", "handle", "read"), payload ``bits``
    ('0'/'1' text, no preamble/dummy), ``tag`` (index in the air's population)."""

    kind: str
    bits: str
    tag: int = -1
    start_s: float = 0.0
    end_s: float = 0.0
    t1_s: float = 0.0
    tpri_s: float = 0.0


class TagLogic:
    """One Gen2 tag's protocol state (see module docstring).

    ``epc``: hex text (length a multiple of 4 hex digits); ``tid``/``user``: hex text of the
    TID and User banks; ``rng``: numpy Generator for slot and RN16 draws.
    """

    def __init__(self, epc: str, rng: np.random.Generator, tid: str = "E2801105", user: str = "",
                 xpc: Optional[int] = None):
        self.epc = epc.upper()
        self.rng = rng
        n = 4 * len(self.epc)
        self.pc = pc_for_epc(n) | (0x0200 if xpc is not None else 0)    # XI bit when an XPC_W1 is sent
        self.xpc = None if xpc is None else int(xpc) & 0x7FFF              # XEB = 0: no XPC_W2
        self.epc_bits = _hex_bits(self.epc) if self.epc else np.zeros(0, np.uint8)
        pc_bits = int_to_bits(self.pc, 16)
        body = np.concatenate([pc_bits, self.epc_bits])
        self.stored_crc = crc16_gen2(body)
        # EPC memory bank: StoredCRC | PC | EPC (bit addresses 00h, 10h, 20h)
        self.banks = {1: np.concatenate([int_to_bits(self.stored_crc, 16), body]),
                      2: _hex_bits(tid) if tid else np.zeros(0, np.uint8),
                      3: _hex_bits(user) if user else np.zeros(0, np.uint8)}
        self.inventoried = ["A", "A", "A", "A"]
        self._s1_set_at: Optional[float] = None
        self.sl = False
        self.state = "ready"
        self.session = 0
        self.q = 0
        self.slot = 0
        self.rn16 = 0
        self.handle = 0

    # ------------------------------------------------------------------ helpers
    def _flag(self, s: int, now: float) -> str:
        if s == 1 and self.inventoried[1] == "B" and self._s1_set_at is not None \
                and now - self._s1_set_at > S1_PERSISTENCE_S:
            self.inventoried[1] = "A"   # S1 persistence expired
        return self.inventoried[s]

    def _set_flag(self, s: int, v: str, now: float) -> None:
        self.inventoried[s] = v
        if s == 1:
            self._s1_set_at = now if v == "B" else None

    def _flip_after_ack(self, now: float) -> None:
        s = self.session
        self._set_flag(s, "B" if self._flag(s, now) == "A" else "A", now)

    def _draw_slot(self) -> Optional[TagReply]:
        self.slot = int(self.rng.integers(0, 1 << self.q))
        return self._maybe_reply()

    def _maybe_reply(self) -> Optional[TagReply]:
        if self.slot == 0:
            self.rn16 = int(self.rng.integers(0, 1 << 16))
            self.state = "reply"
            return TagReply("rn16", C.bits_str(int_to_bits(self.rn16, 16)))
        self.state = "arbitrate"
        return None

    def epc_reply_bits(self) -> str:
        """PC [+ XPC_W1] + EPC + CRC-16 as '0'/'1' text."""
        xpc = [] if self.xpc is None else [int_to_bits(self.xpc, 16)]
        body = np.concatenate([int_to_bits(self.pc, 16)] + xpc + [self.epc_bits])
        return C.bits_str(np.concatenate([body, int_to_bits(crc16_gen2(body), 16)]))

    def _matches(self, sel: C.Select) -> bool:
        mem = self.banks.get(sel.membank)
        mask = C.as_bits(sel.mask)
        if mem is None:
            return False
        if mask.size == 0:
            return True
        if sel.pointer + mask.size > mem.size:
            return False
        return bool(np.array_equal(mem[sel.pointer:sel.pointer + mask.size], mask))

    # ------------------------------------------------------------------ commands
    def timeout(self) -> None:
        """No valid command within T2max after a reply: back to arbitrate (Gen2)."""
        if self.state in ("reply", "acknowledged"):
            self.state = "arbitrate"

    def on_command(self, cmd: Any, now: float) -> Optional[TagReply]:
        """Process a decoded command (a builder dataclass); return the reply, if any."""
        name = cmd.NAME
        if name == "Select":
            self._on_select(cmd, now)
            self.state = "ready"
            return None
        if name == "Query":
            if self.state in ("acknowledged", "open") and cmd.session == self.session:
                self._flip_after_ack(now)
            sel_ok = cmd.sel in (0, 1) or (cmd.sel == 2 and not self.sl) or (cmd.sel == 3 and self.sl)
            if not sel_ok or self._flag(cmd.session, now) != cmd.target:
                self.state = "ready"
                return None
            self.session, self.q = cmd.session, cmd.q
            return self._draw_slot()
        if name in ("QueryRep", "QueryAdjust"):
            if cmd.session != self.session or self.state == "ready":
                return None
            if self.state in ("acknowledged", "open"):
                self._flip_after_ack(now)
                self.state = "ready"
                return None
            if name == "QueryAdjust":
                if cmd.updn is None:
                    return None
                self.q = int(np.clip(self.q + cmd.updn, 0, 15))
                return self._draw_slot()
            if self.state == "reply":       # replied but not ACKed in its slot
                self.state = "arbitrate"
            self.slot = (self.slot - 1) & 0xFFFF
            if self.state == "arbitrate":
                return self._maybe_reply()
            return None
        if name == "ACK":
            if self.state in ("reply", "acknowledged"):
                if cmd.rn16 == self.rn16:
                    self.state = "acknowledged"
                    return TagReply("epc", self.epc_reply_bits())
                self.state = "arbitrate"
            elif self.state == "open" and cmd.rn16 == self.handle:
                return TagReply("epc", self.epc_reply_bits())
            return None
        if name == "NAK":
            if self.state != "ready":
                self.state = "arbitrate"
            return None
        if name == "Req_RN":
            if self.state == "acknowledged" and cmd.rn16 == self.rn16:
                self.handle = int(self.rng.integers(0, 1 << 16))
                self.state = "open"
                return TagReply("handle", self._with_crc(int_to_bits(self.handle, 16)))
            if self.state == "open" and cmd.rn16 == self.handle:
                return TagReply("handle", self._with_crc(int_to_bits(int(self.rng.integers(0, 1 << 16)), 16)))
            return None
        if name == "Read":
            if self.state != "open" or cmd.rn16 != self.handle:
                return None
            mem = self.banks.get(cmd.membank, np.zeros(0, np.uint8))
            a = 16 * cmd.wordptr
            n = 16 * cmd.wordcount if cmd.wordcount else max(0, mem.size - a)
            if a + n > mem.size:
                return None             # a real tag backscatters an error code; modelled as silence
            body = np.concatenate([[0], mem[a:a + n], int_to_bits(self.handle, 16)]).astype(np.uint8)
            return TagReply("read", self._with_crc(body))
        return None

    @staticmethod
    def _with_crc(bits: np.ndarray) -> str:
        return C.bits_str(np.concatenate([bits, int_to_bits(crc16_gen2(bits), 16)]))

    def _on_select(self, sel: C.Select, now: float) -> None:
        match = self._matches(sel)
        # (matching, non-matching) effect per action: 'a' assert/A, 'd' deassert/B, 'n' negate, '' none
        table = {0: ("a", "d"), 1: ("a", ""), 2: ("", "d"), 3: ("n", ""),
                 4: ("d", "a"), 5: ("d", ""), 6: ("", "a"), 7: ("", "n")}
        eff = table[sel.action][0 if match else 1]
        if not eff:
            return
        if sel.target == 4:
            self.sl = {"a": True, "d": False, "n": not self.sl}[eff]
        elif sel.target < 4:
            s = sel.target
            cur = self._flag(s, now)
            self._set_flag(s, {"a": "A", "d": "B", "n": "B" if cur == "A" else "A"}[eff], now)


# =========================================================================== air
@dataclass
class SimTag:
    """A tag on the air: its logic plus ``blf_error`` (fraction), ``t1_jitter`` (constant
    fraction of the nominal T1) and ``t1_jitter_std`` (std of a per-reply normal fraction,
    drawn from the air's rng)."""

    logic: TagLogic
    blf_error: float = 0.0
    t1_jitter: float = 0.0
    t1_jitter_std: float = 0.0


@dataclass
class AirEvent:
    """A logged transmission: ``who`` ("reader" or "tag<i>"), ``what`` (command name or reply
    kind), ``start_s``/``end_s`` (air seconds; a reply's start is its first symbol, pilot
    included), ``bits``. Reader events carry the ``command`` builder; replies their ``tag``
    index, the tag's actual ``blf_hz``, ``t1_s`` and ``answers`` (index in the log of the
    command they answer)."""

    who: str
    what: str
    start_s: float
    end_s: float
    bits: str = ""
    command: Any = field(default=None, repr=False)
    tag: int = -1
    blf_hz: Optional[float] = None
    t1_s: Optional[float] = None
    answers: int = -1


def reply_duration_s(n_bits: int, blf: float, m: int, trext: bool) -> float:
    """Tag reply length (s): pilot + preamble (6 symbols) + ``n_bits`` + dummy 1, at ``blf``."""
    if m == 1:
        symbols = (12 if trext else 0) + 6 + n_bits + 1
        return symbols / blf
    symbols = (16 if trext else 4) + 6 + n_bits + 1
    return symbols * m / blf


def ideal_reply_decoder(ber: float = 0.0, rng: Optional[np.random.Generator] = None):
    """Bit-level decoder: one reply -> its bits (each flipped with probability ``ber``);
    overlapping replies -> "collision"."""
    rng = rng or np.random.default_rng(0)

    def decode(replies: Sequence[TagReply], expect: ReplyExpectation) -> Reception:
        if not replies:
            return Reception("empty")
        start = min(r.start_s for r in replies)
        end = max(r.end_s for r in replies)
        if len(replies) > 1:
            return Reception("collision", None, start, end, {"tags": [r.tag for r in replies]})
        r = replies[0]
        b = C.as_bits(r.bits)
        if ber > 0:
            b = b ^ (rng.random(b.size) < ber).astype(np.uint8)
        return Reception("ok", C.bits_str(b), r.start_s, r.end_s, {"tag": r.tag, "t1_s": r.t1_s})

    return decode


class SimulatedAir:
    """Reader-device simulator over ``tags`` (list of SimTag) with PIE ``timing`` (see module
    docstring). ``phy``: "bits" or "pie"; ``rate``/``depth_noise`` for the PIE path
    (envelope noise std relative to the carrier); ``reply_decoder``: see
    :func:`ideal_reply_decoder`; ``dr``: the divide ratio the reader's Queries use (for the
    T1 check before any Query was seen)."""

    def __init__(self, tags: Sequence[SimTag], timing: PieTiming, phy: str = "bits", rate: float = 2e6,
                 depth_noise: float = 0.02, reply_decoder: Optional[Callable] = None,
                 rng: Optional[np.random.Generator] = None, start_s: float = 0.0):
        if phy not in ("bits", "pie"):
            raise ValueError("phy must be 'bits' or 'pie'")
        self.tags = list(tags)
        self.timing = timing
        self.phy = phy
        self.rate = float(rate)
        self.depth_noise = float(depth_noise)
        self.rng = rng or np.random.default_rng(0)
        self.reply_decoder = reply_decoder or ideal_reply_decoder(rng=self.rng)
        self.now_s = float(start_s)
        self.log: List[AirEvent] = []
        self.violations: List[str] = []
        self.t1_measured: List[float] = []
        self.t2_measured: List[Tuple[float, float]] = []   # (T2 s, Tpri of the replying tag)
        self.pie_failures = 0
        self._pending: List[TagReply] = []
        self._last_cmd_end: Optional[float] = None
        self._last_replies: List[TagReply] = []
        self._link: Optional[T.LinkTiming] = None
        self._m, self._trext = 1, False

    # ------------------------------------------------------------------ transmit
    def _duration(self, cmd) -> Tuple[float, float]:
        falls, rises = pie_edges(cmd.bits(), self.timing, preamble=(cmd.NAME == "Query"))
        return 0.0, float(rises[-1])

    def _through_pie(self, cmd):
        """Synthesise, add noise, decode and parse; returns the builder the tags see or None."""
        w = pie_command_waveform(cmd, self.rate, self.timing, lead_s=60e-6, tail_s=120e-6)
        env = np.abs(w.samples + self.depth_noise * (self.rng.normal(size=w.samples.size)
                                                     + 1j * self.rng.normal(size=w.samples.size)))
        dec = PieDecoder(self.rate)
        got = dec.push(env) + dec.flush()
        if len(got) != 1:
            return None
        p = C.parse_command(got[0].bits)
        return p.command

    def transmit(self, cmd, at_s: Optional[float] = None) -> Tuple[float, float]:
        start = self.now_s if at_s is None else max(float(at_s), self.now_s)
        _, dur = self._duration(cmd)
        end = start + dur
        # timing checks against the previous exchange
        replies = self._last_replies + self._pending   # replies to the previous command
        if any(r.start_s < end and r.end_s > start for r in replies):
            self.violations.append(f"{cmd.NAME} at {start:.6f}s overlaps a tag reply on the air")
        if replies:
            r_end = max(r.end_s for r in replies)
            tpri = max(r.tpri_s for r in replies)
            t2 = start - r_end
            self.t2_measured.append((t2, tpri))
            if t2 < 3 * tpri * (1 - 1e-9):
                self.violations.append(f"T2 {t2 * 1e6:.1f} us < 3 Tpri before {cmd.NAME}")
            for r in replies:                     # tag waited longer than T2max: back to arbitrate
                if start - r.end_s > 20 * r.tpri_s:
                    self.tags[r.tag].logic.timeout()
        elif self._last_cmd_end is not None:
            gap = start - self._last_cmd_end
            if gap < T.t4_s(self.timing.rtcal) * (1 - 1e-9):
                self.violations.append(f"T4: {cmd.NAME} {gap * 1e6:.1f} us after the previous command")
        cmd_index = len(self.log)
        self.log.append(AirEvent("reader", cmd.NAME, start, end, C.bits_str(cmd.bits()), command=cmd))
        self._last_cmd_end = end
        self._last_replies = []
        seen = cmd if self.phy == "bits" else self._through_pie(cmd)
        if seen is None:
            self.pie_failures += 1
            self._pending = []
            self.now_s = end
            return start, end
        if seen.NAME == "Query":
            self._link = T.link_timing(seen.dr, self.timing.rtcal, self.timing.trcal_s)
            self._m, self._trext = seen.m, bool(seen.trext)
        self._pending = []
        for i, tag in enumerate(self.tags):
            rep = tag.logic.on_command(seen, end)
            if rep is None or self._link is None:
                continue
            blf = self._link.blf_hz * (1.0 + tag.blf_error)
            tpri = 1.0 / blf
            # T1 is referenced to the reader's nominal Tpri (the standard's max(RTcal, 10 Tpri))
            jitter = tag.t1_jitter + (float(self.rng.normal(0.0, tag.t1_jitter_std)) if tag.t1_jitter_std > 0 else 0.0)
            t1 = max(self.timing.rtcal, 10 * self._link.tpri_s) * (1.0 + jitter)
            rep.tag, rep.tpri_s, rep.t1_s = i, tpri, t1
            rep.start_s = end + t1
            rep.end_s = rep.start_s + reply_duration_s(len(rep.bits), blf, self._m, self._trext)
            self._pending.append(rep)
            self.t1_measured.append(t1)
            if not self._link.t1_min_s * (1 - 1e-9) <= t1 <= self._link.t1_max_s * (1 + 1e-9):
                self.violations.append(f"T1 {t1 * 1e6:.1f} us of tag{i} outside "
                                       f"[{self._link.t1_min_s * 1e6:.1f}, {self._link.t1_max_s * 1e6:.1f}] us")
            self.log.append(AirEvent(f"tag{i}", rep.kind, rep.start_s, rep.end_s, rep.bits, tag=i,
                                     blf_hz=blf, t1_s=t1, answers=cmd_index))
        self.now_s = end
        return start, end

    # ------------------------------------------------------------------ receive
    def receive(self, window_start_s: float, window_end_s: float, expect: ReplyExpectation) -> Reception:
        inside = [r for r in self._pending if window_start_s <= r.start_s <= window_end_s]
        rx = self.reply_decoder(inside, expect)
        self._last_replies = list(self._pending)  # replies outside the window still occupy the air
        self._pending = []
        ends = [window_end_s] + [r.end_s for r in self._last_replies]
        self.now_s = max(self.now_s, max(ends))
        return rx
