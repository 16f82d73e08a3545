"""Throughput and memory of ``process --protocol gen2`` on simulated 2 MS/s captures.

Captures: continuous inventory (4 tags, Q=2: Query/QueryRep/ACK slots back to back, the
densest a reader gets) and a sparse one (one round every 20 ms). Each is written once as
cf32 SigMF in a temp dir and run through the protocol module's flowgraph from the file
(``drivers.capture.open_capture``). Figures: CPU seconds (process_time, one thread, BLAS
threads pinned to 1), x real time, input MS/s, and the split between the command decoder
and the reply decoder. Memory: tracemalloc peak for two capture lengths (flat = the same).
Under contention (2 cores shared by several jobs) the figures are noisy.

    python benchmarks/gen2_speed.py            # 1.0 s captures
    python benchmarks/gen2_speed.py --quick    # 0.25 s
"""

import argparse
import os
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from drivers.capture import open_capture  # noqa: E402
from drivers.sigmf import write_sigmf  # noqa: E402
from drivers.simulator.gen2_capture import Gen2SimConfig, default_tags, simulate_inventory  # noqa: E402
from flowgraphs import gen2_reader  # noqa: E402
from sdr_reader.gen2.command_block import Gen2CommandBlock  # noqa: E402
from sdr_reader.runtime import Collector, Flowgraph  # noqa: E402


def make(path, seconds, sparse, seed=0):
    rng = np.random.default_rng(seed)
    cfg = Gen2SimConfig(q=2, ebn0_db=15, round_gap_s=0.02 if sparse else 0.0)
    tags = default_tags(4, rng)
    per_round = 0.0145 + cfg.round_gap_s
    x, truth = simulate_inventory(cfg, tags, max(1, int(seconds / per_round)), rng)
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


def run_full(meta):
    recs = []
    fg = gen2_reader.build(open_capture(meta), _Args(), recs.append)
    t = time.process_time()
    fg.run()
    return time.process_time() - t, recs


def run_commands_only(meta):
    fg = Flowgraph(open_capture(meta))
    col = Collector()
    fg.connect(Flowgraph.SOURCE, Gen2CommandBlock())
    fg.connect(fg.blocks[0], col)
    t = time.process_time()
    fg.run()
    return time.process_time() - t


def peak_memory(meta):
    tracemalloc.start()
    run_full(meta)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--seconds", type=float, default=None)
    a = p.parse_args(argv)
    secs = a.seconds or (0.25 if a.quick else 1.0)
    with tempfile.TemporaryDirectory() as d:
        print(f"Gen2 process speed, 2 MS/s cf32 SigMF from disk, one thread (noisy under contention)")
        print(f"{'capture':<22}{'seconds':>8}{'replies':>8}{'EPC ok':>7}{'CPU s':>8}{'x real':>8}{'MS/s':>7}"
              f"{'cmd CPU s':>10}{'ms/reply':>9}")
        for name, sparse in (("continuous inventory", False), ("sparse (20 ms gaps)", True)):
            base = os.path.join(d, name.split()[0])
            dur, truth = make(base, secs, sparse)
            cpu, recs = run_full(base + ".sigmf-meta")
            cmd = run_commands_only(base + ".sigmf-meta")
            n_rep = len(truth["replies"])
            n_epc = sum(1 for r in recs if getattr(r, "TYPE", "") == "gen2" and r.epc)
            per = 1e3 * (cpu - cmd) / max(len(truth["commands"]), 1)
            print(f"{name:<22}{dur:>8.2f}{n_rep:>8}{n_epc:>7}{cpu:>8.2f}{dur / cpu:>8.1f}{dur * 2 / cpu:>7.1f}"
                  f"{cmd:>10.2f}{per:>9.2f}")
            sys.stdout.flush()
        print("\nmemory (tracemalloc peak, continuous inventory):")
        for s in (secs / 2, secs):
            base = os.path.join(d, f"mem{s}")
            dur, _ = make(base, s, False, seed=5)
            print(f"  {dur:6.2f} s capture: {peak_memory(base + '.sigmf-meta') / 1e6:7.1f} MB")
        print("(ms/reply: reply-decoder CPU per reader command window, command decoding excluded)")


if __name__ == "__main__":
    main()
