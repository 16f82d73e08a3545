"""Throughput and memory of the front end: read + DC removal + decimation by 5.

    python benchmarks/throughput.py                 # 10 s and 100 s captures at 2 MS/s
    python benchmarks/throughput.py --seconds 1     # quick (1 s and 10 s)
    python benchmarks/throughput.py --kernels       # each dsp kernel vs its scipy baseline

Writes two cf32_le SigMF captures (``--seconds`` and ``--factor`` times longer) of a 2 MS/s
carrier-leakage-plus-noise signal into a temporary directory, then, for each chain and each
capture, runs ``open_capture(...).chunks()`` through a Flowgraph of ``sdr_reader.blocks`` in a
*fresh subprocess* pinned to one CPU core with BLAS limited to one thread, and prints:

* throughput in MS/s of input samples (best of ``--repeat`` runs) by wall clock, as x real
  time, and by the process's CPU time (robust to other processes sharing the core),
* peak RSS of that subprocess (``VmHWM``, see benchmarks/memory.py), and the peak
  RSS difference between the long and the short capture (target: < 20 MB, i.e. memory does
  not grow with the capture length).

Chains: ``read`` (reading alone), ``dc+polyphase`` (DCRemover 1 ms -> Decimator(5), 40-tap
polyphase lowpass), ``dc+boxcar`` (DCRemover -> BoxcarDecimator(5)). The captures were just
written, so reads come from the page cache. Timings are noisy on a shared machine: run it
when the machine is idle for figures to quote. Temporary files are removed at the end.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.memory import peak_rss_mb  # noqa: E402

CHAINS = ("read", "dc+polyphase", "dc+boxcar")
ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


# --------------------------------------------------------------------------- capture writing
def write_capture(base: Path, seconds: float, rate: float) -> Path:
    """Write a cf32_le SigMF capture of ``seconds`` in 1 s pieces (constant memory)."""
    import numpy as np

    from drivers.sigmf import SigMFWriter

    rng = np.random.default_rng(1)
    n1 = int(rate)
    noise = (0.05 * (rng.standard_normal(n1) + 1j * rng.standard_normal(n1))).astype(np.complex64)
    w = SigMFWriter(base, rate=rate, datatype="cf32_le", center_freq=915e6, datetime_utc=1.7e9)
    n_total = int(round(seconds * rate))
    k = 0
    while w.n_written < n_total:
        n = min(n1, n_total - w.n_written)
        leak = np.complex64(0.6 * np.exp(1j * 0.3 * k))  # carrier leakage, changing each second
        w.write(noise[:n] + leak)
        k += 1
    w.close()
    return w.meta_path


# --------------------------------------------------------------------------- measuring (child)
def _pin_one_core() -> str:
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})
        return str(cpus[-1])
    except (AttributeError, OSError):
        return "unpinned"


def measure(meta: str, chain: str, chunk: int, repeat: int) -> dict:
    """Run ``chain`` over the capture ``repeat`` times in this process; report best speed."""
    import numpy as np  # noqa: F401  (import cost outside the timing)

    from drivers.capture import open_capture
    from sdr_reader.blocks import BoxcarDecimator, DCRemover, Decimator
    from sdr_reader.runtime import FunctionSink, Flowgraph, Stream

    cpu = _pin_one_core()
    rss_base = peak_rss_mb() * 1024
    best = best_cpu = None
    n_in = n_out = 0
    for _ in range(repeat):
        src = open_capture(meta, chunk_samples=chunk)
        counted = [0]

        def count(c, counted=counted):
            counted[0] += len(c.data)

        t0, c0 = time.perf_counter(), time.process_time()
        if chain == "read":
            for c in src.chunks():
                count(c)
            src.close()
        else:
            fg = Flowgraph(src)
            decim = Decimator(5) if chain == "dc+polyphase" else BoxcarDecimator(5)
            last = fg.chain(DCRemover(time_constant_s=1e-3), decim)
            fg.connect(last, FunctionSink(count, Stream(np.complex64)))
            fg.run()
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        best = dt if best is None else min(best, dt)
        best_cpu = dc if best_cpu is None else min(best_cpu, dc)
        n_in, n_out = src.n_samples, counted[0]
    peak = peak_rss_mb() * 1024  # KiB
    return {"chain": chain, "n_in": n_in, "n_out": n_out, "seconds": best, "cpu_seconds": best_cpu, "rate": float(src.rate),
            "peak_rss_kib": peak, "rss_after_import_kib": rss_base, "cpu": cpu}


def _child(meta: Path, chain: str, chunk: int, repeat: int) -> dict:
    env = dict(os.environ, **ONE_THREAD)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--measure", str(meta), "--chain", chain,
           "--chunk", str(chunk), "--repeat", str(repeat)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"benchmark child failed ({chain}, {meta.name}):\n{out.stderr.strip()}")
    return json.loads(out.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- kernels
def kernel_table(chunk: int, n_chunks: int = 48, repeat: int = 3) -> None:
    """CPU-time MS/s of each streaming kernel on complex64 chunks, next to the one-shot scipy
    or numpy operation it replaces (run in a pinned child with BLAS on one thread)."""
    import numpy as np
    from scipy import signal

    from dsp.dc import DCTracker
    from dsp.envelope import Envelope, MovingAverage
    from dsp.filters import BoxcarDecimator, Decimator, FirFilter, Resampler, lowpass_taps
    from dsp.nco import FrequencyShift

    cpu = _pin_one_core()
    rng = np.random.default_rng(0)
    n = chunk * n_chunks
    x = (rng.standard_normal(n) + 1j * rng.standard_normal(n)).astype(np.complex64)

    def streamed(make):
        best = None
        for _ in range(repeat):
            k = make()
            c0 = time.process_time()
            for i in range(0, n, chunk):
                k.process(x[i:i + chunk])
            dt = time.process_time() - c0
            best = dt if best is None else min(best, dt)
        return n / best / 1e6

    def oneshot(fn):
        best = None
        for _ in range(repeat):
            c0 = time.process_time()
            fn()
            dt = time.process_time() - c0
            best = dt if best is None else min(best, dt)
        return n / best / 1e6

    h25, h255, h40 = signal.firwin(25, 0.2), signal.firwin(255, 0.05), lowpass_taps(5)
    t = np.arange(n)
    rows = [
        ("FirFilter 25 taps (gemm)", lambda: FirFilter(h25), "lfilter", lambda: signal.lfilter(h25, 1, x)),
        ("FirFilter 255 taps (fft)", lambda: FirFilter(h255), "lfilter", lambda: signal.lfilter(h255, 1, x)),
        ("Decimator /5, 40 taps", lambda: Decimator(h40, 5), "upfirdn", lambda: signal.upfirdn(h40, x, 1, 5)),
        ("Resampler 3/2, 48 taps", lambda: Resampler(lowpass_taps(2, 3), 3, 2), "upfirdn",
         lambda: signal.upfirdn(lowpass_taps(2, 3), x, 3, 2)),
        ("BoxcarDecimator /5", lambda: BoxcarDecimator(5), "reshape-sum", lambda: x[: n - n % 5].reshape(-1, 5).sum(1)),
        ("DCTracker 1024-blocks", lambda: DCTracker(2000), "x - mean", lambda: x - x.mean()),
        ("FrequencyShift", lambda: FrequencyShift(123456.7, 2e6), "x*exp(j..)",
         lambda: x * np.exp(2j * np.pi * 0.0617 * t).astype(np.complex64)),
        ("MovingAverage 16 (fir)", lambda: MovingAverage(16), "lfilter",
         lambda: signal.lfilter(np.ones(16) / 16, 1, x)),
        ("MovingAverage 256 (cumsum)", lambda: MovingAverage(256), "lfilter",
         lambda: signal.lfilter(np.ones(256) / 256, 1, x)),
        ("Envelope |x|", lambda: Envelope(), "np.abs", lambda: np.abs(x)),
    ]
    print(f"streaming kernels, complex64, chunks of {chunk}, {n} samples, CPU-time MS/s, core {cpu}, "
          f"BLAS 1 thread\n")
    print(f"{'kernel':<28} {'MS/s':>8}   {'one-shot baseline':<18} {'MS/s':>8}")
    for name, make, bname, base in rows:
        print(f"{name:<28} {streamed(make):>8.0f}   {bname:<18} {oneshot(base):>8.0f}", flush=True)


# --------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="short capture length, s (default 10)")
    ap.add_argument("--factor", type=int, default=10, help="long capture = factor x short (default 10)")
    ap.add_argument("--rate", type=float, default=2e6, help="sample rate, S/s (default 2e6)")
    ap.add_argument("--chunk", type=int, default=65536, help="samples per chunk (default 65536)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement, best kept (default 3)")
    ap.add_argument("--chains", default=",".join(CHAINS), help=f"comma-separated subset of {CHAINS}")
    ap.add_argument("--kernels", action="store_true", help="print per-kernel speeds instead")
    ap.add_argument("--measure", help=argparse.SUPPRESS)
    ap.add_argument("--chain", help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true", help="a short run (make bench)")
    a = ap.parse_args(argv)
    if a.quick:
        a.seconds, a.factor, a.repeat = 1.0, 4, 1
    if a.measure:
        print(json.dumps(measure(a.measure, a.chain, a.chunk, a.repeat)))
        return 0
    if a.kernels:
        if os.environ.get("OPENBLAS_NUM_THREADS") != "1":  # re-run with BLAS on one thread
            env = dict(os.environ, **ONE_THREAD)
            return subprocess.call([sys.executable, str(Path(__file__).resolve()), "--kernels",
                                    "--chunk", str(a.chunk), "--repeat", str(a.repeat)], env=env)
        kernel_table(a.chunk, repeat=a.repeat)
        return 0
    chains = [c for c in a.chains.split(",") if c]
    bad = [c for c in chains if c not in CHAINS]
    if bad or a.seconds <= 0 or a.factor < 1 or a.rate <= 0 or a.chunk < 1:
        ap.error(f"bad arguments (unknown chains: {bad})" if bad else "lengths, rate and chunk must be positive")

    tmp = Path(tempfile.mkdtemp(prefix="sdr-reader-bench-"))
    try:
        caps = []
        for label, secs in (("short", a.seconds), ("long", a.seconds * a.factor)):
            t0 = time.perf_counter()
            meta = write_capture(tmp / label, secs, a.rate)
            size = (tmp / f"{label}.sigmf-data").stat().st_size / 1e6
            print(f"wrote {secs:g} s capture ({size:.0f} MB cf32) in {time.perf_counter() - t0:.1f} s",
                  flush=True)
            caps.append((label, secs, meta))
        rows = {}
        print(f"\nread + DC removal + decimate by 5; {a.rate / 1e6:g} MS/s cf32_le SigMF, chunk {a.chunk}, "
              f"one core, BLAS 1 thread, best of {a.repeat}, fresh process per run set\n")
        print(f"{'chain':<14} {'capture':>8} {'samples':>11} {'wall s':>8} {'MS/s':>8} {'x real':>8} "
              f"{'cpu s':>8} {'MS/s cpu':>9} {'peak RSS MB':>12}")
        for chain in chains:
            for label, secs, meta in caps:
                r = _child(meta, chain, a.chunk, a.repeat)
                rows[(chain, label)] = r
                msps = r["n_in"] / r["seconds"] / 1e6
                cpu = r["n_in"] / max(r["cpu_seconds"], 1e-9) / 1e6
                print(f"{chain:<14} {secs:>7g}s {r['n_in']:>11d} {r['seconds']:>8.3f} {msps:>8.1f} "
                      f"{msps * 1e6 / r['rate']:>7.0f}x {r['cpu_seconds']:>8.3f} {cpu:>9.1f} "
                      f"{r['peak_rss_kib'] / 1024:>12.1f}")
        print(f"\npeak RSS, long minus short capture (target < 20 MB):")
        worst = 0.0
        for chain in chains:
            d = (rows[(chain, "long")]["peak_rss_kib"] - rows[(chain, "short")]["peak_rss_kib"]) / 1024
            worst = max(worst, d)
            print(f"  {chain:<14} {d:+8.1f} MB  {'ok' if d < 20 else 'OVER TARGET'}")
        print(f"\ncpu: pinned to core {rows[(chains[0], 'short')]['cpu']}. 'MS/s' is input samples per wall-clock "
              f"second, 'MS/s cpu' per second of this\nprocess's CPU time (what one core sustains when it is "
              f"not shared); both are noisy when other processes share the machine.")
        return 0 if worst < 20 else 1
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
