"""Per-read phase and RSSI accuracy of the Gen2 reply decoder against the Cramer-Rao bound.

Trials as in gen2_sensitivity.py (2 MS/s, BLF 40 kHz +-4 %, T1 250 us +-10 %, random channel
phase, residual DC of half the channel, nothing known in advance). For every decoded read
(valid frames only) the phase error arg(h_est / h) and the RSSI error (dBFS) are collected.
CRB on the phase variance: 1 / (2 N SNR), N = samples spanned by the frame (pilot, preamble,
data, dummy), SNR = |h|^2 / sigma^2 per sample. The channel estimate's error is circular, so the
relative error of |h| has the same bound, and the RSSI's (20 log10 |h|) standard deviation is
bounded by 20 / ln 10 times the phase bound ("RSSI CRB"): a 16-bit RN16 at 8 dB cannot be read
to better than about 0.5 dB by any unbiased estimator.

    python benchmarks/gen2_phase_rssi.py           # 200 reads per point
    python benchmarks/gen2_phase_rssi.py --quick   # 50
"""

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from dsp.gen2.reply import LinkParams  # noqa: E402
from drivers.simulator.gen2_capture import TagModel, reply_window  # noqa: E402

from benchmarks.gen2_windows import BLF, RATE, decode_all  # noqa: E402


#: dB of 20 log10 per unit relative amplitude error (20 / ln 10)
DB_PER_NEPER = 20.0 / np.log(10.0)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--trials", type=int, default=None)
    p.add_argument("--ebn0", default="8,10,14,20")
    p.add_argument("--encodings", default="FM0,M4")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--decoder", choices=("batch", "single"), default="batch",
                   help="batch: windows decoded together (dsp.gen2.batch, the reply block's path); "
                        "single: decode_reply per window")
    a = p.parse_args(argv)
    n = a.trials or (50 if a.quick else 200)
    rng = np.random.default_rng(a.seed)
    print(f"Gen2 phase / RSSI accuracy, {n} trials per point, 2 MS/s, BLF 40 kHz +-4 %, decoder {a.decoder}")
    print(f"{'enc':<4}{'frame':>6}{'Eb/N0':>6}{'reads':>6}{'phase std':>10}{'CRB std':>9}{'ratio':>7}"
          f"{'RSSI bias dB':>13}{'RSSI std dB':>12}{'RSSI CRB':>9}{'SNR est err dB':>15}")
    for enc in a.encodings.split(","):
        for kind in ("rn16", "epc"):
            for e in [float(v) for v in a.ebn0.split(",")]:
                errs, drs, dsnr, crbs = [], [], [], []
                xs, cases = [], []
                for _ in range(n):
                    if kind == "epc":
                        epc = "".join(format(int(v), "04X") for v in rng.integers(0, 1 << 16, 6))
                        bits = TagModel(epc=epc).epc_reply_bits()
                    else:
                        bits = rng.integers(0, 2, 16).astype(np.uint8)
                    blf = BLF * (1 + rng.uniform(-0.04, 0.04))
                    h = 0.01 * np.exp(1j * rng.uniform(0, 2 * np.pi))
                    x, truth = reply_window(RATE, enc, bits, h, e, blf, 250e-6 * (1 + rng.uniform(-0.1, 0.1)),
                                            rng, dc=0.5 * h)
                    xs.append(x)
                    cases.append((h, truth))
                rs = []
                for k in range(0, n, 25):
                    rs += decode_all(xs[k:k + 25], LinkParams(enc, False, BLF), kind, a.decoder)
                for r, (h, truth) in zip(rs, cases):
                    if not r.valid:
                        continue
                    errs.append(np.angle(r.h / h))
                    drs.append(r.rssi_dbfs - 10 * np.log10(abs(h) ** 2))
                    snr = abs(h) ** 2 / truth["sigma"] ** 2
                    dsnr.append(r.snr_db - 10 * np.log10(snr))
                    crbs.append(1.0 / (2 * truth["n_samples_reply"] * snr))
                if not errs:
                    print(f"{enc:<4}{kind:>6}{e:>6.0f}{0:>6}")
                    continue
                sd = float(np.std(errs))
                crb = float(np.sqrt(np.mean(crbs)))
                print(f"{enc:<4}{kind:>6}{e:>6.0f}{len(errs):>6}{sd:>10.4f}{crb:>9.4f}{sd / crb:>7.2f}"
                      f"{np.mean(drs):>13.3f}{np.std(drs):>12.3f}{DB_PER_NEPER * crb:>9.3f}{np.mean(dsnr):>15.2f}")
                sys.stdout.flush()


if __name__ == "__main__":
    main()
