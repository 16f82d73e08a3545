"""Analog tags: subcarrier frequency error versus SNR, beside the Cramer-Rao bound.

    python benchmarks/analog_frequency.py [--trials 200] [--rate 250e3] [--window 0.1]

Table 1 (pure complex tone): the interpolated FFT (Candan) and its ML refinement against the
single-tone CRB. Table 2 (the receiver's estimator, ``dsp.tone.estimate_subcarrier``): a
square-wave 555 tag (lines at +-F, +-3F, +-5F ...) on a carrier, monostatic (carrier at DC)
and bistatic (carrier at an offset found by ``find_carrier`` and shifted to DC with the
``dsp.carrier`` NCO, as the receiver does); the CRB is for F from the pairs each trial used
(``crb_subcarrier_hz``), RMS over the trials; "used" lists the pairs used in any trial.
Both line refinements of the receiver are shown on the same trials: Candan's interpolation
and the ML fit on the 9 bins around each line (``ml=True``, the block's default). SNR is given per sample for one fundamental line
and as the line's SNR in one FFT bin of the window (per-sample + 10 log10 N).
Target (issue 5): RMSE within 2x the CRB.
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from dsp.carrier import shift_frequency  # noqa: E402
from dsp.tone import (crb_subcarrier_hz, crb_tone_hz, estimate_subcarrier, estimate_tone, find_carrier,  # noqa: E402
                      refine_tone_ml, spectrum)


def noise(rng, n, sigma):
    return sigma * (rng.standard_normal(n) + 1j * rng.standard_normal(n)) / np.sqrt(2)


def pure_tone(args, rng):
    n = int(args.window * args.rate)
    t = np.arange(n) / args.rate
    print(f"Pure tone, N = {n} ({args.window:g} s at {args.rate:g} S/s), {args.trials} trials per row")
    print(f"{'SNR/sample dB':>14}{'bin SNR dB':>11}{'CRB Hz':>11}{'Candan Hz':>11}{'x CRB':>7}{'ML Hz':>11}{'x CRB':>7}")
    for snr_db in (-30, -25, -20, -15, -10, 0):
        sig = 10 ** (-snr_db / 20)
        ec, em = [], []
        for _ in range(args.trials):
            f = 20e3 + rng.uniform(0, 50)
            x = np.exp(1j * (2 * np.pi * f * t + rng.uniform(0, 6.3))) + noise(rng, n, sig)
            fc = estimate_tone(x, args.rate, f - 500, f + 500)
            ec.append(fc - f)
            em.append(refine_tone_ml(x, args.rate, fc) - f)
        crb = crb_tone_hz(10 ** (snr_db / 10), n, args.rate)
        rc, rm = np.sqrt(np.mean(np.square(ec))), np.sqrt(np.mean(np.square(em)))
        print(f"{snr_db:>14.0f}{snr_db + 10 * np.log10(n):>11.1f}{crb:>11.4f}{rc:>11.4f}{rc / crb:>7.2f}{rm:>11.4f}{rm / crb:>7.2f}")


def square_tag(args, rng):
    n = int(args.window * args.rate)
    t = np.arange(n) / args.rate
    print()
    print(f"Square-wave tag on a carrier (carrier -6 dBFS), estimate_subcarrier, harmonics (1, 3), N = {n}")
    print(f"{'geometry':>10}{'SNR/sample dB':>14}{'bin SNR dB':>11}{'used':>7}{'CRB Hz':>11}{'Candan Hz':>11}{'x CRB':>7}"
          f"{'ML Hz':>11}{'x CRB':>7}{'miss %':>8}")
    for geometry, cfo in (("mono", 0.0), ("bi", -11234.5)):
        for snr_db in (-35, -30, -25, -20, -15, -10):
            b = 0.01                       # modulation: fundamental line amplitude 2b/pi
            line = 2 * b / np.pi
            sig = line * 10 ** (-snr_db / 20)
            errs, errs_ml, used, miss, crb2 = [], [], None, 0, []
            for _ in range(args.trials):
                F = 30e3 + rng.uniform(0, 500)
                ph = 2 * np.pi * F * t + rng.uniform(0, 6.3)
                s = sum(4 / (np.pi * k) * np.sin(k * ph) for k in (1, 3, 5) if abs(cfo) + k * F < 0.45 * args.rate)
                x = np.exp(2j * np.pi * cfo * t) * (0.5 + b * np.exp(0.7j) * s) + noise(rng, n, sig)
                x = x.astype(np.complex64)
                if cfo:  # as the receiver does: find the carrier, shift it to DC with the NCO
                    c = find_carrier(spectrum(x), args.rate, 100e3).offset_hz
                    x = shift_frequency(x, args.rate, c)
                X = spectrum(x)
                lo_edge = F - 750 - rng.uniform(0, 500)
                e = estimate_subcarrier(X, args.rate, 0.0, lo_edge, F + 1250, harmonics=(1, 3))
                e_ml = estimate_subcarrier(X, args.rate, 0.0, lo_edge, F + 1250, harmonics=(1, 3), ml=True)
                if not e.detected:
                    miss += 1
                    continue
                errs.append(e.frequency_hz - F)
                errs_ml.append(e_ml.frequency_hz - F)
                used = tuple(sorted(set(used or ()) | set(e.harmonics_used)))
                crb2.append(crb_subcarrier_hz(10 ** (snr_db / 10), n, args.rate, e.harmonics_used) ** 2)
            # CRB for the pairs each trial used, as an RMS over the trials
            crb = float(np.sqrt(np.mean(crb2))) if crb2 else crb_subcarrier_hz(10 ** (snr_db / 10), n, args.rate)
            r = np.sqrt(np.mean(np.square(errs))) if errs else float("nan")
            rm = np.sqrt(np.mean(np.square(errs_ml))) if errs_ml else float("nan")
            print(f"{geometry:>10}{snr_db:>14.0f}{snr_db + 10 * np.log10(n):>11.1f}{str(used):>7}{crb:>11.4f}"
                  f"{r:>11.4f}{r / crb:>7.2f}{rm:>11.4f}{rm / crb:>7.2f}{100.0 * miss / args.trials:>8.1f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--rate", type=float, default=250e3)
    ap.add_argument("--window", type=float, default=0.1, help="estimate window, s")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="a short run (make bench)")
    args = ap.parse_args()
    if args.quick:
        args.trials = 40
    rng = np.random.default_rng(args.seed)
    pure_tone(args, rng)
    square_tag(args, rng)


if __name__ == "__main__":
    main()
