"""Replies cut by the reader's next command: how wide the masked re-decode's BLF search must be.

A reader that sends its next command before the tag's reply ends (the real ibk23 capture:
every RN16 is cut by the ACK) leaves the reply block a window the batch reports as
"truncated", with the BLF it located. The reply block then decodes the whole reply again,
through the command, with the command's carrier dips masked (``decode_reply(mask=...)``). Its
template search may span the full +-``blf_range`` or only +-k BLF steps around the located BLF
(``decode_reply(search_blf=...)``; ``reply_block.MASKED_SEARCH_STEPS``): the search's
candidates lie along the template's BLF ridge, about 1 / template chips wide, so a band
narrower than the ridge loses replies.

Windows: one RN16 each (random bits, BLF +-4 %, T1 240-280 us, random phase), cut at 60 % of
the frame for the batch's first pass (``decode_replies(truncated=True)``), then the whole
window with PIE-like dips (12 us every 50 us) from the cut on, masked. Printed per set and
search width: RN16s decoded right (of the windows the batch reported truncated) and the CPU
seconds of the masked decodes (noisy on a shared host).

    python benchmarks/gen2_masked.py             # 200 windows per set
    python benchmarks/gen2_masked.py --quick     # 40
"""

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from dsp.gen2 import batch  # noqa: E402
from dsp.gen2.reply import LinkParams, decode_reply, noise_stats, t1_search_range_s, template_blf_step  # noqa: E402
from drivers.simulator.gen2_capture import command_dips, reply_window  # noqa: E402
from sdr_reader.gen2.reply_block import MASKED_SEARCH_STEPS  # noqa: E402

SETS = [("FM0", False, 2e6, 8.0), ("FM0", False, 2e6, 6.0), ("FM0", False, 4e5, 8.0), ("M2", True, 4e5, 8.0),
        ("M4", False, 2e6, 8.0), ("M4", False, 2e6, 6.0)]


def windows(enc: str, trext: bool, rate: float, ebn0: float, n: int, rng):
    """``n`` (whole window, cut window, noise reference, RN16 hex) of one set."""
    link = LinkParams(enc, trext, 40e3)
    t_lo, _ = t1_search_range_s(link)
    out = []
    for _ in range(n):
        bits = rng.integers(0, 2, 16)
        x, tr = reply_window(rate, enc, bits, 0.01 * np.exp(1j * rng.uniform(0, 2 * np.pi)), ebn0,
                             40e3 * (1 + rng.uniform(-0.04, 0.04)), rng.uniform(240e-6, 280e-6), rng,
                             dc=0.002 + 0.001j, trext=trext)
        cut = int(tr["reply_start"] + 0.6 * tr["n_samples_reply"])
        ref = noise_stats(x[:int(t_lo * rate) - 1], rate / (2 * 40e3))
        out.append((x, cut, ref, "%04X" % int("".join(map(str, bits)), 2)))
    return link, out


def run_set(enc, trext, rate, ebn0, n, steps, rng):
    link, ws = windows(enc, trext, rate, ebn0, n, rng)
    t = t1_search_range_s(link)
    first = batch.decode_replies([x[:c] for x, c, _, _ in ws], rate, link, "rn16", [r for _, _, r, _ in ws],
                                 search_s=t, fallback=False, truncated=True)
    todo = [(w, f) for w, f in zip(ws, first) if f is not None and f.status == "truncated" and np.isfinite(f.blf_hz)]
    rows = []
    for k in steps:
        right, cpu = 0, 0.0
        for (x, cut, ref, want), f in todo:
            y, mask = command_dips(x, cut, len(x) - cut, int(round(12e-6 * rate)), int(round(50e-6 * rate)),
                                   np.random.default_rng(1))
            sb = None
            if k is not None:
                span = k * template_blf_step(link)
                sb = (f.blf_hz * (1 - span), f.blf_hz * (1 + span))
            t0 = time.process_time()
            r = decode_reply(y, rate, link, kind="rn16", search_s=t, noise_ref=ref, mask=mask, search_blf=sb)
            cpu += time.process_time() - t0
            right += r.rn16 == want
        rows.append((k, right, len(todo), cpu))
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--windows", type=int, default=None, help="windows per set (default 200)")
    p.add_argument("--quick", action="store_true", help="40 windows per set")
    p.add_argument("--steps", default=f"2,{MASKED_SEARCH_STEPS},full",
                   help="search half-widths in BLF steps around the located BLF, comma-separated ('full': "
                        "+-blf_range)")
    p.add_argument("--seed", type=int, default=4)
    a = p.parse_args(argv)
    n = a.windows or (40 if a.quick else 200)
    steps = [None if v == "full" else float(v) for v in a.steps.split(",")]
    print(f"masked re-decode of RN16s cut at 60 % by a command, {n} windows per set "
          f"(reply_block.MASKED_SEARCH_STEPS = {MASKED_SEARCH_STEPS})")
    print(f"{'set':<26}{'search':>10}{'right':>8}{'of':>6}{'CPU s':>8}")
    for i, (enc, trext, rate, ebn0) in enumerate(SETS):
        name = f"{enc}{'+pilot' if trext else ''} {rate / 1e6:g} MS/s {ebn0:g} dB"
        for k, right, m, cpu in run_set(enc, trext, rate, ebn0, n, steps, np.random.default_rng(a.seed + i)):
            label = "full" if k is None else f"+-{k:g}"
            print(f"{name:<26}{label:>10}{right:>8}{m:>6}{cpu:>8.2f}")
            sys.stdout.flush()


if __name__ == "__main__":
    main()
