"""Synthetic EPC Gen2 captures: reader commands, carrier leakage and tag replies, with truth.

Model (monostatic reader, complex baseband at ``rate``; see ``channel.py`` for the primitives)::

    rx(t) = env(t) * (leakage + sum_i [h0_i + h_i b_i(t)]) ; b_i = -1 while tag i is idle
    rx    = apply_cfo(rx) * exp(j phase_noise) + awgn(sigma)   (-> optional ci16 quantization)

``env`` is the reader's PIE envelope (``dsp.gen2.pie``), ``b_i`` the tag's +-1 FM0/Miller
waveform (``dsp.gen2.tag_encoding``) at its own BLF (nominal x (1 + blf_error)), started T1
(+ jitter) after the end of the command it answers; ``h_i`` its channel (records.py phase
convention: arg(h) is what the reader reports), ``h0_i`` the mean of its two reflection states.
Noise: sigma from Eb/N0 on the backscatter component of the *reference* tag (``ref_tag``),
i.e. sigma^2 = |h_ref|^2 * samples_per_bit / 10^(EbN0/10).

The reader runs an inventory script: rounds of Query(Q) + 2^Q - 1 QueryReps; in each slot
the tags whose counter is 0 reply with an RN16; a single reply is ACKed and answered with
PC + EPC + CRC-16, a collision or an empty slot is not. With ``read_words`` > 0 the reader
then accesses the tag: Req_RN (reply: a handle + CRC-16) and Read of ``read_words`` TID words
(reply: header, the words or an error code, the handle, CRC-16). Truth lists every command and every
reply (sample of the preamble's first sample at the capture rate, EPC, RN16, h, BLF, T1...).

Closed loop (:func:`simulate_closed_loop`): instead of the script, the real
:class:`sdr_reader.gen2.inventory.InventoryEngine` (Q algorithm, QueryAdjust, ACK/NAK,
Select, sessions and targets) runs against the tag emulator
(:class:`drivers.simulator.gen2_tag_logic.SimulatedAir`), and the air log it produces is
rendered by the same :func:`render_capture` at the timing the loop produced.
"""

from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from dsp.crc import int_to_bits
from dsp.gen2 import tag_encoding as te
from dsp.gen2.commands import Ack, Query, QueryRep, Read, ReqRN, as_bits, parse_command, with_crc16
from dsp.gen2.pie import PieTiming, pie_command_waveform
from . import channel as ch


@dataclass
class TagModel:
    """One simulated tag. ``epc``: hex text (any whole number of 16-bit words); ``h``: channel
    (complex, full-scale units); ``h0``: mean reflection (adds to the leakage); ``blf_error``:
    fractional BLF error (Gen2 allows +-FT); ``t1_jitter_s``: std of T1 around its nominal;
    ``t1_offset_s``: constant offset added to T1; ``xpc``: XPC_W1 value to send (sets XI)."""

    epc: str
    h: complex = 0.01
    h0: complex = 0.0
    blf_error: float = 0.0
    t1_jitter_s: float = 0.0
    t1_offset_s: float = 0.0
    xpc: Optional[int] = None
    tid: Optional[str] = None           # TID memory (hex words); None: "E2801160" + the EPC

    def tid_hex(self) -> str:
        return (self.tid if self.tid is not None else "E2801160" + self.epc).upper()

    def read_reply_bits(self, wordptr: int, wordcount: int, handle: int) -> np.ndarray:
        """Reply to Read(TID bank, ``wordptr``, ``wordcount`` >= 1) with ``handle``: header 0 +
        the words + handle + CRC-16, or, past the end of the TID, header 1 + error code 0x03
        (memory overrun) + handle + CRC-16."""
        mem = self.tid_hex()
        words = mem[4 * wordptr:4 * (wordptr + wordcount)]
        if len(words) < 4 * wordcount:
            body = np.concatenate(([1], int_to_bits(0x03, 8)))
        else:
            body = np.concatenate(([0], int_to_bits(int(words, 16), 16 * wordcount)))
        return with_crc16(np.concatenate((body, int_to_bits(handle, 16))).astype(np.uint8)).astype(np.uint8)

    def pc_word(self) -> int:
        n_words = len(self.epc) // 4
        if len(self.epc) % 4 or not 0 <= n_words <= 31:
            raise ValueError(f"EPC {self.epc!r}: need a whole number (0-31) of 16-bit words")
        return (n_words << 11) | (0x0200 if self.xpc is not None else 0)

    def epc_reply_bits(self) -> np.ndarray:
        """PC [+ XPC_W1] + EPC + CRC-16 bits."""
        parts = [int_to_bits(self.pc_word(), 16)]
        if self.xpc is not None:
            parts.append(int_to_bits(self.xpc & 0x7FFF, 16))   # XEB = 0: no XPC_W2
        if self.epc:
            parts.append(int_to_bits(int(self.epc, 16), 4 * len(self.epc)))
        return with_crc16(np.concatenate(parts).astype(np.uint8)).astype(np.uint8)


