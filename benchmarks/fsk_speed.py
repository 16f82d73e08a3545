"""FSK receiver speed and memory: ``sdr-reader process --protocol fsk`` on 1 MS/s captures.

Writes a bistatic two-tag capture (ci16 SigMF, CFO 61 kHz drifting 30 Hz/s, clock errors,
Eb/N0 16 dB) of ``--short`` seconds and one ``--factor`` times longer (the same samples
repeated), then runs the whole CLI pipeline (capture reader, FSK block, JSONL sink) on each
in a *fresh* subprocess with single-threaded BLAS, and prints CPU seconds, real-time factor
(capture seconds / CPU seconds, Python start-up excluded, imports included) and peak RSS, then the
marginal rate from the difference of the two runs. Flat memory: the two peaks should agree.

    python benchmarks/fsk_speed.py [--short 8] [--factor 4] [--repeat 3]

CPU time (not wall time) is reported because the machine may be shared; still indicative.
Peak RSS is the child's ``VmHWM`` (/proc/self/status): ``ru_maxrss`` is not usable here,
since Linux carries the parent's high-water mark across fork+exec (the parent holds the
synthesized capture, which made earlier runs report a ~420 MB "baseline").
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)

CHILD = r"""
import os, sys, time, json
t0 = time.process_time()
sys.path.insert(0, {root!r})
from sdr_reader.cli import main
rc = main(["process", {meta!r}, "--protocol", "fsk", "--out", {out!r}, "--quiet"])
cpu = time.process_time() - t0
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")][0].split()[1]
print(json.dumps({{"rc": rc, "cpu": cpu, "rss_mb": int(hwm) / 1024}}))
"""


def make_capture(base: str, seconds: float, repeat: int, rng) -> int:
    from drivers.sigmf import write_sigmf
    from drivers.simulator.fsk_capture import FskScene, FskTagSim, synthesize

    tags = [FskTagSim(101, amplitude=0.01, phase=0.4, clock_error=0.013, sensor=700),
            FskTagSim(102, amplitude=0.015, phase=2.0, clock_error=-0.017, sensor=1200)]
    scene = FskScene(rate=1e6, duration_s=seconds, tags=tags, cfo_hz=61e3, drift_hz_per_s=30.0, ebn0_db=16.0)
    x, truth = synthesize(scene, rng)
    _, data = write_sigmf(base, x, 1e6, center_freq=868e6, datatype="ci16_le")
    if repeat > 1:
        raw = open(data, "rb").read()
        with open(data, "ab") as f:
            for _ in range(repeat - 1):
                f.write(raw)
    return len(truth["packets"]) * repeat


def run_child(meta: str, out: str) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    code = CHILD.format(root=ROOT, meta=meta, out=out)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--short", type=float, default=8.0, help="seconds of the short capture")
    ap.add_argument("--factor", type=int, default=4, help="the long capture is this many times longer")
    ap.add_argument("--repeat", type=int, default=1,
                    help="run each capture this many times (interleaved) and keep the least CPU time: "
                         "on a shared machine the minimum is the least disturbed figure")
    ap.add_argument("--quick", action="store_true", help="a short run (make bench)")
    a = ap.parse_args()
    if a.quick:
        a.short, a.factor = 2.0, 3
    rng = np.random.default_rng(3)
    with tempfile.TemporaryDirectory() as d:
        print(f"sdr-reader process --protocol fsk, 1 MS/s ci16, 2 tags, bistatic CFO 61 kHz")
        print(f"{'seconds':>8} {'packets':>8} {'reads':>6} {'CPU s':>7} {'x RT':>6} {'peak RSS MB':>12}")
        rows = []
        caps = []
        for reps in (1, a.factor):
            base = os.path.join(d, f"c{reps}")
            caps.append((reps, base, make_capture(base, a.short, reps, rng)))
        best = {}
        for _ in range(max(1, a.repeat)):
            for reps, base, _n in caps:
                r = run_child(base + ".sigmf-meta", os.path.join(d, f"r{reps}.jsonl"))
                if reps not in best or r["cpu"] < best[reps]["cpu"]:
                    best[reps] = r
        for reps, base, npk in caps:
            r = best[reps]
            recs = [json.loads(l) for l in open(os.path.join(d, f"r{reps}.jsonl"))]
            good = sum(1 for x in recs if x.get("type") == "sensor" and x.get("crc_ok") and not x.get("collided"))
            secs = a.short * reps
            rows.append((secs, r["cpu"]))
            print(f"{secs:>8.0f} {npk:>8} {good:>6} {r['cpu']:>7.2f} {secs / r['cpu']:>6.1f} {r['rss_mb']:>12.1f}")
        (s1, c1), (s2, c2) = rows
        print(f"marginal (start-up and imports excluded): {(s2 - s1) / max(c2 - c1, 1e-9):.1f} x real time")
    print("CPU time on a shared 2-core machine under load: indicative only")


if __name__ == "__main__":
    main()
