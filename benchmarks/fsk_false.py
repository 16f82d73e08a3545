"""FSK (fsk-v1) false packets: noise-only windows and same-pair collisions.

A *false packet* is a record with a good CRC, not flagged ``collided``, whose values were
not transmitted. Two parts, each printing the counts of every stage (detections, decodes,
CRC checks passed, false packets):

1. ``--windows`` noise-only packet windows (one window = one packet length, 96 ms):
   the receiver's back end (dsp.fsk.FskReceiver: detection, header checks, decoding, CRC)
   fed with channel-rate signals that are exactly what its filter bank emits for a strong
   carrier (0.3 full scale, at the carrier channel) plus white input noise and no tag:
   complex Gaussian noise shaped by the bank's own channel response (|H| on every line
   channel), the carrier channel a constant plus that noise. Generating at the channel
   rate (31.25 kS/s instead of 1 MS/s) is what makes 1e5 windows (2.7 hours of signal) take
   minutes; the filter bank itself is linear and tested separately (tests/test_fsk.py).
   The noise level is the one of a tag at Eb/N0 = ``--ebn0`` dB with amplitude 0.01 (it
   does not matter to a detector normalized by a robust noise estimate).
2. ``--collisions`` captures at 1 MS/s through the whole product path (carrier acquisition
   + FskReceiver), each with two packets on the default pair overlapping by a random
   offset (0-95 bits), power ratio uniform in +-10 dB, clock errors in +-2 %, CFO in
   +-200 kHz, the weaker at ``--ebn0`` dB, then one clean packet of a third tag.
   Prints how many collisions had every record flagged (or CRC-failed), how many wrong
   values passed unflagged (must be 0), and the clean packets' success.

    python benchmarks/fsk_false.py [--windows 100000] [--collisions 300] [--ebn0 14] [--carrier 0.3]
"""

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from dsp.carrier import acquire_carrier  # noqa: E402
from dsp.fsk import FskConfig, FskReceiver, fsk_v1_format  # noqa: E402
from drivers.simulator import channel as ch  # noqa: E402
from drivers.simulator.fsk_capture import FskScene, FskTagSim, synthesize  # noqa: E402


def shaped_noise(n: int, sigma: float, resp: np.ndarray, rng) -> np.ndarray:
    """``n`` samples of complex Gaussian noise (per-sample std ``sigma`` at the input rate)
    after a channel of response ``resp`` (samples of |H| over the channel band, FFT order
    q = 0..M/2-1, -M/2..-1) -- by FFT shaping of one block."""
    M = len(resp)
    f = np.fft.fftfreq(n)                                    # cycles / channel sample
    q = np.fft.fftfreq(M)
    order = np.argsort(q)
    H = np.interp(f, q[order], np.abs(resp)[order])
    w = (rng.standard_normal(n) + 1j * rng.standard_normal(n)) * (sigma / math.sqrt(2))
    return np.fft.ifft(np.fft.fft(w) * H).astype(np.complex64)


def noise_windows(n_windows: int, ebn0_db: float, rng, block_windows: int = 2000, carrier: float = 0.3):
    fmt = fsk_v1_format()
    rx = FskReceiver(1e6, [(FskConfig(), fmt)], carrier_hz=0.0)
    D = rx.D
    # the bank keeps a tone's amplitude; white input noise of per-sample variance sigma^2
    # leaves it with variance sigma^2 mean(|H|^2) / D per channel sample
    resp = rx.chan._H.astype(np.float64) * D
    sigma = ch.noise_sigma(0.01 ** 2, 1e6 / 1000.0, ebn0_db) / math.sqrt(D)
    win = int(round(fmt.n_bits * rx.fc / 1000.0))
    nch = rx.chan.n_channels
    stats = dict(windows=0, detections=0, decodes=0, crc_ok=0, false=0, references={})
    t0 = time.process_time()
    done = 0
    while done < n_windows:
        k = min(block_windows, n_windows - done)
        n = k * win
        y = np.empty((nch, n), dtype=np.complex64)
        for c in range(nch):
            y[c] = shaped_noise(n, sigma, resp, rng)
        y[rx.carrier_chan] += np.complex64(carrier)
        final = done + k >= n_windows
        res = rx._consume(y, final=False)
        if final:
            res += rx._consume(np.zeros((nch, 0), dtype=np.complex64), final=True)
        for r in res:
            stats["detections"] += 1
            stats["crc_ok"] += bool(r.crc_ok)
            stats["false"] += bool(r.crc_ok and not r.collided)
            stats["references"][r.reference] = stats["references"].get(r.reference, 0) + 1
        done += k
    stats["windows"] = done
    stats["decodes"] = rx.decodes
    stats["cpu_s"] = time.process_time() - t0
    return stats


