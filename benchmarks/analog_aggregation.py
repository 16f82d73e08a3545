"""Analog tags: aggregating per-window estimates -- mean vs the group's histogram+SG vs robust mean.

    python benchmarks/analog_aggregation.py [--trials 2000] [--windows 40]

Per-window frequency estimates of one tag over an aggregation period (``--windows`` windows
of 0.5 s) are drawn as truth + Gaussian error of ``--sigma`` Hz (the estimator's per-window
RMSE at moderate SNR), plus, in the contaminated scenarios, outliers: windows in which an
interferer or a fade made the estimator lock onto a wrong peak anywhere in the tag's
+-1250 Hz band (uniform), and a slow sensor drift. Printed: RMSE of each aggregate against
the true mean frequency over the period, in Hz, and relative to the ideal (the mean of the
clean windows only, known to an oracle).
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from dsp.aggregate import densest_histogram_sg, robust_mean  # noqa: E402

SCENARIOS = (
    ("clean", 0.00, 0.0),
    ("5 % outliers", 0.05, 0.0),
    ("15 % outliers", 0.15, 0.0),
    ("30 % outliers", 0.30, 0.0),
    ("50 % outliers", 0.50, 0.0),
    ("15 % outl. + drift", 0.15, 2.0),   # drift: Hz over the period
)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=2000)
    ap.add_argument("--windows", type=int, default=40)
    ap.add_argument("--sigma", type=float, default=0.3, help="per-window estimator error, Hz")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="a short run (make bench)")
    a = ap.parse_args()
    if a.quick:
        a.trials = 200
    rng = np.random.default_rng(a.seed)
    print(f"{a.windows} windows per aggregate, per-window error {a.sigma} Hz, {a.trials} trials")
    print(f"{'scenario':<20}{'mean Hz':>10}{'hist+SG Hz':>12}{'robust Hz':>11}{'oracle Hz':>11}"
          f"{'hist/orc':>9}{'robust/orc':>11}")
    for name, frac, drift in SCENARIOS:
        e_mean, e_hist, e_rob, e_orc = [], [], [], []
        for _ in range(a.trials):
            f = drift * (np.arange(a.windows) / a.windows - 0.5)       # truth, mean 0
            est = f + a.sigma * rng.standard_normal(a.windows)
            bad = rng.random(a.windows) < frac
            est[bad] = rng.uniform(-1250, 1250, bad.sum())
            e_mean.append(np.mean(est))
            e_hist.append(densest_histogram_sg(est).value)
            e_rob.append(robust_mean(est).value)
            e_orc.append(np.mean(est[~bad]) if (~bad).any() else np.nan)
        r = [float(np.sqrt(np.nanmean(np.square(e)))) for e in (e_mean, e_hist, e_rob, e_orc)]
        print(f"{name:<20}{r[0]:>10.3f}{r[1]:>12.3f}{r[2]:>11.3f}{r[3]:>11.3f}{r[1] / r[3]:>9.2f}{r[2] / r[3]:>11.2f}")


if __name__ == "__main__":
    main()
