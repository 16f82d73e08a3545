"""EPC Gen2 inventory engine: Q algorithm, QueryRep/QueryAdjust, ACK/NAK, sessions, targets, Select.

The engine drives a **reader device** through two calls (all times are seconds on the
device's clock, floats):

``device.now_s -> float``
    Current device time (the earliest time a new transmission can start).

``device.transmit(command, at_s=None) -> (start_s, end_s)``
    Send one command (a builder from :mod:`dsp.gen2.commands`; Query gets the preamble,
    every other command the frame-sync) with the device's PIE timing, its delimiter
    starting at ``at_s`` (None: as soon as possible; a time in the past means "now").
    Returns when the delimiter started and when the last symbol ended (T1 is measured
    from ``end_s``).

``device.receive(window_start_s, window_end_s, expect) -> Reception``
    Listen for a tag reply whose first symbol starts in [window_start_s, window_end_s]
    and decode it as ``expect`` (:class:`ReplyExpectation`). Blocks until the reply has
    ended, or until ``window_end_s`` when nothing started; ``now_s`` moves past it.

A device wraps a real SDR (PIE waveform out, reply decoder in), or the simulator's
:class:`drivers.simulator.gen2_tag_logic.SimulatedAir`. The reply decoding is the
device's business, so a real decoder plugs in behind ``receive`` unchanged.

Timing the engine keeps (``dsp.gen2.timing``): the reply window of every command is
T1min - margin .. T1max + margin over the tag BLF tolerance; after a reply the next
command starts ``t2_tpri`` Tpri (default 6, inside 3..20 Tpri for any in-tolerance BLF)
after the reply's end; after an empty slot it starts when the window closes, and never
less than T4 = 2 RTcal after the previous command's end.

Q algorithm (Gen2 annex D): Qfp starts at ``q_start``; an empty slot lowers it by ``c``,
a collision (or a reply the device could not decode) raises it by ``c``, a single reply
leaves it; Q = round(Qfp) clipped to 0..15. When Q changes the engine sends QueryAdjust
(+1/-1) and the tags redraw their slots; otherwise QueryRep. A round is 2^Q slots after
the Query (or after the latest QueryAdjust); the inventory stops after
``empty_rounds_to_stop`` consecutive rounds with no reply at all (or ``max_rounds``).
An RN16 is ACKed; if the PC+EPC+CRC-16 reply is missing, collided or fails its CRC (or
its length disagrees with the PC's EPC length) the engine sends NAK.
"""

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from dsp.crc import bits_to_int, crc16_gen2_ok
from dsp.gen2 import commands as C
from dsp.gen2 import timing as T
from dsp.gen2.pie import PieTiming


# --------------------------------------------------------------------------- device interface types
@dataclass(frozen=True)
class ReplyExpectation:
    """What ``receive`` should look for. ``kind``: "rn16" (16 bits), "epc" (PC + EPC +
    CRC-16, length from the PC), "handle" (RN16 + CRC-16) or "read" (``n_bits`` given);
    ``link``: the Query's link parameters (BLF, encoding, TRext, T1 window)."""

    kind: str
    link: C.LinkParameters
    n_bits: Optional[int] = None


@dataclass(frozen=True)
class Reception:
    """Result of ``receive``. ``status``: "empty" (no reply started in the window), "ok"
    (one reply decoded: ``bits`` hold its payload as '0'/'1' text, preamble and dummy bit
    removed), "collision" (two or more tags, or a collision flagged by the decoder) or
    "error" (a reply was present but could not be decoded). ``start_s``/``end_s``: reply
    first-symbol start and end (None when empty)."""

    status: str
    bits: Optional[str] = None
    start_s: Optional[float] = None
    end_s: Optional[float] = None
    detail: Dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- config / results
