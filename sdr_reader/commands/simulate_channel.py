"""``sdr-reader simulate channel``: a generic backscatter channel capture.

A carrier with leakage, an optional periodic ASK envelope (the reader modulating), one tag
switching between two reflection states with a square-wave subcarrier (or random bits),
seen through a complex channel, with CFO and drift, Wiener phase noise, AWGN set by Eb/N0 on
the modulated component, a DC offset, and quantization to ci16 (or cf32). Truth JSON holds
every parameter and the modulated component's power.
"""

import numpy as np

from drivers.simulator import channel as ch
from ..errors import InputError
from .simulate import add_output_arguments

HELP = "generic channel: carrier leakage, ASK envelope, backscatter, CFO, phase noise, AWGN, ci16"


def add_arguments(p) -> None:
    add_output_arguments(p, rate=2e6, freq=866.9e6, duration=0.1)
    p.add_argument("--leakage", type=float, default=0.5, help="carrier leakage amplitude, full scale = 1")
    p.add_argument("--tag-amplitude", type=float, default=0.01, help="|h| of the tag's backscatter")
    p.add_argument("--tag-phase", type=float, default=1.0, help="arg(h), radians")
    p.add_argument("--subcarrier", type=float, default=40e3, help="tag square-wave frequency, Hz (0: random bits)")
    p.add_argument("--bit-rate", type=float, default=40e3, help="bits/s used for Eb/N0 and random bits")
    p.add_argument("--ebn0", type=float, default=20.0, help="Eb/N0 of the modulated component, dB")
    p.add_argument("--cfo", type=float, default=0.0, help="carrier frequency offset, Hz")
    p.add_argument("--drift", type=float, default=0.0, help="CFO drift, Hz/s")
    p.add_argument("--linewidth", type=float, default=0.0, help="oscillator linewidth for Wiener phase noise, Hz")
    p.add_argument("--dc", type=complex, default=0j, help="receiver DC offset (complex, e.g. 0.01+0.02j)")
    p.add_argument("--ask-period", type=float, default=0.0, help="period of reader ASK dips, s (0: none)")
    p.add_argument("--ask-width", type=float, default=12.5e-6, help="width of each ASK dip, s")
    p.add_argument("--ask-depth", type=float, default=0.9, help="ASK modulation depth 0..1")


def synthesize(a, rng: np.random.Generator):
    """Return (samples complex64, truth dict) for parsed options ``a``."""
    if a.rate <= 0 or a.duration <= 0:
        raise InputError("simulate channel: --rate and --duration must be positive")
    n = int(round(a.rate * a.duration))
    t = np.arange(n) / a.rate
    env = np.ones(n, dtype=np.float32)
    if a.ask_period > 0:
        env[(t % a.ask_period) < a.ask_width] = 1.0 - a.ask_depth
    if a.subcarrier > 0:
        states = (np.floor(2 * a.subcarrier * t) % 2).astype(np.float32)
    else:
        bits = rng.integers(0, 2, int(np.ceil(a.duration * a.bit_rate)) + 1)
        states = bits[(t * a.bit_rate).astype(np.int64)].astype(np.float32)
    h = a.tag_amplitude * np.exp(1j * a.tag_phase)
    tag = (h * (2 * states - 1) * env).astype(np.complex64)
    p_mod = ch.modulated_power(tag)
    x = (a.leakage * env).astype(np.complex64) + tag
    x = ch.apply_cfo(x, a.rate, a.cfo, a.drift)
    if a.linewidth > 0:
        x = (x * np.exp(1j * ch.wiener_phase_noise(n, a.rate, a.linewidth, rng))).astype(np.complex64)
    sigma = ch.noise_sigma(p_mod, a.rate / a.bit_rate, a.ebn0)
    x = x + ch.awgn(n, sigma, rng) + np.complex64(a.dc)
    truth = {
        "kind": "channel", "rate": a.rate, "freq": a.freq, "n_samples": n, "leakage": a.leakage,
        "h": [h.real, h.imag], "subcarrier_hz": a.subcarrier, "bit_rate": a.bit_rate, "ebn0_db": a.ebn0,
        "modulated_power": p_mod, "noise_sigma": sigma, "cfo_hz": a.cfo, "drift_hz_per_s": a.drift,
        "linewidth_hz": a.linewidth, "dc": [a.dc.real, a.dc.imag], "seed": a.seed,
        "ask": {"period_s": a.ask_period, "width_s": a.ask_width, "depth": a.ask_depth},
    }
    return x.astype(np.complex64), truth


def run(args, ui) -> int:
    from drivers.sigmf import write_sigmf

    rng = np.random.default_rng(args.seed)
    x, truth = synthesize(args, rng)
    peak = float(np.max(np.abs(x))) if len(x) else 0.0
    if args.datatype == "ci16_le" and peak >= 1.0:
        ui.warn(f"peak |x| = {peak:.2f} exceeds full scale: ci16 samples will clip")
    write_sigmf(args.out, x, args.rate, center_freq=args.freq, datatype=args.datatype,
                global_extra={"core:description": "sdr-reader simulate channel",
                              "sdr_reader:truth": "see .truth.json"})
    ch.write_truth(args.out, truth)
    ui.info(f"wrote {args.out}.sigmf-meta/.sigmf-data ({len(x)} samples, {args.datatype}) and {args.out}.truth.json")
    return 0