@dataclass
class Gen2SimConfig:
    """Reader and channel parameters. Times in seconds, rates in samples/s, BLF in Hz."""

    rate: float = 2e6
    freq_hz: float = 866.9e6
    tari_s: float = 25e-6       # with data-1 = 2 Tari: RTcal 75 us, TRcal (200 us at 40 kHz) <= 3 RTcal
    data1_tari: float = 2.0
    dr: float = 8.0
    blf_hz: float = 40e3
    m: int = 1                 # 1 FM0, 2/4/8 Miller
    trext: bool = False
    q: int = 0
    depth: float = 0.9
    leakage: complex = 0.5
    ebn0_db: float = 20.0
    ref_tag: int = 0
    cfo_hz: float = 0.0
    linewidth_hz: float = 0.0
    t2_tpri: float = 10.0      # reader turnaround after a reply, in Tpri
    idle_s: float = 400e-6     # gap after a slot without reply before the next command
    round_gap_s: float = 0.0   # carrier-only time after each inventory round
    closing_rep: bool = False  # a QueryRep ends each round (the last ACKed tag leaves; no reply)
    read_words: int = 0        # > 0: after each EPC, Req_RN then Read(TID, 0, read_words) (access)
    lead_s: float = 300e-6     # carrier-on time before the first command
    tail_s: float = 300e-6


def _timing(cfg: Gen2SimConfig) -> PieTiming:
    return PieTiming.with_blf(cfg.tari_s, cfg.dr, cfg.blf_hz, data1_tari=cfg.data1_tari, depth=cfg.depth)


def reply_window(rate: float, encoding: str, bits: Sequence[int], h: complex, ebn0_db: float,
                 blf_hz: float, t1_s: float, rng: np.random.Generator, trext: bool = False,
                 dc: complex = 0j, extra_s: float = 300e-6, n_samples: Optional[int] = None,
                 noise_only: bool = False) -> Tuple[np.ndarray, Dict[str, Any]]:
    """One carrier-removed reply window: index 0 = end of the command, the reply starts
    ``t1_s`` later (pilot included), then ``extra_s`` of noise. ``blf_hz`` is the tag's actual
    BLF. ``dc``: residual DC during the reply (tag idle vs mean state). Noise by Eb/N0 on
    ``h b(t)``. Returns (complex64 samples, truth: start (fractional preamble start, samples),
    reply_start, sigma)."""
    chips, npil = te.reply_chips(encoding, bits, trext)
    dur = len(chips) / (2.0 * blf_hz)
    n = int(n_samples) if n_samples is not None else int(np.ceil((t1_s + dur + extra_s) * rate))
    spb = rate / te.bit_rate(encoding, blf_hz)
    sigma = ch.noise_sigma(abs(h) ** 2, spb, ebn0_db)
    x = ch.awgn(n, sigma, rng)
    if not noise_only:
        w = te.chips_to_waveform(chips, rate, blf_hz, n, t0_s=t1_s)
        inside = w != 0
        x = x + (h * w + dc * inside).astype(np.complex64)
    truth = {"reply_start": t1_s * rate, "start": (t1_s + npil / (2.0 * blf_hz)) * rate,
             "sigma": sigma, "n_samples_reply": dur * rate}
    return x.astype(np.complex64), truth


