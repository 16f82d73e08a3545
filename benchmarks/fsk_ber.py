"""FSK (fsk-v1) packet success and BER vs Eb/N0, CFO unknown in +-200 kHz, clock error +-2 %.

Prints, per Eb/N0 (Eb from the tag's total modulation power): packets decoded with a good
CRC, BER over the 64 data bits of every packet (undetected packets count their bits as 50 %
wrong), noncoherent BFSK theory 0.5 exp(-Eb/2N0), and a genie-aided per-bit detector (true
timing, clock and CFO; energies of the two fundamental sidebands added) computed here.

    python benchmarks/fsk_ber.py [--quick]
"""

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from dsp.carrier import CarrierTracker  # noqa: E402
from dsp.fsk import FskConfig, FskReceiver, fsk_v1_format  # noqa: E402
from drivers.simulator.fsk_capture import FskScene, FskTagSim, synthesize  # noqa: E402


def genie_bits(x, rate, p, cfo, bit_rate=1000.0):
    """Per-bit decisions with known timing/clock/CFO: |corr at +F|^2 + |corr at -F|^2 per tone."""
    eps = p["clock_error"]
    T = 1.0 / (bit_rate * (1 + eps))
    n0 = p["sample"]
    out = []
    for i in range(96):
        a = int(np.ceil((p["start_s"] + i * T) * rate))
        b = int(np.ceil((p["start_s"] + (i + 1) * T) * rate))
        t = np.arange(a, b) / rate
        seg = x[a:b]
        e = []
        for f in (p["f0_hz"], p["f1_hz"]):
            f = f * (1 + eps)
            e.append(sum(abs(np.sum(seg * np.exp(-2j * np.pi * (cfo + s * f) * t))) ** 2 for s in (1, -1)))
        out.append(int(e[1] > e[0]))
    return np.array(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rate", type=float, default=1e6)
    a = ap.parse_args()
    ebn0s = [10, 12, 14] if a.quick else [8, 10, 11, 12, 13, 14]
    npk = 12 if a.quick else 60
    rng = np.random.default_rng(1)
    fmt = fsk_v1_format()
    print(f"fsk-v1 at {a.rate:g} S/s, CFO uniform +-200 kHz, drift 30 Hz/s, clock error uniform +-2 %, {npk} packets/point")
    print(f"{'Eb/N0':>6} {'pkts ok':>8} {'BER':>10} {'theory':>10} {'genie pkts':>10} {'genie BER':>10} {'x RT':>6}")
    for eb in ebn0s:
        ok = errs = tot = gok = gerr = 0
        t_proc = t_cap = 0.0
        for k in range(0, npk, 4):
            cfo = float(rng.uniform(-200e3, 200e3))
            tags = [FskTagSim(10 + j, amplitude=0.01, phase=float(rng.uniform(0, 6.28)),
                              clock_error=float(rng.uniform(-0.02, 0.02)), sensor=int(rng.integers(0, 4096)))
                    for j in range(4)]
            sched = [(j, 0.1 + 0.25 * j) for j in range(4)]
            scene = FskScene(rate=a.rate, duration_s=1.15, tags=tags, cfo_hz=cfo, drift_hz_per_s=30.0,
                             ebn0_db=float(eb), schedule=sched)
            x, truth = synthesize(scene, rng)
            t0 = time.perf_counter()
            tr = CarrierTracker(a.rate)
            rx = FskReceiver(a.rate, [(FskConfig(), fmt)])
            res = []
            for i in range(0, len(x), 65536):
                res += rx.process(tr.process(x[i:i + 65536]))
            res += rx.process(tr.flush()) + rx.flush()
            t_proc += time.perf_counter() - t0
            t_cap += len(x) / a.rate
            for p in truth["packets"]:
                want = fmt.encode({"tag_id": p["tag_id"], "seq": p["seq"], "sensor": p["sensor"], "vref": p["vref"]})
                hit = [r for r in res if abs(r.sample - p["sample"]) < 500]
                tot += 64
                if hit:
                    errs += int(np.sum(hit[0].bits[32:] != want[32:]))
                    ok += bool(hit[0].crc_ok and hit[0].values["tag_id"] == p["tag_id"] and not hit[0].collided)
                else:
                    errs += 32
                g = genie_bits(x, a.rate, p, p["cfo_hz"])
                gerr += int(np.sum(g[32:] != want[32:]))
                gok += bool(np.array_equal(g, want))
        n = len(range(0, npk, 4)) * 4
        th = 0.5 * np.exp(-10 ** (eb / 10) / 2)
        print(f"{eb:>6} {ok / n:>8.1%} {errs / tot:>10.2e} {th:>10.2e} {gok / n:>10.1%} {gerr / tot:>10.2e} "
              f"{t_cap / t_proc:>6.1f}")
    print("speed (x RT) measured on a shared, loaded 2-core machine: indicative only")


if __name__ == "__main__":
    main()
