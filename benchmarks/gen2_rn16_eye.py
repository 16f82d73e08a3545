"""What the batched decoder's RN16 eye rule costs and earns (batch.RN16_EYE_FACTOR / _REL).

An RN16 has no CRC, so the batched reply decoder keeps its frame only with a clearly open
eye: above twice the stage-2 threshold, or above ``RN16_EYE_FACTOR`` times it when the eye is
also at least ``RN16_EYE_REL`` times the eye the detection statistic predicts for an aligned
frame. A weaker RN16 goes to the per-window ``decode_reply``, which decodes every timing/BLF
candidate of its search and keeps the best (~0.7 ms a window); with the rule at twice the
threshold alone, nearly every RN16 at Eb/N0 <= 8 dB takes that path. The same windows are
decoded with each rule (2 MS/s, FM0, BLF 40 kHz +-4 %, T1 220-280 us, the reply block's
batched path ``dsp.gen2.batch.decode_replies``):

* one tag at fixed Eb/N0 (an RN16 in each window);
* two tags in one slot (as benchmarks/gen2_collided_rn16.py: the stronger tag at 6-20 dB);
* noise only (no reply: any RN16 reported is a false read).

Printed per set and factor: windows decoded to the right RN16 (the stronger tag's; "B" the
weaker one's), to a wrong one (the reader's ACK then goes unanswered), collided, not decoded;
windows whose outcome differs from the file default's; windows sent to ``decode_reply``
("retried"; the cost, deterministic) and CPU seconds (noisy).

With ``--accept``, also the per-window decoder's own RN16 rule (``reply.RN16_ACCEPT_EYE``:
a candidate whose eye exceeds that many times its threshold is taken without decoding the
others) at each factor given, beside the file default batch rule; "retried" is then the
candidates the per-window decoder decoded.

    python benchmarks/gen2_rn16_eye.py            # 1000 windows per set
    python benchmarks/gen2_rn16_eye.py --quick    # 200
    python benchmarks/gen2_rn16_eye.py --rules 1.5:0.95 --accept 2,1.5 --ebn0 8 --windows 3000
"""

import argparse
import os
import sys
from collections import Counter
from contextlib import contextmanager
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from dsp.gen2 import batch, reply  # noqa: E402
from drivers.simulator import channel as ch  # noqa: E402
from drivers.simulator.gen2_capture import reply_window  # noqa: E402

from benchmarks.gen2_collided_rn16 import BLF, RATE, WIN, _hex, decode_with, outcome, windows  # noqa: E402


def one_tag(n: int, ebn0: float, rng):
    """``n`` single-tag RN16 windows at ``ebn0`` dB: (windows, truth)."""
    xs, truth = [], []
    for _ in range(n):
        bits = rng.integers(0, 2, 16)
        h = 0.01 * np.exp(1j * rng.uniform(0, 2 * np.pi))
        x, _ = reply_window(RATE, "FM0", bits, h, ebn0, BLF * (1 + rng.uniform(-0.04, 0.04)),
                            rng.uniform(220e-6, 280e-6), rng, n_samples=WIN)
        xs.append(x)
        truth.append((_hex(bits), None))
    return xs, truth


def noise_only(n: int, rng):
    """``n`` windows of noise (the noise level of a 10 dB tag): (windows, truth None)."""
    sigma = ch.noise_sigma(1e-4, RATE / BLF, 10.0)
    return [ch.awgn(WIN, sigma, rng).astype(np.complex64) for _ in range(n)], [None] * n


@contextmanager
def counting(module, name: str):
    """Counts the calls of ``module.name`` inside the block (a one-element list)."""
    f, calls = getattr(module, name), [0]

    def g(*args, **kw):
        calls[0] += 1
        return f(*args, **kw)
    setattr(module, name, g)
    try:
        yield calls
    finally:
        setattr(module, name, f)


COLS = ("right", "B", "WRONG", "collided", "not decoded")


def _print_row(name: str, label: str, base, got, truth, retried: int, cpu: float) -> None:
    """One table row: outcome counts of ``got``, windows whose outcome differs from ``base``
    (the file default's), per-window decodes and CPU seconds."""
    oc = [outcome(r, t) for r, t in zip(got, truth)]
    cnt = Counter(oc)
    changed = Counter((x, y) for x, y in zip(base, oc) if x != y)
    print(f"{name:<14}{label:>8}" + "".join(f"{cnt.get(c, 0):>12}" for c in COLS)
          + f"{sum(changed.values()):>9}{retried:>9}{cpu:>8.2f}"
          + ("   " + ", ".join(f"{x} -> {y}: {m}" for (x, y), m in changed.items()) if changed else ""))
    sys.stdout.flush()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--windows", type=int, default=None, help="windows per set (default 1000)")
    p.add_argument("--quick", action="store_true", help="200 windows per set")
    p.add_argument("--rules", default="2:0,1.5:0,1.5:0.9,1.5:1",
                   help="RN16_EYE_FACTOR:RN16_EYE_REL pairs, comma-separated (2:0 = twice the threshold only)")
    p.add_argument("--ebn0", default="4,6,8,10", help="one-tag sets, Eb/N0 dB")
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--accept", default=None,
                   help="comma-separated reply.RN16_ACCEPT_EYE factors to run as well (e.g. 2,1.5)")
    a = p.parse_args(argv)
    n = a.windows or (200 if a.quick else 1000)
    rules = [tuple(float(u) for u in v.split(":")) for v in a.rules.split(",")]
    sets = [(f"1 tag {float(e):g} dB", lambda rng, e=float(e): one_tag(n, e, rng)) for e in a.ebn0.split(",")]
    sets += [("two tags", lambda rng: windows(n, True, rng)), ("noise", lambda rng: noise_only(n, rng))]
    print(f"RN16 windows, FM0, 2 MS/s, BLF 40 kHz, {n} per set (file default rule "
          f"{batch.RN16_EYE_FACTOR:g}:{batch.RN16_EYE_REL:g}); decoded to:")
    print(f"{'set':<14}{'rule':>8}" + "".join(f"{c:>12}" for c in COLS) + f"{'changed':>9}{'retried':>9}{'CPU s':>8}")
    for k, (name, make) in enumerate(sets):
        xs, truth = make(np.random.default_rng(a.seed + k))
        base = [outcome(r, t) for r, t in zip(decode_with(xs)[0], truth)]
        for f, rel in rules:
            with counting(batch, "decode_reply") as calls:
                got, cpu = decode_with(xs, RN16_EYE_FACTOR=f, RN16_EYE_REL=rel)
            _print_row(name, f"{f:g}:{rel:g}", base, got, truth, calls[0], cpu)
        for acc in ([float(v) for v in a.accept.split(",")] if a.accept else []):
            prev = reply.RN16_ACCEPT_EYE
            reply.RN16_ACCEPT_EYE = acc
            try:
                with counting(reply, "_decode_candidate") as calls:
                    got, cpu = decode_with(xs)
            finally:
                reply.RN16_ACCEPT_EYE = prev
            _print_row(name, f"acc {acc:g}", base, got, truth, calls[0], cpu)


if __name__ == "__main__":
    main()