@dataclass(frozen=True)
class TimedCommand:
    """A reader command on the air: ``command`` (a builder of :mod:`dsp.gen2.commands`), its
    delimiter's falling edge at ``t_s`` seconds from the capture's first sample."""

    command: Any
    t_s: float


@dataclass(frozen=True)
class TimedReply:
    """A tag reply on the air: tag index ``tag`` (into the TagModel list), payload ``bits``
    (uint8 0/1, no preamble/dummy), first symbol (pilot included) at ``t_s`` seconds from the
    capture's first sample, at the tag's actual ``blf_hz``."""

    tag: int
    bits: np.ndarray
    t_s: float
    blf_hz: float


def command_dips(x: np.ndarray, start: int, length: int, hole: int, every: int, rng: np.random.Generator,
                 level: float = -0.4) -> Tuple[np.ndarray, np.ndarray]:
    """A window ``x`` overlapped by a reader command from sample ``start`` for ``length``
    samples, as a decoder sees it after carrier removal: holes of ``hole`` samples every
    ``every`` (PIE low pulses with their guard) where the carrier is pulled down (``level``
    plus a little noise); returns (the samples, the uint8 mask that is 0 in the holes)."""
    y = np.array(x, dtype=np.complex64, copy=True)
    mask = np.ones(len(y), dtype=np.uint8)
    for s0 in range(int(start), min(int(start) + int(length), len(y)), int(every)):
        n = len(y[s0:s0 + hole])
        y[s0:s0 + hole] = (level + 0.05 * rng.standard_normal(n)).astype(np.complex64)
        mask[s0:s0 + hole] = 0
    return y, mask


def command_truth(cmd, t_s: float, rate: float, timing: PieTiming) -> Tuple[Dict[str, Any], float]:
    """Truth entry of a command whose delimiter falls at ``t_s`` (s): name, bits, ``sample``
    (delimiter fall, rounded to the capture rate) and ``end`` (fractional sample of the last
    symbol's end); returns (entry, end time in s)."""
    wf = pie_command_waveform(cmd, rate, timing, lead_s=0.0, tail_s=0.0, t0_s=0.0)
    end_t = t_s + wf.end / rate
    return {"name": cmd.NAME, "bits": "".join(str(int(b)) for b in cmd.bits()),
            "sample": int(round(t_s * rate)), "end": end_t * rate}, end_t


