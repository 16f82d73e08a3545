"""Throughput and memory of ``process --protocol gen2`` on simulated 2 MS/s captures.

Captures (cf32 SigMF written once in a temp dir, run from the file through the protocol
module's flowgraph, ``drivers.capture.open_capture``):

* **1 tag** (the reference reader's kind): 2 MS/s, FM0, BLF 40 kHz, one tag, Q = 0; every
  round is Query -> RN16 -> ACK -> PC+EPC96+CRC -> QueryRep (no reply), with the reader's
  usual turnarounds (T2 = 10 Tpri after a reply, 400 us after the closing QueryRep), rounds
  back to back.
* **4 tags, Q=2**: continuous inventory of 4 tags (Query/QueryRep slots, collisions, ACKs),
  the densest traffic a reader produces.

Figures: CPU seconds (``process_time``, one thread, BLAS threads pinned to 1), x real time,
input MS/s, and the per-stage split measured *exclusively* inside the one run (time spent in
each block's ``process``/``finish`` minus the blocks it called): source (file read),
command decoder, reply decoder, carrier monitor. ``ms/window``: reply-decoder CPU per
reader-command window. Memory: peak RSS (``VmHWM``, see benchmarks/memory.py) of a fresh subprocess per capture
length (flat = the same for both). Under contention (2 cores shared by several jobs) the
speed figures are noisy.

    python benchmarks/gen2_speed.py            # 1.0 s captures
    python benchmarks/gen2_speed.py --quick    # 0.25 s
    python benchmarks/gen2_speed.py --compare  # also the per-window decoder ("1by1" rows)

The reply decoder is the batched path (``dsp.gen2.batch``) unless the row says "1by1".
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from drivers.capture import open_capture  # noqa: E402
from drivers.sigmf import write_sigmf  # noqa: E402
from drivers.simulator.gen2_capture import Gen2SimConfig, TagModel, default_tags, simulate_inventory  # noqa: E402
from flowgraphs import gen2_reader  # noqa: E402

CASES = {
    "1tag": "1 tag FM0 40k",
    "4tags": "4 tags Q=2",
}


def make(path, seconds, case, seed=0):
    """Write the capture of ``case`` ("1tag" / "4tags") lasting about ``seconds``."""
    rng = np.random.default_rng(seed)
    if case == "1tag":
        cfg = Gen2SimConfig(q=0, ebn0_db=15, closing_rep=True)
        tags = [TagModel(epc="3034257BF7194E4000001A85", h=0.01 * np.exp(0.7j), h0=0.004,
                         blf_error=0.02, t1_jitter_s=2e-6)]
        per_round = 0.0084
    else:
        cfg = Gen2SimConfig(q=2, ebn0_db=15)
        tags = default_tags(4, rng)
        per_round = 0.0145
    x, truth = simulate_inventory(cfg, tags, max(1, int(round(seconds / per_round))), rng)
    write_sigmf(path, x, cfg.rate, datatype="cf32_le")
    return len(x) / cfg.rate, truth


class _Args:
    commands = False
    gen2_gain_db = None
    gen2_pfa = 1e-3
    gen2_blf_range = 0.22
    gen2_link = None
    gen2_bits = False
    gen2_carrier_min = None
    gen2_no_batch = False


class _StageTimer:
    """Exclusive CPU time per block: wraps ``process``/``finish`` of each block instance and
    subtracts the time of blocks called from inside (messages are delivered synchronously)."""

    def __init__(self):
        self.totals = {}
        self._stack = []

    def wrap(self, obj, name):
        for meth in ("process", "finish"):
            f = getattr(obj, meth, None)
            if f is not None:
                setattr(obj, meth, self._timed(f, name))

    def _timed(self, f, name):
        def g(*a, **k):
            t0 = time.process_time()
            self._stack.append(0.0)
            try:
                return f(*a, **k)
            finally:
                dt = time.process_time() - t0
                child = self._stack.pop()
                self.totals[name] = self.totals.get(name, 0.0) + dt - child
                if self._stack:
                    self._stack[-1] += dt
        return g


def run_full(meta, timer=None, no_batch=False):
    """CPU seconds of the whole run and its records; ``timer`` gets the per-stage split;
    ``no_batch``: every reply window through ``decode_reply`` (``--gen2-no-batch``)."""
    recs = []
    src = open_capture(meta)
    args = _Args()
    args.gen2_no_batch = no_batch
    fg = gen2_reader.build(src, args, recs.append)
    if timer is not None:
        names = {"Gen2CommandBlock": "commands", "Gen2ReplyBlock": "replies", "CarrierMonitor": "monitor"}
        for b in fg.blocks:
            timer.wrap(b, names.get(type(b).__name__, "sink"))
    t = time.process_time()
    fg.run()
    return time.process_time() - t, recs


def _child_rss(meta):
    """Run once in this (fresh) process and print the peak RSS in MB."""
    from benchmarks.memory import peak_rss_mb as own_peak

    run_full(meta)
    print(json.dumps({"rss_mb": own_peak()}))


def peak_rss_mb(meta):
    out = subprocess.run([sys.executable, __file__, "--child-rss", meta], capture_output=True, text=True,
                         check=True).stdout
    return json.loads(out.strip().splitlines()[-1])["rss_mb"]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--seconds", type=float, default=None)
    p.add_argument("--cases", default="1tag,4tags")
    p.add_argument("--compare", action="store_true",
                   help="also run each capture with the per-window reply decoder (--gen2-no-batch)")
    p.add_argument("--child-rss", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child_rss:
        _child_rss(a.child_rss)
        return
    secs = a.seconds or (0.25 if a.quick else 1.0)
    cases = a.cases.split(",")
    with tempfile.TemporaryDirectory() as d:
        print("Gen2 process speed, 2 MS/s cf32 SigMF from disk, one thread (noisy under contention)")
        print(f"{'capture':<16}{'sec':>6}{'windows':>8}{'EPC ok':>7}{'/truth':>7}{'CPU s':>7}{'x real':>7}"
              f"{'MS/s':>6}{'read':>7}{'cmd':>7}{'reply':>7}{'monitor':>8}{'ms/window':>10}")
        for case in cases:
            base = os.path.join(d, case)
            dur, truth = make(base, secs, case)
            for no_batch in ((False, True) if a.compare else (False,)):
                timer = _StageTimer()
                cpu, recs = run_full(base + ".sigmf-meta", timer, no_batch)
                tt = timer.totals
                read = max(cpu - sum(tt.values()), 0.0)
                n_win = sum(1 for c in truth["commands"] if c["name"] in ("Query", "QueryRep", "ACK"))
                n_epc_truth = sum(1 for r in truth["replies"] if r["kind"] == "epc")
                n_epc = sum(1 for r in recs if getattr(r, "TYPE", "") == "gen2" and r.epc)
                per = 1e3 * tt.get("replies", 0.0) / max(n_win, 1)
                name = CASES[case] + (" 1by1" if no_batch else "")
                print(f"{name:<16}{dur:>6.2f}{n_win:>8}{n_epc:>7}{n_epc_truth:>7}{cpu:>7.2f}{dur / cpu:>7.1f}"
                      f"{dur * 2 / cpu:>6.1f}{read:>7.3f}{tt.get('commands', 0):>7.3f}{tt.get('replies', 0):>7.3f}"
                      f"{tt.get('monitor', 0):>8.3f}{per:>10.2f}")
                sys.stdout.flush()
        print("\npeak RSS of a fresh process (1 tag capture):")
        for s in (secs / 2, secs * 2):
            base = os.path.join(d, f"mem{s}")
            dur, _ = make(base, s, cases[0], seed=5)
            print(f"  {dur:6.2f} s capture: {peak_rss_mb(base + '.sigmf-meta'):7.1f} MB")
        print("(stage columns: exclusive CPU s; read = file source and graph overhead; "
              "ms/window: reply-decoder CPU per Query/QueryRep/ACK window)")


if __name__ == "__main__":
    main()
