"""``sdr-reader simulate gen2 --out BASE``: a synthetic Gen2 inventory capture with truth.

Reader commands (PIE, ``dsp.gen2.pie``), carrier leakage and several tags (FM0/Miller,
TRext, BLF errors, T1 jitter, a complex channel per tag, EPC lengths) through the channel
helpers (Eb/N0 on the reference tag's backscatter, CFO, phase noise, ci16 quantization);
see :mod:`drivers.simulator.gen2_capture`. Writes BASE.sigmf-meta/.sigmf-data and
BASE.truth.json (every command and reply, with the preamble's sample index).

Two modes:

* default: a fixed round script (``--rounds`` rounds of Query(``--q``) + QueryReps, ACK of
  every single reply, optional access with ``--read-words``);
* ``--inventory``: the real inventory engine (:mod:`sdr_reader.gen2.inventory`: Q algorithm
  from ``--q``, QueryRep/QueryAdjust, ACK/NAK, optional ``--select`` commands, Query
  ``--sel``/``--session``/``--target``) runs closed loop against the tag emulator, and the
  whole air log is rendered at the timing the loop produced. The truth then also lists each
  command's decoded fields, each reply's bits and the engine's result (``inventory``).
"""

from typing import Tuple

import numpy as np

from drivers.simulator import channel as ch
from drivers.simulator.gen2_capture import (Gen2SimConfig, default_tags, simulate_closed_loop,
                                            simulate_inventory)
from dsp.gen2 import commands as C
from dsp.gen2.pie import PieTiming
from ..errors import InputError
from .simulate import add_output_arguments

HELP = "Gen2 inventory capture: reader commands, leakage, tags with FM0/Miller replies, truth"

SELECT_TARGETS = {"S0": 0, "S1": 1, "S2": 2, "S3": 3, "SL": 4}
MEMBANKS = {"RFU": 0, "EPC": 1, "TID": 2, "USER": 3}
SEL_NAMES = {"ALL": 0, "~SL": 2, "NSL": 2, "SL": 3}
ROUNDS_SCRIPTED, ROUNDS_INVENTORY = 4, 100


def add_arguments(p) -> None:
    add_output_arguments(p, rate=2e6, freq=866.9e6)
    p.add_argument("--tags", type=int, default=3, help="number of tags (default 3)")
    p.add_argument("--epc", action="append", default=None,
                   help="EPC of a tag in hex (repeat for several; overrides --tags); words of 4 hex digits")
    p.add_argument("--epc-words", default="6", help="EPC lengths in words for random EPCs, comma list (default 6)")
    p.add_argument("--rounds", type=int, default=None,
                   help=f"scripted rounds (default {ROUNDS_SCRIPTED}); with --inventory the most rounds the "
                        f"engine may run (default {ROUNDS_INVENTORY})")
    p.add_argument("--q", type=int, default=2,
                   help="Query Q (default 2: 4 slots per round); with --inventory the Q algorithm's start value")
    p.add_argument("--encoding", choices=("FM0", "M2", "M4", "M8"), default="FM0")
    p.add_argument("--trext", action="store_true", help="tags send the pilot tone (TRext=1)")
    p.add_argument("--blf", type=float, default=40e3, help="nominal BLF, Hz (TRcal = DR / BLF)")
    p.add_argument("--dr", type=float, default=8.0, help="divide ratio 8 or 21.333 (64/3)")
    p.add_argument("--tari", type=float, default=25e-6, help="Tari, s (TRcal = DR/BLF must stay within 1.1-3 RTcal)")
    p.add_argument("--depth", type=float, default=0.9, help="reader ASK depth 0.8..1")
    p.add_argument("--blf-error", type=float, default=0.03, help="tag BLF errors uniform within +-this fraction")
    p.add_argument("--amplitude", type=float, default=0.01, help="|h| of the first tag (others up to 6 dB weaker)")
    p.add_argument("--leakage", type=float, default=0.5, help="carrier leakage amplitude, full scale = 1")
    p.add_argument("--ebn0", type=float, default=20.0, help="Eb/N0 of the first tag's backscatter, dB")
    p.add_argument("--cfo", type=float, default=0.0, help="residual carrier frequency offset, Hz")
    p.add_argument("--linewidth", type=float, default=0.0, help="oscillator linewidth (Wiener phase noise), Hz")
    p.add_argument("--read-words", type=int, default=0,
                   help="access each singulated tag: Req_RN, then Read of this many TID words (default 0: none; "
                        "scripted rounds only)")
    g = p.add_argument_group(
        "closed-loop inventory",
        "--inventory runs sdr_reader.gen2.inventory.InventoryEngine (Q algorithm with QueryRep/QueryAdjust, "
        "ACK, NAK on a failed EPC, sessions, targets, Select) against the tag emulator (each tag with its "
        "EPC, channel, BLF error and T1 jitter; slot collisions when several tags answer) and renders the "
        "engine's whole air log: every command at its PIE timing, every reply at the T1 it drew, the "
        "reader's T2 (10 Tpri after a reply) and T4 (2 RTcal). The engine hears the tags through an ideal "
        "bit-level decoder; the capture is for decoding by 'sdr-reader process'.")
    g.add_argument("--inventory", action="store_true",
                   help="closed-loop inventory instead of the fixed round script")
    g.add_argument("--select", action="append", default=None, metavar="TARGET:ACTION:BANK:POINTER:MASK",
                   help="a Select sent before the first Query (repeat for several): TARGET S0-S3 or SL, ACTION "
                        "0-7, BANK EPC/TID/USER (or 0-3), POINTER first mask bit address (decimal or 0x hex; "
                        "the EPC's first bit is 0x20), MASK hex digits (4 bits each) or b followed by bits; "
                        "e.g. SL:0:EPC:0x20:E200 asserts SL on tags whose EPC starts E200 and deasserts it on "
                        "the others")
    g.add_argument("--sel", default="all", metavar="SEL",
                   help="Query Sel: all (0/1), ~SL (2) or SL (3) (default all)")
    g.add_argument("--session", default="S0", metavar="S",
                   help="Query session S0-S3 (or 0-3; default S0)")
    g.add_argument("--target", default="A", choices=("A", "B"),
                   help="Query target inventoried flag (default A)")
    g.add_argument("--q-step", type=float, default=0.3, metavar="C",
                   help="Q algorithm step C, 0.1-0.5 (default 0.3)")


