"""Throughput and memory of ``process --protocol gen2`` on simulated 2 MS/s captures.

Captures (cf32 SigMF written once in a temp dir, run from the file through the protocol
module's flowgraph, ``drivers.capture.open_capture``):

* **1 tag** (the reference reader's kind): 2 MS/s, FM0, BLF 40 kHz, one tag, Q = 0; every
  round is Query -> RN16 -> ACK -> PC+EPC96+CRC -> QueryRep (no reply), with the reader's
  usual turnarounds (T2 = 10 Tpri after a reply, 400 us after the closing QueryRep), rounds
  back to back.
* **4 tags, Q=2**: continuous inventory of 4 tags (Query/QueryRep slots, collisions, ACKs),
  the densest traffic a reader produces.
* with ``--cases``: ``4tags_m4`` (the same inventory in Miller-4 at BLF 80 kHz, Eb/N0 12 dB)
  and ``1tag_8db`` (the 1-tag rounds at Eb/N0 8 dB): weak or Miller replies, where more
  windows need the per-window decoder; ``1tag_1m`` and ``1tag_400k``: the 1-tag rounds at
  1 MS/s and 400 kS/s (a receiver run at a lower rate to save CPU, e.g. on the drone).

Figures: CPU seconds (``process_time``, one thread, BLAS threads pinned to 1; the least of
``--repeat`` runs, default 3), x real time,
input MS/s, and the per-stage split measured *exclusively* inside the one run (time spent in
each block's ``process``/``finish`` minus the blocks and kernels it called): source (file
read and graph overhead), command decoder, reply block (``rblock``: windows, carrier removal,
noise pooling, records; ``noise``: of which the gaps' noise statistics,
``dsp.gen2.batch.noise_stats_batch``), reply kernels (``kernel``: ``decode_replies`` and the
``decode_reply`` fallbacks), carrier monitor. ``ms/window``: reply block + kernels CPU per
reader-command window. A second table gives each stage in ms per 0.22 s of stream beside the
issue's speed budget (40x real time). Memory: peak RSS (``VmHWM``, see benchmarks/memory.py)
of a fresh subprocess per capture length (flat = the same for both). Under contention (2 cores
shared by several jobs) the speed figures are noisy: compare rows of one run.

    python benchmarks/gen2_speed.py            # 0.25 s and 1.0 s captures; RSS of 0.5 s vs 2 s
    python benchmarks/gen2_speed.py --quick    # 0.25 s captures; RSS of 0.25 s vs 1 s
    python benchmarks/gen2_speed.py --compare  # also the per-window decoder ("1by1" rows)
    python benchmarks/gen2_speed.py --latency 0.1,0.25   # also at these read latencies ("L0.1" rows)
    python benchmarks/gen2_speed.py --floor    # also without the reply kernels' cost ("no kernel" rows)
    python benchmarks/gen2_speed.py --numpy    # also with the compiled kernels off ("numpy" rows)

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
from dsp import native  # noqa: E402
from sdr_reader.gen2 import reply_block  # noqa: E402

CASES = {
    "1tag": "1 tag FM0 40k",
    "4tags": "4 tags Q=2",
    "4tags_m4": "4 tags M4 80k 12 dB",
    "1tag_8db": "1 tag FM0 40k 8 dB",
    "1tag_1m": "1 tag FM0 40k 1 MS/s",
    "1tag_400k": "1 tag FM0 40k 400 kS/s",
}
#: sample rate of each case (the others: 2 MS/s)
CASE_RATE = {"1tag_1m": 1e6, "1tag_400k": 4e5}


def make(path, seconds, case, seed=0):
    """Write the capture of ``case`` ("1tag" / "4tags") lasting about ``seconds``."""
    rng = np.random.default_rng(seed)
    if case in ("1tag", "1tag_8db", "1tag_1m", "1tag_400k"):
        cfg = Gen2SimConfig(q=0, ebn0_db=8 if case == "1tag_8db" else 15, closing_rep=True,
                            rate=CASE_RATE.get(case, 2e6))
        tags = [TagModel(epc="3034257BF7194E4000001A85", h=0.01 * np.exp(0.7j), h0=0.004,
                         blf_error=0.02, t1_jitter_s=2e-6)]
        per_round = 0.0084
    elif case == "4tags_m4":
        cfg = Gen2SimConfig(q=2, ebn0_db=12, m=4, blf_hz=80e3)
        tags = default_tags(4, rng)
        per_round = 0.023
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
    gen2_latency = None


def native_status() -> str:
    """Which compiled kernels (dsp.native) this run uses."""
    import importlib
    have = []
    for n in sorted(p.stem for p in native.SRC.glob("*.c")):
        try:
            if importlib.import_module(f"dsp.native.{n}").available():
                have.append(n)
        except (ImportError, RuntimeError):
            pass
    if not native.enabled():
        return "off (SDR_READER_NATIVE=0)"
    return ", ".join(have) if have else "none built (numpy kernels)"


class _StageTimer:
    """Exclusive CPU time per block or kernel: wraps ``process``/``finish`` of each block
    instance (and module functions, :meth:`wrap_function`) and subtracts the time of what
    they call (messages are delivered synchronously)."""

    def __init__(self):
        self.totals = {}
        self._stack = []
        self._restore = []

    def wrap(self, obj, name):
        for meth in ("process", "finish"):
            f = getattr(obj, meth, None)
            if f is not None:
                setattr(obj, meth, self._timed(f, name))

    def wrap_function(self, module, attr, name):
        """Time ``module.attr`` (as called through the module) as stage ``name`` until
        :meth:`restore`."""
        f = getattr(module, attr)
        self._restore.append((module, attr, f))
        setattr(module, attr, self._timed(f, name))

    def restore(self):
        for module, attr, f in reversed(self._restore):
            setattr(module, attr, f)
        self._restore = []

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


class KernelReplay:
    """Records the reply kernels' results (``decode_replies``, ``decode_reply`` as the reply
    block calls them) during one run and hands the same objects back, in call order, during
    the next run of the same capture: that run costs everything *but* the reply kernels, the
    floor that no faster kernel can go below."""

    NAMES = ("decode_replies", "decode_reply")

    def __init__(self):
        self.results = {n: [] for n in self.NAMES}
        self._orig = {n: getattr(reply_block, n) for n in self.NAMES}

    def _patch(self, make):
        for n in self.NAMES:
            setattr(reply_block, n, make(n))

    def record(self):
        def make(n):
            f, out = self._orig[n], self.results[n]

            def g(*a, **k):
                r = f(*a, **k)
                out.append(r)
                return r
            return g
        self._patch(make)

    def replay(self):
        queues = {n: list(v) for n, v in self.results.items()}
        self._patch(lambda n: (lambda *a, **k: queues[n].pop(0)))

    def restore(self):
        for n, f in self._orig.items():
            setattr(reply_block, n, f)


def run_full(meta, timer=None, no_batch=False, latency=None):
    """CPU seconds of the whole run and its records; ``timer`` gets the per-stage split
    (blocks, plus the reply kernels and the noise statistics the reply block calls);
    ``no_batch``: every reply window through ``decode_reply`` (``--gen2-no-batch``);
    ``latency``: ``--gen2-latency`` (None: the file default)."""
    recs = []
    src = open_capture(meta)
    args = _Args()
    args.gen2_no_batch = no_batch
    args.gen2_latency = latency
    fg = gen2_reader.build(src, args, recs.append)
    if timer is not None:
        names = {"Gen2CommandBlock": "commands", "Gen2ReplyBlock": "replies", "CarrierMonitor": "monitor"}
        for b in fg.blocks:
            timer.wrap(b, names.get(type(b).__name__, "sink"))
        timer.wrap_function(reply_block, "decode_replies", "kernel")
        timer.wrap_function(reply_block, "decode_reply", "kernel")
        timer.wrap_function(reply_block, "noise_stats_batch", "noise")
    try:
        t = time.process_time()
        fg.run()
        return time.process_time() - t, recs
    finally:
        if timer is not None:
            timer.restore()


def best_of(repeat, meta, no_batch, latency, suffix, replay):
    """The run of ``repeat`` with the least CPU: ``(cpu s, records, its _StageTimer)``. The
    plain run's first repeat records the reply kernels' results for the "no kernel" rows
    (which replay them); "numpy" rows run with the compiled kernels off."""
    best = None
    for rep in range(max(int(repeat), 1)):
        timer = _StageTimer()
        prev_native = native.set_enabled(native.enabled() and suffix != " numpy")
        if suffix == " no kernel":
            replay.replay()
        elif suffix == "" and rep == 0:
            replay.record()
        try:
            cpu, recs = run_full(meta, timer, no_batch, latency)
        finally:
            replay.restore()
            native.set_enabled(prev_native)
        if best is None or cpu < best[0]:
            best = (cpu, recs, timer)
    return best


def _child_rss(meta):
    """Run once in this (fresh) process and print the peak RSS in MB."""
    from benchmarks.memory import peak_rss_mb as own_peak

    run_full(meta)
    print(json.dumps({"rss_mb": own_peak()}))


def peak_rss_mb(meta):
    out = subprocess.run([sys.executable, __file__, "--child-rss", meta], capture_output=True, text=True,
                         check=True).stdout
    return json.loads(out.strip().splitlines()[-1])["rss_mb"]


#: the issue's 40x budget per 0.22 s of stream (ms), see ../notes: command block, carrier
#: monitor, reply block (windows, noise statistics, records), reply kernels
BUDGET_MS = {"commands": 1.0, "monitor": 0.3, "rblock": 1.0, "kernel": 3.0}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="0.25 s captures only (and short RSS runs)")
    p.add_argument("--seconds", default=None, help="comma-separated capture lengths (s)")
    p.add_argument("--cases", default="1tag,4tags")
    p.add_argument("--compare", action="store_true",
                   help="also run each capture with the per-window reply decoder (--gen2-no-batch)")
    p.add_argument("--latency", default=None,
                   help="comma-separated --gen2-latency values (s) to run each capture with, beside the "
                        "file default (e.g. 0.1,0.25: what a live reader's read latency costs)")
    p.add_argument("--floor", action="store_true",
                   help="also run each capture with the reply kernels' results replayed ('no kernel' rows: "
                        "the CPU of everything else, which a faster kernel cannot reduce)")
    p.add_argument("--numpy", action="store_true",
                   help="also run each capture with the compiled kernels (dsp.native) switched off "
                        "('numpy' rows: a machine without a C compiler)")
    p.add_argument("--repeat", type=int, default=None,
                   help="runs per row, the least CPU kept (default 3, --quick 1): one run of a "
                        "short capture is at the mercy of a page fault or a collection")
    p.add_argument("--child-rss", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.repeat is None:
        a.repeat = 1 if a.quick else 3
    if a.child_rss:
        _child_rss(a.child_rss)
        return
    if a.seconds:
        lengths = [float(v) for v in a.seconds.split(",")]
    else:
        lengths = [0.25] if a.quick else [0.25, 1.0]
    rss_lengths = (0.25, 1.0) if a.quick else (0.5, 2.0)
    cases = a.cases.split(",")
    per_022 = []
    with tempfile.TemporaryDirectory() as d:
        print("Gen2 process speed, cf32 SigMF from disk (2 MS/s unless the row says), one thread (noisy under contention); "
              f"compiled kernels: {native_status()}")
        print(f"{'capture':<24}{'sec':>6}{'windows':>8}{'EPC ok':>7}{'/truth':>7}{'CPU s':>7}{'x real':>7}"
              f"{'MS/s':>6}{'read':>7}{'cmd':>7}{'rblock':>7}{'noise':>7}{'kernel':>7}{'monitor':>8}"
              f"{'ms/window':>10}")
        # one short run first: the first run in a process pays one-off costs (lazy imports,
        # numpy's first calls) that are no part of the reader's throughput
        warm = os.path.join(d, "warmup")
        make(warm, 0.05, cases[0])
        run_full(warm + ".sigmf-meta")
        for secs in lengths:
            for case in cases:
                base = os.path.join(d, f"{case}_{secs}")
                dur, truth = make(base, secs, case)
                runs = [(False, None, "")] + ([(True, None, " 1by1")] if a.compare else []) + \
                    [(False, float(v), f" L{float(v):g}") for v in (a.latency.split(",") if a.latency else [])] + \
                    ([(False, None, " no kernel")] if a.floor else []) + \
                    ([(False, None, " numpy")] if a.numpy else [])
                replay = KernelReplay()
                for no_batch, latency, suffix in runs:
                    cpu, recs, timer = best_of(a.repeat, base + ".sigmf-meta", no_batch, latency, suffix, replay)
                    tt = dict(timer.totals)
                    tt["rblock"] = tt.get("replies", 0.0) + tt.get("noise", 0.0)
                    read = max(cpu - sum(v for k, v in timer.totals.items()), 0.0)
                    n_win = sum(1 for c in truth["commands"] if c["name"] in ("Query", "QueryRep", "ACK"))
                    n_epc_truth = sum(1 for r in truth["replies"] if r["kind"] == "epc")
                    n_epc = sum(1 for r in recs if getattr(r, "TYPE", "") == "gen2" and r.epc)
                    per = 1e3 * (tt["rblock"] + tt.get("kernel", 0.0)) / max(n_win, 1)
                    name = CASES[case] + suffix
                    print(f"{name:<24}{dur:>6.2f}{n_win:>8}{n_epc:>7}{n_epc_truth:>7}{cpu:>7.2f}{dur / cpu:>7.1f}"
                          f"{dur * CASE_RATE.get(case, 2e6) / 1e6 / cpu:>6.1f}{read:>7.3f}{tt.get('commands', 0):>7.3f}{tt['rblock']:>7.3f}"
                          f"{tt.get('noise', 0):>7.3f}{tt.get('kernel', 0):>7.3f}{tt.get('monitor', 0):>8.3f}"
                          f"{per:>10.2f}")
                    sys.stdout.flush()
                    per_022.append((name, dur, {k: 1e3 * v * 0.22 / dur for k, v in tt.items()}, cpu))
        print("\nper stage, CPU ms per 0.22 s of stream (budget for 40x real time in brackets)")
        cols = ["commands", "monitor", "rblock", "noise", "kernel"]
        head = "".join(f"{c + (' [%g]' % BUDGET_MS[c] if c in BUDGET_MS else ''):>16}" for c in cols)
        print(f"{'capture':<24}{'sec':>6}{head}{'total':>9}")
        for name, dur, ms, cpu in per_022:
            print(f"{name:<24}{dur:>6.2f}" + "".join(f"{ms.get(c, 0.0):>16.2f}" for c in cols)
                  + f"{1e3 * cpu * 0.22 / dur:>9.2f}")
        print("\npeak RSS of a fresh process (1 tag capture):")
        for s_ in rss_lengths:
            base = os.path.join(d, f"mem{s_}")
            dur, _ = make(base, s_, cases[0], seed=5)
            if abs(dur / s_ - 1) > 0.05:          # rounds last a little less than make() assumes
                dur, _ = make(base, s_ * s_ / dur, cases[0], seed=5)
            print(f"  {dur:6.2f} s capture: {peak_rss_mb(base + '.sigmf-meta'):7.1f} MB")
        print("(stage columns: exclusive CPU s; read = file source and graph overhead; rblock includes noise; "
              "ms/window: reply block + kernels per Query/QueryRep/ACK window; 'L0.1': --gen2-latency 0.1, "
              "else the file default of 1.1 s; 'no kernel': the kernels' results replayed; 'numpy': "
              "compiled kernels off)")


if __name__ == "__main__":
    main()