@dataclass(frozen=True)
class InventoryConfig:
    """Reader settings. ``timing``: the device's PIE timing (its RTcal/TRcal give BLF = DR /
    TRcal and the T1/T4 the engine keeps); ``dr``: 8 or 64/3; ``m``: 1/2/4/8; ``sel``:
    Query Sel (0/1 all, 2 ~SL, 3 SL); ``session``: 0-3; ``target``: "A"/"B";
    ``selects``: Select commands sent once before the first Query; ``c``: Q-algorithm
    step (0.1-0.5); ``reply_margin_s``: added to both ends of every reply window."""

    timing: PieTiming
    dr: float = 8.0
    m: int = 1
    trext: bool = False
    sel: int = 0
    session: int = 0
    target: str = "A"
    q_start: float = 4.0
    c: float = 0.3
    empty_rounds_to_stop: int = 2
    max_rounds: int = 200
    selects: Tuple[C.Select, ...] = ()
    t2_tpri: float = 6.0
    reply_margin_s: float = 20e-6


@dataclass
class TagSeen:
    """One inventoried EPC: ``epc``/``pc`` uppercase hex, ``reads`` count, first/last times (s)."""

    epc: str
    pc: str
    reads: int = 0
    first_s: float = 0.0
    last_s: float = 0.0


@dataclass
class InventoryResult:
    """``tags``: EPC hex -> TagSeen; ``slots``/``empty``/``collisions``/``singles``: slot
    outcome counts; ``rounds``; ``commands``: counts per command name; ``q_trace``: Q of
    every slot; ``nak``: NAKs sent; ``duration_s``: first command start to the end."""

    tags: Dict[str, TagSeen] = field(default_factory=dict)
    slots: int = 0
    empty: int = 0
    collisions: int = 0
    singles: int = 0
    rounds: int = 0
    nak: int = 0
    commands: Dict[str, int] = field(default_factory=dict)
    q_trace: List[int] = field(default_factory=list)
    duration_s: float = 0.0


def parse_epc_reply(bits: str) -> Optional[Tuple[str, str]]:
    """(PC hex, EPC hex) of a PC + EPC + CRC-16 reply when its CRC passes and its length
    matches the EPC length in PC bits 15..11 (words), else None. An XPC (PC bit XI set,
    bit 9) is not part of the EPC: its words sit between PC and EPC and are skipped."""
    b = C.as_bits(bits)
    if b.size < 32 or not crc16_gen2_ok(b):
        return None
    pc = bits_to_int(b[:16])
    words = pc >> 11
    xi = (pc >> 9) & 1
    xpc_words = 0
    if xi:
        xpc_words = 1 + (b[16] if b.size > 16 else 0)  # XEB (msb of XPC_W1) announces XPC_W2
    if b.size != 16 + 16 * xpc_words + 16 * words + 16:
        return None
    epc_bits = b[16 + 16 * xpc_words:16 + 16 * xpc_words + 16 * words]
    epc = "".join(f"{bits_to_int(epc_bits[i:i + 4]):X}" for i in range(0, epc_bits.size, 4))
    return f"{pc:04X}", epc


