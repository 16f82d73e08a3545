"""FSK (fsk-v1) packet success and BER vs Eb/N0, CFO unknown in +-200 kHz, clock error +-2 %.

Each capture (1 MS/s, 1.15 s) holds four fsk-v1 packets on the default pair (one per tag,
no overlap), CFO uniform in +-200 kHz drifting 30 Hz/s, tag clock errors uniform in
+-2 %, Eb/N0 from the tag's total modulation power. The receiver is the product path:
carrier acquisition (dsp.carrier.acquire_carrier) then dsp.fsk.FskReceiver with the carrier
channel as phase reference, fed in 65536-sample chunks. Prints per Eb/N0: packets decoded
with a good CRC and the right values, packets detected (a record within 0.5 ms of the true
start), the demodulator's BER over the 64 bits after the sync of the *detected* packets
(``BER det``), the end-to-end BER over every packet (``BER e2e``: an undetected packet
counts 32 errors, i.e. coin flips), noncoherent BFSK theory 0.5 exp(-Eb/2N0), and a
genie-aided per-bit detector (true timing, clock and CFO; energies of the two fundamental
sidebands added) computed here on the same captures; then the false packets seen.

``--harmonics 1,3`` decodes with the third harmonics as well (where they fit in the band);
``--carrier A`` sets the carrier amplitude (default 0.3 = 30x the tags'; ~0.003-0.005 makes
the carrier reference weak: the receiver then decodes noncoherently below 5 dB reference SNR).

    python benchmarks/fsk_ber.py [--quick] [--packets N] [--harmonics 1,3] [--carrier 0.3]
"""

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from dsp.carrier import acquire_carrier  # noqa: E402
from dsp.fsk import FskConfig, FskReceiver, fsk_v1_format  # noqa: E402
from drivers.simulator.fsk_capture import FskScene, FskTagSim, synthesize  # noqa: E402


def genie_bits(x, rate, p, cfo, bit_rate=1000.0):
    """Per-bit decisions with known timing/clock/CFO: |corr at +F|^2 + |corr at -F|^2 per tone
    (vectorized over the bits: one correlation matrix per line)."""
    eps = p["clock_error"]
    T = 1.0 / (bit_rate * (1 + eps))
    edges = np.ceil((p["start_s"] + np.arange(97) * T) * rate).astype(np.int64)
    n = int(np.max(np.diff(edges)))
    idx = edges[:-1, None] + np.arange(n)[None, :]
    valid = idx < edges[1:, None]
    idx = np.minimum(idx, len(x) - 1)
    t = idx / rate
    seg = np.where(valid, x[idx], 0)
    e = []
    for f in (p["f0_hz"], p["f1_hz"]):
        f = f * (1 + eps)
        e.append(sum(np.abs(np.sum(seg * np.exp(-2j * np.pi * (cfo + s * f) * t), axis=1)) ** 2 for s in (1, -1)))
    return (e[1] > e[0]).astype(np.uint8)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--packets", type=int, default=None, help="packets per Eb/N0 point (multiple of 4)")
    ap.add_argument("--rate", type=float, default=1e6)
    ap.add_argument("--harmonics", default="1",
                    help="odd harmonic orders the receiver decodes with, e.g. 1,3 (default 1: fundamentals)")
    ap.add_argument("--carrier", type=float, default=0.3,
                    help="carrier amplitude (the tags' is 0.01): below ~0.01 the carrier reference is weak")
    a = ap.parse_args()
    harm = tuple(sorted({1} | {int(h) for h in a.harmonics.split(",") if h.strip()}))
    ebn0s = [10, 12, 14] if a.quick else [8, 10, 11, 12, 13, 14]
    npk = a.packets or (40 if a.quick else 200)
    rng = np.random.default_rng(1)
    fmt = fsk_v1_format()
    false = decoded = 0
    print(f"fsk-v1 at {a.rate:g} S/s, CFO uniform +-200 kHz, drift 30 Hz/s, clock error uniform +-2 %, "
          f"{npk} packets/point, harmonics {harm}, carrier/tag amplitude {a.carrier / 0.01:g}")
    print(f"{'Eb/N0':>6} {'pkts ok':>8} {'detected':>8} {'BER det':>10} {'BER e2e':>10} {'theory':>10} "
          f"{'genie pkts':>10} {'genie BER':>10} {'bits':>7} {'x RT':>6}")
    for eb in ebn0s:
        ok = errs = tot = gok = gerr = det = derr = 0
        t_proc = t_cap = 0.0
        for k in range(0, npk, 4):
            cfo = float(rng.uniform(-200e3, 200e3))
            tags = [FskTagSim(10 + j, amplitude=0.01, phase=float(rng.uniform(0, 6.28)),
                              clock_error=float(rng.uniform(-0.02, 0.02)), sensor=int(rng.integers(0, 4096)),
                              vref=int(rng.integers(1500, 1750)))
                    for j in range(4)]
            sched = [(j, 0.1 + 0.25 * j) for j in range(4)]
            scene = FskScene(rate=a.rate, duration_s=1.15, tags=tags, cfo_hz=cfo, drift_hz_per_s=30.0,
                             ebn0_db=float(eb), schedule=sched, carrier=a.carrier)
            x, truth = synthesize(scene, rng)
            t0 = time.process_time()
            est = acquire_carrier(x[:65536], a.rate)
            rx = FskReceiver(a.rate, [(FskConfig(harmonics=harm), fmt)], carrier_hz=est.freq_hz if est.ok else 0.0)
            res = []
            for i in range(0, len(x), 65536):
                res += rx.process(x[i:i + 65536])
            res += rx.flush()
            t_proc += time.process_time() - t0
            t_cap += len(x) / a.rate
            wants = []
            for p in truth["packets"]:
                vals = {"tag_id": p["tag_id"], "seq": p["seq"], "sensor": p["sensor"], "vref": p["vref"]}
                want = fmt.encode(vals)
                wants.append(vals)
                hit = [r for r in res if abs(r.sample - p["sample"]) < 500]
                tot += 64
                if hit:
                    e = int(np.sum(hit[0].bits[32:] != want[32:]))
                    errs += e
                    derr += e
                    det += 1
                    ok += bool(hit[0].crc_ok and hit[0].values == vals and not hit[0].collided)
                else:
                    errs += 32
                g = genie_bits(x, a.rate, p, p["cfo_hz"])
                gerr += int(np.sum(g[32:] != want[32:]))
                gok += bool(np.array_equal(g, want))
            for r in res:
                if r.crc_ok and not r.collided:
                    decoded += 1
                    false += r.values not in wants
        n = len(range(0, npk, 4)) * 4
        th = 0.5 * np.exp(-10 ** (eb / 10) / 2)
        print(f"{eb:>6} {ok / n:>8.1%} {det / n:>8.1%} {derr / max(64 * det, 1):>10.2e} {errs / tot:>10.2e} "
              f"{th:>10.2e} {gok / n:>10.1%} {gerr / tot:>10.2e} {tot:>7} {t_cap / t_proc:>6.1f}")
    print(f"false packets (CRC good, not flagged, values not transmitted): {false} of {decoded} reads")
    print("BER det: bit errors / bits of the detected packets; BER e2e: undetected packets count 32 errors each; "
          "BER 0 means no error in the bits counted; x RT = capture s / receiver CPU s (acquisition included), "
          "measured on a shared, loaded 2-core machine: indicative only")


if __name__ == "__main__":
    main()
