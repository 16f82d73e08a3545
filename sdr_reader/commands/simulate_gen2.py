"""``sdr-reader simulate gen2 --out BASE``: a synthetic Gen2 inventory capture with truth.

Reader commands (PIE, ``dsp.gen2.pie``), carrier leakage and several tags (FM0/Miller,
TRext, BLF errors, T1 jitter, a complex channel per tag, EPC lengths) through the channel
helpers (Eb/N0 on the reference tag's backscatter, CFO, phase noise, ci16 quantization);
see :mod:`drivers.simulator.gen2_capture`. Writes BASE.sigmf-meta/.sigmf-data and
BASE.truth.json (every command and reply, with the preamble's sample index).
"""

import numpy as np

from drivers.simulator import channel as ch
from drivers.simulator.gen2_capture import Gen2SimConfig, default_tags, simulate_inventory
from ..errors import InputError
from .simulate import add_output_arguments

HELP = "Gen2 inventory capture: reader commands, leakage, tags with FM0/Miller replies, truth"


def add_arguments(p) -> None:
    add_output_arguments(p, rate=2e6, freq=866.9e6)
    p.add_argument("--tags", type=int, default=3, help="number of tags (default 3)")
    p.add_argument("--epc", action="append", default=None,
                   help="EPC of a tag in hex (repeat for several; overrides --tags); words of 4 hex digits")
    p.add_argument("--epc-words", default="6", help="EPC lengths in words for random EPCs, comma list (default 6)")
    p.add_argument("--rounds", type=int, default=4, help="inventory rounds (default 4)")
    p.add_argument("--q", type=int, default=2, help="Query Q (default 2: 4 slots per round)")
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
                   help="access each singulated tag: Req_RN, then Read of this many TID words (default 0: none)")


def _config(a) -> Gen2SimConfig:
    if a.rate <= 0 or a.blf <= 0 or a.rounds < 1 or not 0 <= a.q <= 8:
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


def run(args, ui) -> int:
    from drivers.sigmf import write_sigmf

    rng = np.random.default_rng(args.seed)
    cfg = _config(args)
    tags = _tags(args, rng)
    x, truth = simulate_inventory(cfg, tags, args.rounds, rng)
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
    return 0