def collisions(n: int, ebn0_db: float, rng):
    fmt = fsk_v1_format()
    st = dict(collisions=0, all_flagged=0, some_flagged=0, wrong_unflagged=0, right_unflagged=0,
              records=0, clean_ok=0)
    for i in range(n):
        ratio_db = float(rng.uniform(-10, 10))
        a0 = 0.01
        a1 = a0 * 10 ** (ratio_db / 20)
        off_bits = float(rng.uniform(0, 95))
        tags = [FskTagSim(100 + 3 * i % 60000, amplitude=a0, phase=float(rng.uniform(0, 6.28)),
                          clock_error=float(rng.uniform(-0.02, 0.02)), sensor=int(rng.integers(0, 4096))),
                FskTagSim(101 + 3 * i % 60000, amplitude=a1, phase=float(rng.uniform(0, 6.28)),
                          clock_error=float(rng.uniform(-0.02, 0.02)), sensor=int(rng.integers(0, 4096))),
                FskTagSim(102 + 3 * i % 60000, amplitude=0.01, phase=float(rng.uniform(0, 6.28)),
                          clock_error=float(rng.uniform(-0.02, 0.02)), sensor=int(rng.integers(0, 4096)))]
        sched = [(0, 0.03), (1, 0.03 + off_bits / 1000.0), (2, 0.3)]
        cfo = float(rng.uniform(-200e3, 200e3))
        scene = FskScene(rate=1e6, duration_s=0.42, tags=tags, cfo_hz=cfo, drift_hz_per_s=30.0,
                         ebn0_db=float(ebn0_db), schedule=sched)
        x, truth = synthesize(scene, rng)
        est = acquire_carrier(x[:65536], 1e6)
        rx = FskReceiver(1e6, [(FskConfig(), fmt)], carrier_hz=est.freq_hz if est.ok else 0.0)
        res = []
        for j in range(0, len(x), 65536):
            res += rx.process(x[j:j + 65536])
        res += rx.flush()
        sent = [{"tag_id": p["tag_id"], "seq": p["seq"], "sensor": p["sensor"], "vref": p["vref"]}
                for p in truth["packets"]]
        clean_at = truth["packets"][2]["sample"]
        coll = [r for r in res if r.sample < clean_at - 50000]
        clean = [r for r in res if abs(r.sample - clean_at) < 500]
        st["collisions"] += 1
        st["records"] += len(coll)
        st["clean_ok"] += bool(clean and clean[0].crc_ok and not clean[0].collided and clean[0].values == sent[2])
        unfl = [r for r in coll if r.crc_ok and not r.collided]
        st["all_flagged"] += bool(coll) and not unfl
        st["some_flagged"] += any(r.collided for r in coll)
        st["wrong_unflagged"] += sum(r.values not in sent for r in unfl)
        st["right_unflagged"] += sum(r.values in sent for r in unfl)
        for r in res:   # anywhere in the capture
            if r.crc_ok and not r.collided and r.values not in sent and r not in unfl:
                st["wrong_unflagged"] += 1
    return st


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--windows", type=int, default=100000)
    ap.add_argument("--collisions", type=int, default=300)
    ap.add_argument("--ebn0", type=float, default=14.0)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--carrier", type=float, default=0.3,
                    help="carrier amplitude in the noise-only windows (0.3: strong; ~0.003: too weak for a "
                         "phase reference, exercising the noncoherent fallback)")
    ap.add_argument("--quick", action="store_true", help="a short run (make bench)")
    a = ap.parse_args()
    if a.quick:
        a.windows, a.collisions = 2000, 20
    rng = np.random.default_rng(a.seed)
    if a.windows:
        s = noise_windows(a.windows, a.ebn0, rng, carrier=a.carrier)
        print(f"noise-only windows (96 ms each, channel-rate back end, carrier {a.carrier:g}, no tag): {s['windows']}"
              f"  (carrier references of the records: {s['references'] or '-'})")
        print(f"  detector candidates decoded: {s['decodes']}, packet records: {s['detections']}, "
              f"CRC good: {s['crc_ok']}, false packets: {s['false']}  ({s['cpu_s']:.0f} CPU s)")
    if a.collisions:
        s = collisions(a.collisions, a.ebn0, rng)
        n = s["collisions"]
        print(f"same-pair collisions at 1 MS/s (offset 0-95 bits, power ratio +-10 dB, weaker at {a.ebn0:g} dB): {n}")
        print(f"  records from the colliding pair: {s['records']}; collisions with every record flagged or "
              f"CRC-failed: {s['all_flagged']} ({s['all_flagged'] / n:.1%}); with a record flagged: "
              f"{s['some_flagged']}")
        print(f"  unflagged CRC-good reads with a transmitted value: {s['right_unflagged']}; "
              f"FALSE (wrong value, CRC good, unflagged): {s['wrong_unflagged']}")
        print(f"  clean packet after each collision decoded: {s['clean_ok']} of {n}")


if __name__ == "__main__":
    main()
