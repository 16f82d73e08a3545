"""Synthetic FSK sensor-tag captures: several tags, random transmit times, clock error, CFO.

Scene (complex baseband at ``rate``; time 0 = sample 0)::

    x = (C + sum over packets of h_tag * s_tag(t)) * exp(j (theta + 2 pi (cfo t + drift t^2 / 2)))
        + awgn

with ``C`` the carrier (leakage amplitude, real), ``s_tag`` the band-limited square wave of
the tag's phase-continuous FSK packet (lines with ``|cfo + k f| <= 0.45 rate``, up to the 7th
harmonic), ``h_tag = amplitude exp(j phase)`` (``amplitude^2`` = the tag's total modulation
power). Noise is set by ``ebn0_db`` on the *weakest* tag: sigma^2 = a_min^2 (rate / bit_rate)
/ 10^(EbN0/10), i.e. Eb from the tag's total modulation power (drivers.simulator.channel).
Monostatic: ``cfo = drift = 0``.

:func:`synthesize` returns ``(samples complex64, truth dict)``; the truth lists every packet
with its tag, seq, sensor/vref codes, start sample (first preamble bit) and clock error.
"""

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from dsp.fsk import PacketFormat, fsk_v1_format

from . import channel as ch
from .sensor_tags import add_fsk_packet, band_lines


@dataclass
class FskTagSim:
    """One simulated tag: packet ``tag_id``, subcarrier pair, amplitude/phase of its channel,
    clock error (relative), sensor and vref codes (vref default 1638 = 1.2 V of 3.0 V),
    ``seq``: the first packet's counter (None: random)."""

    tag_id: int
    f0_hz: float = 100e3
    f1_hz: float = 150e3
    amplitude: float = 0.01
    phase: float = 0.0
    clock_error: float = 0.0
    sensor: int = 812
    vref: int = 1638
    seq: Optional[int] = None


@dataclass
class FskScene:
    rate: float = 1e6
    duration_s: float = 2.0
    tags: List[FskTagSim] = field(default_factory=lambda: [FskTagSim(1)])
    bit_rate: float = 1000.0
    carrier: float = 0.3
    cfo_hz: float = 0.0
    drift_hz_per_s: float = 0.0
    carrier_phase: float = 0.3
    ebn0_db: Optional[float] = 20.0         # None: no noise
    interval_s: Tuple[float, float] = (0.5, 2.0)
    first_s: Tuple[float, float] = (0.02, 0.5)
    fmt: PacketFormat = field(default_factory=fsk_v1_format)
    max_harmonic: int = 7
    schedule: Optional[List[Tuple[int, float]]] = None   # explicit (tag index, start_s) list


def packet_times(scene: FskScene, rng: np.random.Generator) -> List[Tuple[int, float]]:
    """(tag index, start_s) of every packet that fits in the capture, sorted by time."""
    if scene.schedule is not None:
        return sorted(scene.schedule, key=lambda p: p[1])
    dur_pkt = scene.fmt.n_bits / scene.bit_rate * 1.05
    out = []
    for i, _ in enumerate(scene.tags):
        t = rng.uniform(*scene.first_s)
        while t + dur_pkt < scene.duration_s:
            out.append((i, float(t)))
            t += rng.uniform(*scene.interval_s)
    return sorted(out, key=lambda p: p[1])


def synthesize(scene: FskScene, rng: np.random.Generator):
    """Samples (complex64) and truth dict for ``scene``."""
    n = int(round(scene.rate * scene.duration_s))
    x = np.zeros(n, dtype=np.complex64)
    seqs = {i: int(rng.integers(0, 256)) for i in range(len(scene.tags))}
    for i, t in enumerate(scene.tags):
        if t.seq is not None:
            seqs[i] = int(t.seq) % 256
    cfo_max = abs(scene.cfo_hz) + abs(scene.drift_hz_per_s) * scene.duration_s
    packets = []
    for i, t0 in packet_times(scene, rng):
        tag = scene.tags[i]
        seq = seqs[i]
        seqs[i] = (seq + 1) % 256
        vals = {"tag_id": tag.tag_id, "seq": seq, "sensor": tag.sensor, "vref": tag.vref}
        bits = scene.fmt.encode(vals)
        sc = 1 + tag.clock_error
        lines = band_lines([tag.f0_hz * sc, tag.f1_hz * sc], np.sign(scene.cfo_hz) * cfo_max, 0.45 * scene.rate,
                           scene.max_harmonic)
        h = tag.amplitude * np.exp(1j * tag.phase)
        first, cnt = add_fsk_packet(x, scene.rate, bits, tag.f0_hz, tag.f1_hz, scene.bit_rate, t0, h,
                                    tag.clock_error, lines, phase0=float(rng.uniform(0, 2 * np.pi)))
        packets.append({"tag": i, "tag_id": tag.tag_id, "seq": seq, "sensor": tag.sensor, "vref": tag.vref,
                        "start_s": t0, "sample": first, "n_samples": cnt, "clock_error": tag.clock_error,
                        "f0_hz": tag.f0_hz, "f1_hz": tag.f1_hz, "amplitude": tag.amplitude, "lines": lines,
                        "cfo_hz": scene.cfo_hz + scene.drift_hz_per_s * t0})
    x += np.complex64(scene.carrier)
    if scene.cfo_hz or scene.drift_hz_per_s or scene.carrier_phase:
        x = ch.apply_cfo(x, scene.rate, scene.cfo_hz, scene.drift_hz_per_s, scene.carrier_phase)
    sigma = 0.0
    if scene.ebn0_db is not None and scene.tags:
        a_min = min(t.amplitude for t in scene.tags)
        sigma = ch.noise_sigma(a_min ** 2, scene.rate / scene.bit_rate, scene.ebn0_db)
        x += ch.awgn(n, sigma, rng)
    truth = {
        "kind": "fsk", "rate": scene.rate, "n_samples": n, "duration_s": scene.duration_s,
        "bit_rate": scene.bit_rate, "carrier": scene.carrier, "cfo_hz": scene.cfo_hz,
        "drift_hz_per_s": scene.drift_hz_per_s, "ebn0_db": scene.ebn0_db, "noise_sigma": sigma,
        "eb_definition": "Eb = amplitude^2 * samples_per_bit (the weakest tag's total modulation power)",
        "tags": [dict(t.__dict__) for t in scene.tags], "packets": packets,
    }
    return x, truth