def _config(a) -> Gen2SimConfig:
    if a.rate <= 0 or a.blf <= 0 or _rounds(a) < 1 or not 0 <= a.q <= 8:
        raise InputError("simulate gen2: --rate and --blf must be positive, --rounds >= 1, --q in 0..8")
    if a.rate < 8 * a.blf:
        raise InputError(f"simulate gen2: --rate {a.rate:g} is under 4 samples per chip at BLF {a.blf:g}")
    if not 0.5 <= a.depth <= 1.0:
        raise InputError("simulate gen2: --depth must be within 0.5..1")
    if not 0 <= a.read_words <= 255:
        raise InputError("simulate gen2: --read-words must be within 0..255 (Read's WordCount)")
    m = {"FM0": 1, "M2": 2, "M4": 4, "M8": 8}[a.encoding]
    return Gen2SimConfig(rate=a.rate, freq_hz=a.freq, tari_s=a.tari, dr=a.dr, blf_hz=a.blf, m=m,
                         trext=a.trext, q=a.q, depth=a.depth, leakage=a.leakage, ebn0_db=a.ebn0,
                         cfo_hz=a.cfo, linewidth_hz=a.linewidth, read_words=a.read_words)


def _tags(a, rng):
    try:
        words = [int(w) for w in str(a.epc_words).split(",") if w.strip()]
    except ValueError:
        raise InputError(f"simulate gen2: --epc-words {a.epc_words!r} is not a comma list of integers") from None
    if not words or any(not 0 < w <= 31 for w in words):
        raise InputError("simulate gen2: --epc-words must be 1..31")
    n = len(a.epc) if a.epc else a.tags
    if n < 1:
        raise InputError("simulate gen2: need at least one tag")
    tags = default_tags(n, rng, amplitude=a.amplitude, blf_error=a.blf_error, epc_words=words)
    if a.epc:
        for t, e in zip(tags, a.epc):
            e = e.strip().upper()
            try:
                int(e, 16)
            except ValueError:
                raise InputError(f"simulate gen2: --epc {e!r} is not hex") from None
            if len(e) % 4 or len(e) // 4 > 31:
                raise InputError(f"simulate gen2: --epc {e!r} must be 1..31 words of 4 hex digits")
            t.epc = e
    return tags


def _rounds(a) -> int:
    if a.rounds is not None:
        return a.rounds
    return ROUNDS_INVENTORY if getattr(a, "inventory", False) else ROUNDS_SCRIPTED


