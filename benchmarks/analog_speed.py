"""Analog receiver speed and memory: real-time factor at 1 MS/s on one core, memory vs length.

    python benchmarks/analog_speed.py [--rate 1e6] [--tags 3] [--seconds 10 40] [--ml]

A few seconds of a simulated capture (3 analog tags, monostatic and bistatic) are generated
once and replayed in 65536-sample chunks with advancing absolute indices (so the timing is
the receiver's alone, not the simulator's) through ``AnalogSensorBlock``. Printed: processed
seconds, wall time, real-time factor (target >= 50x), and the peak of Python-traced memory
(tracemalloc) during the run for two capture lengths: flat memory means equal peaks.
The real-time factor is given on wall time and on this process's CPU time (one thread, so
CPU time is the one-core cost; on a shared, loaded machine the wall figure is lower).
"steady x RT" is the marginal CPU real-time factor between the two lengths,
(s2 - s1) / (cpu2 - cpu1): the per-window cost without the one-off carrier acquisition at
the start of each run (about 50 ms of CPU for the 2^18-point search), which the short run
carries over fewer windows. CPU figures on a shared machine vary by +-20 % run to run.
"""

import argparse
import os
import sys
import time
import tracemalloc
from fractions import Fraction

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from drivers.simulator.analog_capture import AnalogScene, AnalogTagSim, generate, r2_for_center  # noqa: E402
from sdr_reader.runtime import Chunk, Flowgraph, FunctionSink, Messages, Source  # noqa: E402
from sdr_reader.sensors.analog_block import AnalogSensorBlock  # noqa: E402
from sdr_reader.sensors.deployment import parse_deployment  # noqa: E402
from sdr_reader.timebase import TimeAnchor  # noqa: E402


class Replay(Source):
    """Replays ``x`` for ``seconds`` in chunks, indices continuing across repeats."""

    def __init__(self, x, rate, seconds, chunk=65536):
        self.x, self.rate, self.chunk = x, Fraction(repr(float(rate))), chunk
        self.total = int(seconds * rate)

    def chunks(self):
        a = TimeAnchor(0, self.rate)
        i = 0
        n = len(self.x)
        while i < self.total:
            off = i % n
            m = min(self.chunk, n - off, self.total - i)
            yield Chunk(self.x[off:off + m], i, a)
            i += m


def run(x, rate, tags, geometry, seconds, trace=False, ml=False):
    dep = parse_deployment({"tag": tags})
    blk = AnalogSensorBlock(dep.tags, geometry=geometry, ml_refine=ml)
    count = [0]
    fg = Flowgraph(Replay(x, rate, seconds))
    fg.connect(fg.SOURCE, blk)
    fg.connect(blk, FunctionSink(lambda r: count.__setitem__(0, count[0] + 1), Messages(object)))
    if trace:
        tracemalloc.start()
    t0, c0 = time.perf_counter(), time.process_time()
    fg.run()
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    peak = 0
    if trace:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return dt, cpu, peak, count[0]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1e6)
    ap.add_argument("--tags", type=int, default=3)
    ap.add_argument("--seconds", type=float, nargs=2, default=(10.0, 40.0))
    ap.add_argument("--ml", action="store_true", help="the ML line fit (ml_refine=True) instead of Candan's interpolation")
    ap.add_argument("--quick", action="store_true", help="a short run (make bench)")
    a = ap.parse_args()
    if a.quick:
        a.seconds = (2.0, 8.0)
    rate = a.rate
    print(f"{a.tags} analog tags at {rate:g} S/s, 0.5 s windows, chunks of 65536; one thread; "
          f"line refinement: {'ML (9 bins)' if a.ml else 'Candan'}")
    print(f"{'geometry':<11}{'seconds':>8}{'wall s':>8}{'CPU s':>8}{'x RT wall':>10}{'x RT CPU':>10}"
          f"{'records':>8}{'peak MB (traced)':>18}{'steady x RT':>13}")
    for geometry in ("monostatic", "bistatic"):
        sims, tags = [], []
        for i in range(a.tags):
            fc = 60e3 + 10e3 * i
            r2 = float(r2_for_center(fc, 100.0))
            sims.append(AnalogTagSim(f"t{i}", 100.0, r2_ohm=r2, line_dbfs=-62 - i))
            tags.append({"id": f"t{i}", "protocol": "analog", "center_hz": fc, "r2_ohm": r2})
        sc = AnalogScene(sims, rate=rate, duration_s=4.0, geometry=geometry, cfo_hz=-61234.0, drift_hz_per_s=15.0)
        x = np.concatenate(list(generate(sc)))
        geo = "monostatic" if geometry == "monostatic" else "auto"
        ml = a.ml
        run(x, rate, tags, geo, 1.0, ml=ml)  # warm-up (FFT plans)
        prev = None
        for secs in a.seconds:
            dt, cpu, _, n = run(x, rate, tags, geo, secs, ml=ml)
            _, _, peak, _ = run(x, rate, tags, geo, secs, trace=True, ml=ml)
            steady = ""
            if prev is not None and secs > prev[0] and cpu > prev[1]:
                steady = f"{(secs - prev[0]) / (cpu - prev[1]):.1f}"
            prev = (secs, cpu)
            print(f"{geometry:<11}{secs:>8.0f}{dt:>8.2f}{cpu:>8.2f}{secs / dt:>10.1f}{secs / cpu:>10.1f}"
                  f"{n:>8}{peak / 1e6:>18.1f}{steady:>13}")


if __name__ == "__main__":
    main()
