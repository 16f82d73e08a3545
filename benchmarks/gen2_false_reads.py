"""False reads of the Gen2 reply decoder over noise-only and collided reply windows.

Windows (2 MS/s, BLF 40 kHz, FM0, the decoder searching BLF over +-22 % and T1's range):

* noise only: the decoder is asked for an RN16 or for PC+EPC (alternately);
* collided: two tags' PC+EPC96 replies in one window, BLFs within +-4 %, starts within
  +-1 chip .. +-1 bit, power ratio 0-6 dB, Eb/N0 (stronger tag) 6-16 dB.

Counted: windows where a reply was declared present (stage 1), frames accepted by the
stage-2 eye test, CRC-passing frames, and CRC-passing *wrong* EPCs (an EPC that neither tag
sent) -- the figure that must be zero. Collided windows also count reads reported valid
(capture effect: one tag decoded while the other is weak) and collisions flagged.

    python benchmarks/gen2_false_reads.py             # 100000 windows (90 % noise), ~10-20 min on one loaded core
    python benchmarks/gen2_false_reads.py --quick     # 10000 windows
"""

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from dsp.gen2.reply import LinkParams  # noqa: E402
from drivers.simulator import channel as ch  # noqa: E402
from drivers.simulator.gen2_capture import TagModel, reply_window  # noqa: E402

from benchmarks.gen2_windows import BLF, RATE, decode_all  # noqa: E402
LINK = LinkParams("FM0", False, BLF)
WIN = int(4.2e-3 * RATE)    # T1 + a 96-bit EPC reply + margin


#: windows decoded together per batch
BATCH = 25


def rand_epc(rng):
    return "".join(format(int(v), "04X") for v in rng.integers(0, 1 << 16, 6))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="10000 windows")
    p.add_argument("--windows", type=int, default=None)
    p.add_argument("--collided-fraction", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--decoder", choices=("batch", "single"), default="batch",
                   help="batch: windows decoded together (dsp.gen2.batch, the reply block's path); "
                        "single: decode_reply per window")
    a = p.parse_args(argv)
    n = a.windows or (10_000 if a.quick else 100_000)
    rng = np.random.default_rng(a.seed)
    n_coll = int(round(n * a.collided_fraction))
    stats = {k: 0 for k in ("noise", "noise_detect", "noise_stage2", "noise_crc", "noise_wrong_epc",
                            "noise_rn16_reported", "coll", "coll_detect", "coll_valid", "coll_flagged",
                            "coll_crc", "coll_wrong_epc")}
    sigma = ch.noise_sigma(1e-4, RATE / BLF, 10.0)
    t0 = time.perf_counter()
    batch = {"rn16": [], "epc": [], "coll": []}

    def flush(key):
        items = batch[key]
        if not items:
            return
        rs = decode_all([it[0] for it in items], LINK, "epc" if key == "coll" else key, a.decoder)
        for r, it in zip(rs, items):
            if key != "coll":
                stats["noise_detect"] += r.status != "no_reply"
                stats["noise_stage2"] += r.status == "ok"
                stats["noise_crc"] += bool(r.crc_ok)
                stats["noise_wrong_epc"] += r.epc is not None
                stats["noise_rn16_reported"] += r.rn16 is not None
            else:
                ea, eb = it[1]
                stats["coll_detect"] += r.status != "no_reply"
                stats["coll_valid"] += r.valid
                stats["coll_flagged"] += r.collided
                stats["coll_crc"] += bool(r.crc_ok)
                stats["coll_wrong_epc"] += bool(r.epc is not None and r.epc not in (ea, eb))
        items.clear()

    for i in range(n):
        if i < n - n_coll:
            stats["noise"] += 1
            x = ch.awgn(WIN, sigma, rng)
            kind = "rn16" if i % 2 else "epc"
            batch[kind].append((x, None))
            if len(batch[kind]) >= BATCH:
                flush(kind)
        else:
            stats["coll"] += 1
            ea, eb = rand_epc(rng), rand_epc(rng)
            ha = 0.01 * np.exp(1j * rng.uniform(0, 2 * np.pi))
            hb = 0.01 * 10 ** (-rng.uniform(0, 6) / 20) * np.exp(1j * rng.uniform(0, 2 * np.pi))
            ebn0 = rng.uniform(6, 16)
            t1 = 250e-6
            dt = rng.uniform(1 / (2 * BLF), 1 / BLF) * rng.choice([-1, 1])
            xa, _ = reply_window(RATE, "FM0", TagModel(epc=ea).epc_reply_bits(), ha, ebn0,
                                 BLF * (1 + rng.uniform(-0.04, 0.04)), t1, rng, n_samples=WIN)
            xb, _ = reply_window(RATE, "FM0", TagModel(epc=eb).epc_reply_bits(), hb, 200.0,
                                 BLF * (1 + rng.uniform(-0.04, 0.04)), t1 + dt, rng, n_samples=WIN)
            batch["coll"].append((xa + xb, (ea, eb)))
            if len(batch["coll"]) >= BATCH:
                flush("coll")
        if (i + 1) % max(n // 10, 1) == 0:
            print(f"  {i + 1}/{n} windows, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    for key in batch:
        flush(key)
    s = stats
    print(f"\nGen2 false reads: {n} windows, FM0, 2 MS/s, BLF 40 kHz, search +-22 % BLF, pfa 1e-3, decoder {a.decoder}")
    print(f"{'windows':<34}{'count':>10}{'detected':>10}{'stage 2':>9}{'CRC ok':>8}{'valid':>7}{'flagged':>8}{'WRONG EPC':>10}")
    print(f"{'noise only (RN16/EPC asked)':<34}{s['noise']:>10}{s['noise_detect']:>10}{s['noise_stage2']:>9}"
          f"{s['noise_crc']:>8}{s['noise_rn16_reported'] + s['noise_wrong_epc']:>7}{'-':>8}{s['noise_wrong_epc']:>10}")
    print(f"{'collided (two EPC replies)':<34}{s['coll']:>10}{s['coll_detect']:>10}{'-':>9}"
          f"{s['coll_crc']:>8}{s['coll_valid']:>7}{s['coll_flagged']:>8}{s['coll_wrong_epc']:>10}")
    print(f"CRC-passing wrong EPCs: {s['noise_wrong_epc'] + s['coll_wrong_epc']} of {n} windows; "
          f"RN16s reported from noise: {s['noise_rn16_reported']}")


if __name__ == "__main__":
    main()