def _int(text: str, what: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        raise InputError(f"simulate gen2: {what} {text!r} is not an integer") from None


def _mask_bits(text: str, spec: str) -> str:
    t = text.strip()
    if t[:1] in ("b", "B"):
        bits = t[1:]
        if any(c not in "01" for c in bits):
            raise InputError(f"simulate gen2: --select {spec!r}: mask {t!r} after 'b' must be 0/1 bits")
        return bits
    try:
        v = int(t, 16) if t else 0
    except ValueError:
        raise InputError(f"simulate gen2: --select {spec!r}: mask {t!r} is not hex (or b + bits)") from None
    return format(v, f"0{4 * len(t)}b") if t else ""


def parse_select(spec: str) -> C.Select:
    """A Select builder from TARGET:ACTION:BANK:POINTER:MASK (see --select)."""
    parts = spec.split(":")
    if len(parts) != 5:
        raise InputError(f"simulate gen2: --select {spec!r}: expected TARGET:ACTION:BANK:POINTER:MASK, "
                         f"e.g. SL:0:EPC:0x20:E200")
    tgt, act, bank, ptr, mask = (p.strip() for p in parts)
    target = SELECT_TARGETS.get(tgt.upper())
    if target is None:
        raise InputError(f"simulate gen2: --select {spec!r}: target {tgt!r} is not S0-S3 or SL")
    action = _int(act, f"--select {spec!r}: action")
    membank = MEMBANKS.get(bank.upper())
    if membank is None:
        membank = _int(bank, f"--select {spec!r}: bank")
    pointer = _int(ptr, f"--select {spec!r}: pointer")
    bits = _mask_bits(mask, spec)
    if not 0 <= action <= 7 or not 0 <= membank <= 3 or pointer < 0 or len(bits) > 255:
        raise InputError(f"simulate gen2: --select {spec!r}: action 0-7, bank 0-3, pointer >= 0 and a mask of "
                         f"at most 255 bits")
    return C.Select(target=target, action=action, membank=membank, pointer=pointer, mask=bits)


def _session(text: str) -> int:
    t = str(text).strip().upper()
    t = t[1:] if t.startswith("S") else t
    if t not in ("0", "1", "2", "3"):
        raise InputError(f"simulate gen2: --session {text!r} is not S0-S3")
    return int(t)


def _sel(text: str) -> int:
    t = str(text).strip().upper()
    if t in SEL_NAMES:
        return SEL_NAMES[t]
    if t in ("0", "1", "2", "3"):
        return int(t)
    raise InputError(f"simulate gen2: --sel {text!r} is not all, ~SL, SL or 0-3")


def _loop(a) -> dict:
    """The closed-loop settings (``simulate_closed_loop``'s inventory options); refuses them
    without --inventory (they would be ignored)."""
    given = [n for n, v, d in (("--select", a.select, None), ("--sel", a.sel, "all"), ("--session", a.session, "S0"),
                               ("--target", a.target, "A"), ("--q-step", a.q_step, 0.3)) if v != d]
    if not a.inventory:
        if given:
            raise InputError(f"simulate gen2: {', '.join(given)}: only with --inventory (closed-loop inventory)")
        return {}
    if a.read_words:
        raise InputError("simulate gen2: --read-words is for the scripted rounds; the inventory engine "
                         "does not access tags")
    if not 0.1 <= a.q_step <= 0.5:
        raise InputError("simulate gen2: --q-step must be within 0.1..0.5")
    selects: Tuple[C.Select, ...] = tuple(parse_select(s) for s in (a.select or ()))
    return dict(selects=selects, sel=_sel(a.sel), session=_session(a.session), target=a.target,
                q_start=float(a.q), c=float(a.q_step), max_rounds=_rounds(a))


def run(args, ui) -> int:
    from drivers.sigmf import write_sigmf

    rng = np.random.default_rng(args.seed)
    cfg = _config(args)
    for p in PieTiming.with_blf(cfg.tari_s, cfg.dr, cfg.blf_hz, data1_tari=cfg.data1_tari,
                                depth=cfg.depth).problems():
        ui.warn(f"reader timing outside Gen2: {p} (tags may not answer and decoders may not take such "
                "commands; see --tari, --dr, --blf, --depth)")
    loop = _loop(args)
    tags = _tags(args, rng)
    if args.inventory:
        x, truth, result = simulate_closed_loop(cfg, tags, rng, **loop)
    else:
        x, truth = simulate_inventory(cfg, tags, _rounds(args), rng)
    truth["seed"] = args.seed
    peak = float(np.max(np.abs(x))) if len(x) else 0.0
    if args.datatype == "ci16_le" and peak >= 1.0:
        ui.warn(f"peak |x| = {peak:.2f} exceeds full scale: ci16 samples will clip")
    write_sigmf(args.out, x, args.rate, center_freq=args.freq, datatype=args.datatype,
                global_extra={"core:description": "sdr-reader simulate gen2",
                              "sdr_reader:truth": "see .truth.json"})
    ch.write_truth(args.out, truth)
    n_epc = sum(1 for r in truth["replies"] if r["kind"] == "epc")
    ui.info(f"wrote {args.out}.sigmf-meta/.sigmf-data ({len(x)} samples, {args.datatype}, "
            f"{len(truth['commands'])} commands, {len(truth['replies'])} replies, {n_epc} EPC) "
            f"and {args.out}.truth.json")
    if args.inventory:
        ui.info(f"inventory: {result.rounds} rounds, {result.slots} slots ({result.empty} empty, "
                f"{result.collisions} collided, {result.singles} single), {result.nak} NAK, "
                f"{len(result.tags)} of {len(tags)} tags inventoried in {result.duration_s * 1e3:.1f} ms")
        for v in truth["inventory"]["air"]["violations"]:
            ui.warn(f"air timing: {v}")
    return 0