class InventoryEngine:
    """Runs inventory rounds on ``device`` with ``config`` (see module docstring)."""

    def __init__(self, device, config: InventoryConfig):
        self.dev = device
        self.cfg = config
        t = config.timing
        if t.trcal_s is None:
            raise ValueError("InventoryConfig.timing needs trcal_s (TRcal = DR / BLF)")
        q = C.Query(dr=config.dr, m=config.m, trext=config.trext, sel=config.sel,
                    session=config.session, target=config.target, q=0)
        self.link = C.query_link(q, t.rtcal, t.trcal_s)
        self.window = T.reply_window(self.link.timing, config.reply_margin_s)
        self._last_end: Optional[float] = None
        self.result = InventoryResult()

    # ------------------------------------------------------------------ air helpers
    def _send(self, cmd, at_s: Optional[float] = None) -> float:
        earliest = self._last_end + self.link.timing.t4_s if self._last_end is not None else None
        if at_s is None or (earliest is not None and at_s < earliest):
            at_s = earliest
        start, end = self.dev.transmit(cmd, at_s)
        if self.result.commands == {}:
            self._t0 = start
        self.result.commands[cmd.NAME] = self.result.commands.get(cmd.NAME, 0) + 1
        self._last_end = end
        return end

    def _listen(self, cmd_end: float, kind: str, n_bits: Optional[int] = None) -> Reception:
        w0, w1 = self.window
        return self.dev.receive(cmd_end + w0, cmd_end + w1, ReplyExpectation(kind, self.link, n_bits))

    def _after(self, rx: Reception, cmd_end: float) -> float:
        """Earliest start of the next command after reception ``rx`` of the command ending at ``cmd_end``."""
        if rx.status == "empty" or rx.end_s is None:
            return cmd_end + self.window[1]
        return rx.end_s + self.cfg.t2_tpri * self.link.timing.tpri_s

    # ------------------------------------------------------------------ one slot
    def _slot(self, cmd_end: float) -> Tuple[str, float]:
        """Handle the slot opened by a command ending at ``cmd_end``: returns (outcome, next start)."""
        rx = self._listen(cmd_end, "rn16", 16)
        if rx.status == "empty":
            return "empty", self._after(rx, cmd_end)
        if rx.status != "ok" or rx.bits is None or len(rx.bits) != 16:
            return "collision", self._after(rx, cmd_end)
        rn16 = int(rx.bits, 2)
        ack_end = self._send(C.Ack(rn16), self._after(rx, cmd_end))
        rx2 = self._listen(ack_end, "epc")
        parsed = parse_epc_reply(rx2.bits) if (rx2.status == "ok" and rx2.bits) else None
        if parsed is None:
            self.result.nak += 1
            nak_end = self._send(C.Nak(), self._after(rx2, ack_end))
            return "single", nak_end + self.link.timing.t4_s
        pc, epc = parsed
        seen = self.result.tags.get(epc)
        if seen is None:
            seen = self.result.tags[epc] = TagSeen(epc=epc, pc=pc, first_s=rx2.start_s)
        seen.reads += 1
        seen.last_s = rx2.start_s
        return "single", self._after(rx2, ack_end)

    # ------------------------------------------------------------------ rounds
    def run(self) -> InventoryResult:
        cfg, res = self.cfg, self.result
        nxt: Optional[float] = None
        for sel in cfg.selects:
            nxt = self._send(sel, nxt) + self.link.timing.t4_s
        qfp = float(cfg.q_start)
        empty_rounds = 0
        while res.rounds < cfg.max_rounds:
            q = int(np.clip(round(qfp), 0, 15))
            end = self._send(C.Query(dr=cfg.dr, m=cfg.m, trext=cfg.trext, sel=cfg.sel, session=cfg.session,
                                     target=cfg.target, q=q), nxt)
            res.rounds += 1
            replies = 0
            slot = 0
            while True:
                outcome, nxt = self._slot(end)
                res.slots += 1
                res.q_trace.append(q)
                slot += 1
                if outcome == "empty":
                    res.empty += 1
                    qfp = max(0.0, qfp - cfg.c)
                elif outcome == "collision":
                    res.collisions += 1
                    replies += 1
                    qfp = min(15.0, qfp + cfg.c)
                else:
                    res.singles += 1
                    replies += 1
                new_q = int(np.clip(round(qfp), 0, 15))
                if new_q != q:
                    end = self._send(C.QueryAdjust(cfg.session, +1 if new_q > q else -1), nxt)
                    q, slot = new_q, 0
                    continue
                if slot >= (1 << q):
                    break
                end = self._send(C.QueryRep(cfg.session), nxt)
            empty_rounds = empty_rounds + 1 if replies == 0 else 0
            if empty_rounds >= cfg.empty_rounds_to_stop:
                break
        res.duration_s = (self._last_end - self._t0) if self._last_end is not None else 0.0
        return res
