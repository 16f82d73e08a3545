"""Analog tags: capacitance and value RMSE over a sweep of sensor values (full receiver).

    python benchmarks/analog_sweep.py [--duration 2] [--rate 500e3] [--geometry monostatic]

For each sensor capacitance of the sweep, one analog-555 tag (R2 100 kOhm, Cp 47 pF,
Cs 150 pF) is simulated (``drivers.simulator.analog_capture``: band-limited square wave with
its harmonics, tag clock jitter, carrier, AWGN; bistatic adds CFO and drift) and decoded by
``AnalogSensorBlock`` with a deployment band centred on that tag (0.5 s windows). Printed per
sweep point: frequency, frequency RMSE (against the truth without clock jitter), capacitance
RMSE (pF and %), and the RMSE of a calibrated value (%VWC = 0.25 C - 10, a demo calibration).
"""

import argparse
import os
import sys
from dataclasses import replace
from fractions import Fraction

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from drivers.simulator.analog_capture import AnalogScene, AnalogTagSim, generate, truth  # noqa: E402
from sdr_reader.runtime import Chunk, Collector, Flowgraph, Source  # noqa: E402
from sdr_reader.sensors.analog_block import AnalogSensorBlock  # noqa: E402
from sdr_reader.sensors.analog_profile import ANALOG_555  # noqa: E402
from sdr_reader.sensors.deployment import parse_deployment  # noqa: E402
from sdr_reader.timebase import TimeAnchor  # noqa: E402


class SceneSource(Source):
    def __init__(self, scene):
        self.scene, self.rate = scene, Fraction(repr(float(scene.rate)))

    def chunks(self):
        a = TimeAnchor(0, self.rate)
        i = 0
        for blk in generate(self.scene, block=1 << 16):
            yield Chunk(blk, i, a)
            i += len(blk)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--rate", type=float, default=500e3)
    ap.add_argument("--geometry", choices=("monostatic", "bistatic"), default="monostatic")
    ap.add_argument("--line-dbfs", type=float, default=-70.0)
    ap.add_argument("--noise-dbfs", type=float, default=-40.0)
    ap.add_argument("--jitter", type=float, default=0.02, help="tag clock linewidth, Hz")
    ap.add_argument("--seeds", type=int, default=2, help="captures per sweep point")
    ap.add_argument("--carrier-linewidth", type=float, default=0.0, help="carrier phase-noise linewidth, Hz")
    ap.add_argument("--quick", action="store_true", help="a short run (make bench)")
    a = ap.parse_args()
    if a.quick:
        a.duration, a.seeds = 1.0, 1
    sweep = (5.5, 10, 22, 47, 100, 150, 220, 330, 455)
    print(f"{a.geometry}, {a.rate:g} S/s, {a.duration:g} s per capture x {a.seeds}, line {a.line_dbfs} dBFS, "
          f"noise {a.noise_dbfs} dBFS/sample, jitter {a.jitter} Hz, carrier linewidth {a.carrier_linewidth} Hz")
    print(f"{'C pF':>7}{'F Hz':>11}{'windows':>8}{'F RMSE Hz':>11}{'C RMSE pF':>11}{'C RMSE %':>9}"
          f"{'value RMSE':>11}{'SNR dB':>8}")
    for c in sweep:
        ef, ec, ev, snr, nwin = [], [], [], [], 0
        for seed in range(a.seeds):
            tag = AnalogTagSim("t", c, line_dbfs=a.line_dbfs, jitter_hz=a.jitter)
            sc = AnalogScene([tag], rate=a.rate, duration_s=a.duration, geometry=a.geometry, cfo_hz=23456.7,
                             drift_hz_per_s=20.0, noise_dbfs=a.noise_dbfs, seed=100 + seed,
                             carrier_linewidth_hz=a.carrier_linewidth)
            tr = truth(sc)
            f0 = tr["tags"][0]["windows"][0]["frequency_hz"]
            dep = parse_deployment({"tag": [{"id": "t", "protocol": "analog", "center_hz": round(f0),
                                             "calibration": {"coefficients": [-10.0, 0.25], "input": "capacitance",
                                                             "unit": "%VWC"}}]})
            blk = AnalogSensorBlock(dep.tags, replace(ANALOG_555, harmonics=(1, 3)), "auto")
            col = Collector()
            fg = Flowgraph(SceneSource(sc))
            fg.connect(fg.SOURCE, blk)
            fg.connect(blk, col)
            fg.run()
            for r in col.items:
                if r.TYPE != "sensor" or not r.field("detected"):
                    continue
                w = tr["tags"][0]["windows"][r.seq]
                ef.append(r.field("frequency_hz") - w["frequency_hz"])
                ec.append(r.field("capacitance_pf") - w["capacitance_pf"])
                ev.append(r.value - (0.25 * w["capacitance_pf"] - 10.0))
                snr.append(r.snr_db)
                nwin += 1
        rms = lambda e: float(np.sqrt(np.mean(np.square(e)))) if e else float("nan")  # noqa: E731
        print(f"{c:>7.1f}{f0:>11.1f}{nwin:>8}{rms(ef):>11.3f}{rms(ec):>11.4f}{100 * rms(ec) / c:>9.3f}"
              f"{rms(ev):>11.5f}{np.median(snr) if snr else float('nan'):>8.1f}")


if __name__ == "__main__":
    main()
