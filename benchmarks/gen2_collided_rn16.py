"""What retrying collided RN16 frames with ``decode_reply`` is worth (``batch.COLLIDED_RN16_RETRY``).

The batched reply decoder flags an RN16 frame collided when its residual reveals a second
reply. It can keep that verdict (collided, no payload) or hand the window to the per-window
``decode_reply``, whose other timing/BLF candidates sometimes decode one tag of the two
(capture effect), at ~8 ms a window. Both ways on the same windows (2 MS/s, FM0, BLF 40 kHz,
the reply block's batched path ``dsp.gen2.batch.decode_replies``):

* two tags: RN16 replies in one slot, BLFs within +-4 %, starts within +-60 us, power ratio
  0-12 dB, Eb/N0 (stronger tag) 6-20 dB;
* one tag: an RN16 at Eb/N0 3-12 dB (where a misaligned frame can look collided).

Printed per set: windows decoded to the stronger tag's RN16 ("right"; "B" the weaker one),
to a wrong RN16 (no CRC: the reader's ACK then goes unanswered), collided, or not decoded;
the windows whose outcome the retry changes; CPU seconds of each way.

    python benchmarks/gen2_collided_rn16.py            # 2000 windows per set
    python benchmarks/gen2_collided_rn16.py --quick    # 300 windows per set
"""

import argparse
import os
import sys
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from dsp.gen2 import batch  # noqa: E402
from dsp.gen2.reply import LinkParams, noise_stats, t1_search_range_s  # noqa: E402
from drivers.simulator.gen2_capture import reply_window  # noqa: E402

RATE, BLF = 2e6, 40e3
LINK = LinkParams("FM0", False, BLF)
WIN = int(1.2e-3 * RATE)          # T1 + an RN16 + margin


def _hex(bits) -> str:
    return format(int("".join(map(str, bits)), 2), "04X")


def windows(n: int, two_tags: bool, rng):
    """(windows, truth (stronger tag's RN16, weaker tag's RN16 or None))."""
    xs, truth = [], []
    for _ in range(n):
        ra, rb = rng.integers(0, 2, 16), rng.integers(0, 2, 16)
        ha = 0.01 * np.exp(1j * rng.uniform(0, 2 * np.pi))
        ebn0 = rng.uniform(6, 20) if two_tags else rng.uniform(3, 12)
        t1 = rng.uniform(220e-6, 280e-6)
        x, _ = reply_window(RATE, "FM0", ra, ha, ebn0, BLF * (1 + rng.uniform(-0.04, 0.04)), t1, rng, n_samples=WIN)
        if two_tags:
            hb = 0.01 * 10 ** (-rng.uniform(0, 12) / 20) * np.exp(1j * rng.uniform(0, 2 * np.pi))
            xb, _ = reply_window(RATE, "FM0", rb, hb, 300.0, BLF * (1 + rng.uniform(-0.04, 0.04)),
                                 t1 + rng.uniform(-60e-6, 60e-6), rng, n_samples=WIN)
            x = x + xb
        xs.append(x)
        truth.append((_hex(ra), _hex(rb) if two_tags else None))
    return xs, truth


def decode(xs, retry: bool):
    return decode_with(xs, COLLIDED_RN16_RETRY=retry)


def decode_with(xs, **constants):
    """RN16 decodes of ``xs`` by ``batch.decode_replies`` (50 windows a call, the pre-reply
    noise as reference) with the given ``dsp.gen2.batch`` constants set for the call:
    (results, CPU s)."""
    lo = t1_search_range_s(LINK)[0] * RATE
    refs = [noise_stats(x[:int(lo) - 1], RATE / (2 * BLF)) for x in xs]
    prev = {k: getattr(batch, k) for k in constants}
    for k, v in constants.items():
        setattr(batch, k, v)
    try:
        t = time.process_time()
        out = []
        for k in range(0, len(xs), 50):
            out += batch.decode_replies(xs[k:k + 50], RATE, LINK, "rn16", refs[k:k + 50])
        return out, time.process_time() - t
    finally:
        for k, v in prev.items():
            setattr(batch, k, v)


def outcome(r, tr) -> str:
    """"right" (the stronger tag's RN16), "B" (the weaker one's), "WRONG", "collided", "not
    decoded", "no payload"; ``tr`` None: a noise-only window ("WRONG" if an RN16 is reported)."""
    if r.rn16 is None:
        return "collided" if r.collided else ("not decoded" if r.status != "ok" else "no payload")
    if tr is None:
        return "WRONG"
    return "right" if r.rn16 == tr[0] else ("B" if r.rn16 == tr[1] else "WRONG")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--windows", type=int, default=None, help="windows per set (default 2000)")
    p.add_argument("--quick", action="store_true", help="300 windows per set")
    p.add_argument("--seed", type=int, default=7)
    a = p.parse_args(argv)
    a.windows = a.windows or (300 if a.quick else 2000)
    cols = ("right", "B", "WRONG", "collided", "not decoded")
    print(f"RN16 windows, FM0, 2 MS/s, BLF 40 kHz, {a.windows} per set; decoded to:")
    print(f"{'set':<10}{'retry':<7}" + "".join(f"{c:>12}" for c in cols) + f"{'changed':>9}{'CPU s':>8}")
    for name, two in (("two tags", True), ("one tag", False)):
        xs, truth = windows(a.windows, two, np.random.default_rng(a.seed + two))
        runs = {retry: decode(xs, retry) for retry in (True, False)}
        oc = {retry: [outcome(r, t) for r, t in zip(runs[retry][0], truth)] for retry in runs}
        changed = Counter((x, y) for x, y in zip(oc[True], oc[False]) if x != y)
        for retry in (True, False):
            cnt = Counter(oc[retry])
            ch = "" if retry else str(sum(changed.values()))
            print(f"{name:<10}{'yes' if retry else 'no':<7}" + "".join(f"{cnt.get(c, 0):>12}" for c in cols)
                  + f"{ch:>9}{runs[retry][1]:>8.2f}")
        if changed:
            print("    changed (retry -> no retry): " + ", ".join(f"{x} -> {y}: {n}" for (x, y), n in changed.items()))


if __name__ == "__main__":
    main()
