"""EPC success rate versus Eb/N0 for the Gen2 reply decoder, beside genie-aided detectors.

Each trial: a PC + 96-bit EPC + CRC-16 reply (FM0 or Miller-4, TRext=0) at 2 MS/s, nominal
BLF 40 kHz, the tag's BLF off by a uniform +-4 %, T1 uniform over 250 us +-10 %, a random
channel phase, a residual DC of half the channel, AWGN by Eb/N0 on the backscatter. The
decoder is told only the Query's link (encoding, TRext, nominal BLF) and gets the window from
the command's end: "nothing known in advance" (it searches BLF over +-22 % and T1's range).

Genie detectors are told the true start, BLF and h: the Viterbi (trellis) one and the
symbol-by-symbol one (each bit alone), on the same windows. Success = every bit right
(ours additionally: reported valid, CRC passed).

    python benchmarks/gen2_sensitivity.py            # 200 trials per point (a few minutes)
    python benchmarks/gen2_sensitivity.py --quick    # 40 trials per point
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dsp.gen2 import tag_encoding as te                      # noqa: E402
from dsp.gen2.reply import LinkParams, Primitive  # noqa: E402
from dsp.gen2.viterbi import sbs_decode, viterbi_decode       # noqa: E402
from drivers.simulator.gen2_capture import TagModel, reply_window  # noqa: E402

from benchmarks.gen2_windows import BLF, RATE, decode_all  # noqa: E402


#: windows decoded together per batch (about one 65536-sample chunk of replies)
BATCH = 25


def genie(x, enc, bits, start, blf, h, dc):
    """(viterbi ok, symbol-by-symbol ok) with the true reply start (samples), BLF, h and DC."""
    m = te.miller_m(enc)
    q = te.half_symbol_pattern(enc)
    kt = 12 * m + len(te.pilot_levels(enc, False)) * m
    ell = RATE / (2 * blf)
    z = Primitive(x, 1).chip_integrals(start, ell, kt, 2 * m * (len(bits) + 1))
    y = (((z - ell * dc).reshape(-1, m) * q).sum(1) * np.conj(h)).real
    b, _, _ = viterbi_decode(y[0::2], y[1::2], enc)
    s = sbs_decode(y[0::2], y[1::2], enc)
    return bool(np.array_equal(b[:-1], bits)), bool(np.array_equal(s[:-1], bits))


def run_point(enc, ebn0, n, rng, decoder="batch"):
    ok = gv = gs = det = 0
    link = LinkParams(enc, False, BLF)
    xs, cases = [], []
    for _ in range(n):
        epc = "".join(format(int(v), "04X") for v in rng.integers(0, 1 << 16, 6))
        bits = TagModel(epc=epc).epc_reply_bits()
        blf = BLF * (1 + rng.uniform(-0.04, 0.04))
        t1 = 250e-6 * (1 + rng.uniform(-0.1, 0.1))
        h = 0.01 * np.exp(1j * rng.uniform(0, 2 * np.pi))
        x, truth = reply_window(RATE, enc, bits, h, ebn0, blf, t1, rng, dc=0.5 * h)
        xs.append(x)
        cases.append((epc, bits, truth, blf, h))
    for k in range(0, n, BATCH):
        for r, x, (epc, bits, truth, blf, h) in zip(decode_all(xs[k:k + BATCH], link, "epc", decoder),
                                                    xs[k:k + BATCH], cases[k:k + BATCH]):
            det += r.status in ("ok", "truncated", "rejected")
            ok += bool(r.valid and r.epc == epc)
            a, b = genie(x, enc, bits, truth["reply_start"], blf, h, 0.5 * h)
            gv += a
            gs += b
    return ok / n, gv / n, gs / n, det / n


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="40 trials per point")
    p.add_argument("--trials", type=int, default=None)
    p.add_argument("--encodings", default="FM0,M4")
    p.add_argument("--ebn0", default="4,6,8,10,12,14")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--decoder", choices=("batch", "single"), default="batch",
                   help="batch: windows decoded together (dsp.gen2.batch, the reply block's path); "
                        "single: decode_reply per window")
    a = p.parse_args(argv)
    n = a.trials or (40 if a.quick else 200)
    rng = np.random.default_rng(a.seed)
    for enc in a.encodings.split(","):
        print(f"\n{enc}, 2 MS/s, BLF 40 kHz +-4 %, PC+EPC96+CRC16, {n} trials per point, decoder {a.decoder}")
        print(f"{'Eb/N0 dB':>9} {'ours':>7} {'genie Viterbi':>14} {'genie symbol':>13} {'detected':>9} {'s/trial':>8}")
        for e in [float(v) for v in a.ebn0.split(",")]:
            t = time.perf_counter()
            ok, gv, gs, det = run_point(enc, e, n, rng, a.decoder)
            dt = (time.perf_counter() - t) / n
            print(f"{e:>9.1f} {100 * ok:>6.1f}% {100 * gv:>13.1f}% {100 * gs:>12.1f}% {100 * det:>8.1f}% {dt:>8.3f}")
            sys.stdout.flush()


if __name__ == "__main__":
    main()