def reply_truth(tag: "TagModel", tag_i: int, bits: np.ndarray, kind: str, t_start_s: float, t1_s: float,
                blf_hz: float, enc: str, trext: bool, rate: float, collided: bool) -> Dict[str, Any]:
    """Truth entry of one reply starting (pilot included) at ``t_start_s``: ``sample`` is the
    preamble's first sample (pilot excluded) at ``rate``; RN16/handle, Read data or error
    code decoded from ``bits``; the tag's channel figures (records.py phase convention)."""
    _, npil = te.reply_chips(enc, bits, trext)
    pre = t_start_s + npil / (2.0 * blf_hz)
    rn_bits = {"rn16": bits[:16], "handle": bits[:16], "read": bits[-32:-16]}.get(kind)
    return {"kind": kind, "tag": tag_i, "epc": tag.epc.upper() if kind == "epc" else None,
            "rn16": None if rn_bits is None else format(int("".join(map(str, rn_bits)), 2), "04X"),
            "data": None if kind != "read" or bits[0] else
            format(int("".join(map(str, bits[1:-32])), 2), "0{}X".format((len(bits) - 33) // 4)),
            "error_code": int("".join(map(str, bits[1:9])), 2) if kind == "read" and bits[0] else None,
            "sample": int(round(pre * rate)), "start": pre * rate, "t1_s": t1_s,
            "blf_hz": blf_hz, "phase_rad": float(np.angle(tag.h)) % (2 * np.pi),
            "rssi_dbfs": float(10 * np.log10(abs(tag.h) ** 2)), "h": [tag.h.real, tag.h.imag],
            "collided": collided, "encoding": enc, "trext": trext}


def render_capture(cfg: Gen2SimConfig, tags: Sequence[TagModel], commands: Sequence[TimedCommand],
                   replies: Sequence[TimedReply], t_end_s: float,
                   rng: np.random.Generator) -> Tuple[np.ndarray, float]:
    """Render an air log to complex64 IQ of ``ceil(t_end_s * rate)`` samples (the model in
    the module docstring): every command's PIE envelope at ``cfg``'s timing and depth, every
    reply (replies overlapping in time add up: collisions), leakage, CFO, phase noise, AWGN.
    ``rng`` draws the phase noise then the noise (in that order). Returns (samples, sigma)."""
    rate = float(cfg.rate)
    enc = te.ENCODINGS[(1, 2, 4, 8).index(cfg.m)]
    timing = _timing(cfg)
    n = int(np.ceil(t_end_s * rate))
    env = np.ones(n, dtype=np.float64)
    for tc in commands:
        wf = pie_command_waveform(tc.command, rate, timing, lead_s=0.0, tail_s=0.0, t0_s=0.0)
        t0 = tc.t_s
        i0 = int(np.floor(t0 * rate))
        seg = wf.samples[: max(0, n - i0)]
        # the waveform's sample k sits at time k / rate after t0 (delimiter fall at t0)
        frac = t0 * rate - i0
        pos = np.arange(len(seg)) - frac
        env[i0:i0 + len(seg)] = np.minimum(env[i0:i0 + len(seg)], np.interp(pos, np.arange(len(seg)), seg))
    tagsum = np.full(n, sum(complex(tg.h0) - complex(tg.h) for tg in tags), dtype=np.complex128)
    for tr in replies:
        chips, _ = te.reply_chips(enc, tr.bits, cfg.trext)
        t0, blf = tr.t_s, tr.blf_hz
        i0 = int(np.floor(t0 * rate))
        dur = len(chips) / (2.0 * blf)
        i1 = min(n, int(np.ceil((t0 + dur) * rate)) + 1)
        w = te.chips_to_waveform(chips, rate, blf, i1 - i0, t0_s=t0 - i0 / rate)
        inside = te.chips_to_waveform(np.ones(len(chips)), rate, blf, i1 - i0, t0_s=t0 - i0 / rate)
        h = complex(tags[tr.tag].h)
        # during the reply the tag follows b(t); outside it rests at b = -1 (already in tagsum)
        tagsum[i0:i1] += h * (w + inside)
    rx = env * (complex(cfg.leakage) + tagsum)
    if cfg.cfo_hz:
        rx = ch.apply_cfo(rx, rate, cfg.cfo_hz)
    if cfg.linewidth_hz > 0:
        rx = rx * np.exp(1j * ch.wiener_phase_noise(n, rate, cfg.linewidth_hz, rng))
    href = abs(complex(tags[cfg.ref_tag].h))
    spb = rate / te.bit_rate(enc, cfg.blf_hz)
    sigma = ch.noise_sigma(href ** 2, spb, cfg.ebn0_db)
    x = (rx + ch.awgn(n, sigma, rng)).astype(np.complex64)
    return x, sigma


def capture_truth(cfg: Gen2SimConfig, tags: Sequence[TagModel], n: int, sigma: float,
                  commands: List[Dict[str, Any]], replies: List[Dict[str, Any]]) -> Dict[str, Any]:
    """The truth dict of a rendered capture (configuration, tags, commands, replies)."""
    enc = te.ENCODINGS[(1, 2, 4, 8).index(cfg.m)]
    timing = _timing(cfg)
    return {
        "kind": "gen2", "rate": float(cfg.rate), "freq_hz": cfg.freq_hz, "n_samples": n, "encoding": enc,
        "trext": cfg.trext, "blf_hz": cfg.blf_hz, "dr": cfg.dr, "tari_s": cfg.tari_s,
        "rtcal_s": timing.rtcal, "trcal_s": timing.trcal_s, "depth": cfg.depth, "q": cfg.q,
        "leakage": [complex(cfg.leakage).real, complex(cfg.leakage).imag], "ebn0_db": cfg.ebn0_db,
        "noise_sigma": sigma, "cfo_hz": cfg.cfo_hz, "linewidth_hz": cfg.linewidth_hz,
        "tags": [{"epc": tg.epc.upper(), "h": [complex(tg.h).real, complex(tg.h).imag],
                  "phase_rad": float(np.angle(tg.h)) % (2 * np.pi), "blf_error": tg.blf_error,
                  "t1_jitter_s": tg.t1_jitter_s, "xpc": tg.xpc, "tid": tg.tid_hex()} for tg in tags],
        "commands": commands, "replies": replies,
    }


def simulate_inventory(cfg: Gen2SimConfig, tags: Sequence[TagModel], n_rounds: int,
                       rng: np.random.Generator) -> Tuple[np.ndarray, Dict[str, Any]]:
    """Synthesize ``n_rounds`` scripted inventory rounds; returns (complex64 samples, truth dict)."""
    if not tags:
        raise ValueError("simulate_inventory needs at least one tag")
    enc = te.ENCODINGS[(1, 2, 4, 8).index(cfg.m)]
    timing = _timing(cfg)
    tpri = 1.0 / cfg.blf_hz
    t1_nom = max(timing.rtcal, 10 * tpri)
    rate = float(cfg.rate)
    air_cmds: List[TimedCommand] = []
    air_replies: List[TimedReply] = []
    commands: List[Dict[str, Any]] = []
    replies: List[Dict[str, Any]] = []
    t = cfg.lead_s

    def add_command(cmd) -> float:
        air_cmds.append(TimedCommand(cmd, t))
        entry, end_t = command_truth(cmd, t, rate, timing)
        commands.append(entry)
        return end_t

    def add_reply(tag_i: int, bits: np.ndarray, kind: str, t_cmd_end: float, collided: bool) -> float:
        tag = tags[tag_i]
        blf = cfg.blf_hz * (1.0 + tag.blf_error)
        t1 = t1_nom + tag.t1_offset_s + (rng.normal(0.0, tag.t1_jitter_s) if tag.t1_jitter_s > 0 else 0.0)
        t_start = t_cmd_end + t1
        air_replies.append(TimedReply(tag_i, bits, t_start, blf))
        replies.append(reply_truth(tag, tag_i, bits, kind, t_start, t1, blf, enc, cfg.trext, rate, collided))
        return t_start + te.reply_chips(enc, bits, cfg.trext)[0].size / (2.0 * blf)

    for k in range(n_rounds):
        if k:
            t += cfg.round_gap_s
        slots = rng.integers(0, 2 ** cfg.q, len(tags))
        for slot in range(2 ** cfg.q):
            cmd = Query(dr=cfg.dr, m=cfg.m, trext=cfg.trext, q=cfg.q) if slot == 0 else QueryRep()
            end = add_command(cmd)
            who = [i for i in range(len(tags)) if slots[i] == slot]
            if not who:
                t = end + cfg.idle_s
                continue
            ends = []
            rn = {}
            for i in who:
                rn[i] = int(rng.integers(0, 1 << 16))
                ends.append(add_reply(i, int_to_bits(rn[i], 16), "rn16", end, len(who) > 1))
            t = max(ends) + cfg.t2_tpri * tpri
            if len(who) > 1:
                t += cfg.idle_s
                continue
            i = who[0]
            end = add_command(Ack(rn16=rn[i]))
            t = add_reply(i, tags[i].epc_reply_bits(), "epc", end, False) + cfg.t2_tpri * tpri
            if cfg.read_words > 0:
                # access: a handle (Req_RN -> handle + CRC-16), then Read of the TID bank
                end = add_command(ReqRN(rn16=rn[i]))
                handle = int(rng.integers(0, 1 << 16))
                hb = with_crc16(int_to_bits(handle, 16).astype(np.uint8)).astype(np.uint8)
                t = add_reply(i, hb, "handle", end, False) + cfg.t2_tpri * tpri
                end = add_command(Read(membank=2, wordptr=0, wordcount=cfg.read_words, rn16=handle))
                t = add_reply(i, tags[i].read_reply_bits(0, cfg.read_words, handle), "read", end,
                              False) + cfg.t2_tpri * tpri
        if cfg.closing_rep:
            # the QueryRep that moves the last acknowledged tag to its inventoried state: the
            # tags' slot counters are exhausted, so nobody replies
            t = add_command(QueryRep()) + cfg.idle_s
    t_total = t + cfg.tail_s
    x, sigma = render_capture(cfg, tags, air_cmds, air_replies, t_total, rng)
    return x, capture_truth(cfg, tags, len(x), sigma, commands, replies)


def default_tags(n: int, rng: np.random.Generator, amplitude: float = 0.01,
                 blf_error: float = 0.03, epc_words: Sequence[int] = (6,)) -> List[TagModel]:
    """``n`` tags with random EPCs (lengths cycling through ``epc_words``), random channel
    phases, amplitudes within 6 dB of ``amplitude`` and BLF errors within +-``blf_error``."""
    out = []
    for i in range(n):
        words = int(epc_words[i % len(epc_words)])
        epc = "".join(format(int(v), "04X") for v in rng.integers(0, 1 << 16, words))
        amp = amplitude * 10 ** (rng.uniform(-6, 0) / 20) if i else amplitude
        out.append(TagModel(epc=epc, h=complex(amp * np.exp(1j * rng.uniform(0, 2 * np.pi))),
                            h0=complex(0.5 * amp * np.exp(1j * rng.uniform(0, 2 * np.pi))),
                            blf_error=float(rng.uniform(-blf_error, blf_error)), t1_jitter_s=2e-6))
    return out


# =========================================================================== closed loop
def emulated_tags(cfg: Gen2SimConfig, tags: Sequence[TagModel], rng: np.random.Generator) -> list:
    """SimTags (protocol emulator + air figures) for ``tags``: each TagLogic gets its EPC,
    TID (``tid_hex``), XPC and an rng seeded from ``rng``; ``blf_error`` as given; the T1
    offset and jitter std (seconds) become fractions of the nominal T1 max(RTcal, 10 Tpri)."""
    from .gen2_tag_logic import SimTag, TagLogic

    timing = _timing(cfg)
    t1_nom = max(timing.rtcal, 10.0 / cfg.blf_hz)
    seeds = rng.integers(0, 2 ** 63 - 1, size=len(tags))
    return [SimTag(TagLogic(tg.epc, np.random.default_rng(int(sd)), tid=tg.tid_hex(), xpc=tg.xpc),
                   blf_error=float(tg.blf_error), t1_jitter=float(tg.t1_offset_s) / t1_nom,
                   t1_jitter_std=float(tg.t1_jitter_s) / t1_nom)
            for tg, sd in zip(tags, seeds)]


def _json_fields(fields: Dict[str, Any]) -> Dict[str, Any]:
    return {k: (v if isinstance(v, (str, int, float, type(None))) else str(v)) for k, v in fields.items()}


def air_log_script(cfg: Gen2SimConfig, tags: Sequence[TagModel], log) -> Tuple[
        List[TimedCommand], List[TimedReply], List[Dict[str, Any]], List[Dict[str, Any]]]:
    """Timed commands/replies and their truth entries from a SimulatedAir log (times in air
    seconds = seconds from the capture's first sample). A command's truth adds its decoded
    ``fields`` (:func:`dsp.gen2.commands.parse_command`), ``start`` (fractional sample of the
    delimiter's fall; ``sample`` is it rounded), ``start_s``/``end_s``; a reply's
    adds its ``bits``, ``end_s`` and ``command`` (index in the commands list of the command
    it answers). Replies answering the same command are ``collided``."""
    timing = _timing(cfg)
    rate = float(cfg.rate)
    enc = te.ENCODINGS[(1, 2, 4, 8).index(cfg.m)]
    cmds: List[TimedCommand] = []
    reps: List[TimedReply] = []
    cmd_truth: List[Dict[str, Any]] = []
    rep_truth: List[Dict[str, Any]] = []
    cmd_of_log: Dict[int, int] = {}
    answers: Dict[int, int] = {}
    for ev in log:
        if ev.who != "reader":
            answers[ev.answers] = answers.get(ev.answers, 0) + 1
    for k, ev in enumerate(log):
        if ev.who == "reader":
            cmd_of_log[k] = len(cmds)
            cmds.append(TimedCommand(ev.command, ev.start_s))
            entry, _ = command_truth(ev.command, ev.start_s, rate, timing)
            entry["fields"] = _json_fields(parse_command(ev.command.bits()).fields)
            entry["start"], entry["start_s"], entry["end_s"] = ev.start_s * rate, ev.start_s, ev.end_s
            cmd_truth.append(entry)
            continue
        bits = as_bits(ev.bits)
        reps.append(TimedReply(ev.tag, bits, ev.start_s, float(ev.blf_hz)))
        entry = reply_truth(tags[ev.tag], ev.tag, bits, ev.what, ev.start_s, float(ev.t1_s), float(ev.blf_hz),
                            enc, cfg.trext, rate, answers[ev.answers] > 1)
        entry["bits"], entry["end_s"], entry["command"] = ev.bits, ev.end_s, cmd_of_log[ev.answers]
        rep_truth.append(entry)
    return cmds, reps, cmd_truth, rep_truth


#: a receiver's widest reply search after a command: T1 x (1 + 0.22 BLF tolerance + 0.1
#: margin) + 2 us, and an RN16 at 0.78 x BLF (what ``sdr_reader.gen2.reply_block`` listens for)
LISTEN_T1_FACTOR, LISTEN_BLF_FACTOR, LISTEN_PAD_S = 1.32, 0.78, 22e-6


def _last_slot_heard_s(cfg: Gen2SimConfig, log) -> float:
    """When a receiver's reply window after the last command closes (s): the capture runs
    at least that long, so the final empty slot is seen whole, not cut by the file's end."""
    ends = [ev.end_s for ev in log if ev.who == "reader"]
    if not ends:
        return 0.0
    enc = te.ENCODINGS[(1, 2, 4, 8).index(cfg.m)]
    t1_nom = max(_timing(cfg).rtcal, 10.0 / cfg.blf_hz)
    return max(ends) + t1_nom * LISTEN_T1_FACTOR + LISTEN_PAD_S + \
        te.reply_duration_s(enc, 16, cfg.blf_hz * LISTEN_BLF_FACTOR, cfg.trext)


#: the InventoryConfig fields a closed-loop run takes from the caller (the link settings --
#: Tari, depth, DR, BLF, M, TRext, T2 -- come from Gen2SimConfig)
LOOP_OPTIONS = ("sel", "session", "target", "q_start", "c", "max_rounds", "empty_rounds_to_stop", "selects")


def simulate_closed_loop(cfg: Gen2SimConfig, tags: Sequence[TagModel], rng: np.random.Generator, **loop):
    """Run the InventoryEngine against the tag emulator and render the air log as IQ.

    ``loop``: :class:`sdr_reader.gen2.inventory.InventoryConfig` options (``LOOP_OPTIONS``:
    Query ``sel``/``session``/``target``, Q algorithm ``q_start``/``c``, the stop rules, and
    ``selects``, Select builders sent once before the first Query); the engine's defaults for
    the rest.

    The engine talks to :class:`~drivers.simulator.gen2_tag_logic.SimulatedAir` (commands
    reach the tags as bits; the engine hears the replies through the ideal bit-level
    decoder: one reply -> its bits, overlapping replies -> a collision) starting
    ``cfg.lead_s`` into the capture; the capture ends ``cfg.tail_s`` after the last
    transmission or after a receiver's reply window following the last command, whichever is
    later. Returns (complex64 samples, truth, InventoryResult). Truth: as
    :func:`simulate_inventory` (commands with ``fields``, replies with ``bits``) plus
    ``mode`` "closed_loop" and ``inventory``: the loop config, the engine's result and the
    air's timing checks (T1/T2 measured, violations)."""
    from sdr_reader.gen2.inventory import InventoryConfig, InventoryEngine
    from .gen2_tag_logic import SimulatedAir

    if not tags:
        raise ValueError("simulate_closed_loop needs at least one tag")
    timing = _timing(cfg)
    sim_tags = emulated_tags(cfg, tags, rng)
    air = SimulatedAir(sim_tags, timing, phy="bits", rng=np.random.default_rng(int(rng.integers(0, 2 ** 63 - 1))),
                       start_s=cfg.lead_s)
    unknown = sorted(set(loop) - set(LOOP_OPTIONS))
    if unknown:
        raise TypeError(f"simulate_closed_loop: unknown inventory options {unknown}")
    if "selects" in loop:
        loop["selects"] = tuple(loop["selects"])
    icfg = InventoryConfig(timing=timing, dr=cfg.dr, m=cfg.m, trext=cfg.trext, t2_tpri=cfg.t2_tpri, **loop)
    result = InventoryEngine(air, icfg).run()
    cmds, reps, cmd_truth, rep_truth = air_log_script(cfg, tags, air.log)
    t_end = max([cfg.lead_s, air.now_s, _last_slot_heard_s(cfg, air.log)] + [ev.end_s for ev in air.log]) + cfg.tail_s
    x, sigma = render_capture(cfg, tags, cmds, reps, t_end, rng)
    truth = capture_truth(cfg, tags, len(x), sigma, cmd_truth, rep_truth)
    truth["q"] = next((c["fields"]["Q"] for c in cmd_truth if c["name"] == "Query"), None)
    truth["mode"] = "closed_loop"
    truth["inventory"] = {
        "config": dict({k: getattr(icfg, k) for k in LOOP_OPTIONS if k != "selects"}, t2_tpri=icfg.t2_tpri,
                       selects=[_json_fields(parse_command(sl.bits()).fields) for sl in icfg.selects]),
        "result": {"epcs": sorted(result.tags),
                   "tags": {e: {"pc": t.pc, "reads": t.reads, "first_s": t.first_s, "last_s": t.last_s}
                            for e, t in sorted(result.tags.items())},
                   "slots": result.slots, "empty": result.empty, "collisions": result.collisions,
                   "singles": result.singles, "rounds": result.rounds, "nak": result.nak,
                   "commands": dict(result.commands), "q_trace": list(result.q_trace),
                   "duration_s": result.duration_s},
        "air": {"violations": list(air.violations), "t1_s": list(air.t1_measured),
                "t2_s": [list(v) for v in air.t2_measured]},
    }
    return x, truth, result

