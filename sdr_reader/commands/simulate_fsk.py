"""``sdr-reader simulate fsk``: FSK sensor tags (fsk-v1 packets), monostatic or bistatic.

Several tags (``--tags N``) transmit fsk-v1 packets at random times (every 0.5-2 s), each
with its own clock error (uniform within +-``--clock-error``), amplitude and phase; either
all on the default pair or, with ``--fdma``, each tag on its own pair from ``--pairs``.
Bistatic: the carrier sits at ``--cfo`` Hz and drifts ``--drift`` Hz/s. Writes
``BASE.sigmf-meta`` + ``BASE.sigmf-data`` and ``BASE.truth.json`` (every packet: tag, seq,
codes, first preamble sample, clock error); with ``--fdma`` also ``BASE.deployment.toml``.
"""

import numpy as np

from drivers.simulator.channel import write_truth
from drivers.simulator.fsk_capture import FskScene, FskTagSim, synthesize

from ..errors import InputError
from .simulate import add_output_arguments

HELP = "FSK sensor tags (fsk-v1): random transmit times, clock error, CFO/drift, several tags"


def _pairs(text: str):
    out = []
    for part in text.split(","):
        try:
            a, b = part.split(":")
            out.append((float(a), float(b)))
        except ValueError:
            raise InputError(f"--pairs: expected F0:F1 pairs separated by commas (got {part!r})") from None
    return out


def add_arguments(p) -> None:
    add_output_arguments(p, rate=1e6, freq=868e6, duration=2.0, datatypes=("ci16_le", "cf32_le", "cu8", "ci8"),
                         extra_outputs=", BASE.deployment.toml with --fdma")
    p.add_argument("--tags", type=int, default=2, help="number of tags (default 2)")
    p.add_argument("--fdma", action="store_true", help="give each tag its own subcarrier pair from --pairs")
    p.add_argument("--pairs", default="100000:150000,45000:65000",
                   help="F0:F1 pairs for --fdma, comma separated")
    p.add_argument("--geometry", choices=("monostatic", "bistatic"), default="monostatic")
    p.add_argument("--cfo", type=float, default=40e3, help="bistatic carrier offset, Hz (default 40000)")
    p.add_argument("--drift", type=float, default=20.0, help="bistatic carrier drift, Hz/s (default 20)")
    p.add_argument("--clock-error", type=float, default=0.02, help="max |tag clock error|, relative (default 0.02)")
    p.add_argument("--amplitude", type=float, default=0.01, help="tag modulation amplitude, full scale 1")
    p.add_argument("--carrier", type=float, default=0.3, help="carrier amplitude at the receiver")
    p.add_argument("--ebn0", type=float, default=20.0, help="Eb/N0 of the weakest tag, dB (Eb from its total modulation power)")


def scene_from_args(a, rng: np.random.Generator) -> FskScene:
    if a.rate <= 0 or a.duration <= 0 or a.tags < 1:
        raise InputError("simulate fsk: --rate, --duration and --tags must be positive")
    if not 0 <= a.clock_error < 0.1:
        raise InputError(f"--clock-error must be in [0, 0.1) (got {a.clock_error})")
    pairs = _pairs(a.pairs) if a.fdma else [(100e3, 150e3)]
    if a.fdma and a.tags > len(pairs):
        raise InputError(f"--fdma with {a.tags} tags needs {a.tags} pairs in --pairs (got {len(pairs)})")
    tags = []
    for i in range(a.tags):
        f0, f1 = pairs[i % len(pairs)]
        tags.append(FskTagSim(tag_id=100 + i, f0_hz=f0, f1_hz=f1,
                              amplitude=a.amplitude * float(rng.uniform(1.0, 2.0)) if i else a.amplitude,
                              phase=float(rng.uniform(0, 2 * np.pi)),
                              clock_error=float(rng.uniform(-a.clock_error, a.clock_error)),
                              sensor=int(rng.integers(400, 1400)), vref=1638))
    bi = a.geometry == "bistatic"
    top = max(max(t.f0_hz, t.f1_hz) for t in tags) * (1 + a.clock_error) + (abs(a.cfo) if bi else 0)
    if top >= a.rate / 2:
        raise InputError(f"simulate fsk: subcarriers up to {top:.0f} Hz do not fit below Nyquist at --rate {a.rate:g}")
    return FskScene(rate=a.rate, duration_s=a.duration, tags=tags, carrier=a.carrier,
                    cfo_hz=a.cfo if bi else 0.0, drift_hz_per_s=a.drift if bi else 0.0, ebn0_db=a.ebn0)


def run(args, ui) -> int:
    from drivers.sigmf import write_sigmf

    rng = np.random.default_rng(args.seed)
    scene = scene_from_args(args, rng)
    x, truth = synthesize(scene, rng)
    truth.update(seed=args.seed, geometry=args.geometry, freq=args.freq, datatype=args.datatype)
    peak = float(np.max(np.abs(x))) if len(x) else 0.0
    if args.datatype != "cf32_le" and peak >= 1.0:
        ui.warn(f"peak |x| = {peak:.2f} exceeds full scale: integer samples will clip")
    write_sigmf(args.out, x, args.rate, center_freq=args.freq, datatype=args.datatype,
                global_extra={"core:description": "sdr-reader simulate fsk", "sdr_reader:truth": "see .truth.json"})
    write_truth(args.out, truth)
    if args.fdma:
        lines = ['name = "simulate fsk"', ""]
        for t in scene.tags:
            lines += ["[[tag]]", f"id = {t.tag_id}", 'protocol = "fsk"',
                      f"subcarriers_hz = [{t.f0_hz:.1f}, {t.f1_hz:.1f}]", ""]
        with open(str(args.out) + ".deployment.toml", "w") as f:
            f.write("\n".join(lines))
    ui.info(f"wrote {args.out}.sigmf-meta/.sigmf-data ({len(x)} samples, {args.datatype}), {args.out}.truth.json: "
            f"{len(truth['packets'])} packets from {len(scene.tags)} tags")
    return 0
