"""CPU cost per reply window of the batched Gen2 reply kernel (``dsp.gen2.batch.decode_replies``).

The windows are those the reply block hands the kernel on the captures of
``benchmarks/gen2_speed.py`` ("1tag": FM0 40 kHz Query -> RN16 -> ACK -> EPC96 -> QueryRep,
"4tags": 4 tags Q=2 with collisions): the capture is run once through the gen2 flowgraph
with ``decode_replies`` wrapped to record its inputs (carrier-removed windows, links, noise
references, search ranges). The recorded windows of each kind (rn16 / epc) are then fed back
to ``decode_replies`` (with ``fallback=True``: windows the fast path is not confident about
are decoded by ``decode_reply`` inside the call, so their cost is counted) in batches of 30,
90 and 180 windows, one call per kind ("kind") or every kind in one call in stream order
("mixed": the reply block's call, one search pass for RN16 and EPC windows), and the CPU time (``process_time``, one thread) per window is printed,
best of ``--repeat`` passes (noisy on a shared machine: compare rows of the same run).

Columns: us/window over all windows, the same split by kind ("kind" rows only), the fraction of windows the fast
path left to ``decode_reply``, and the number of valid reads (the same for every batch size
if the kernel's result does not depend on batching).

    python benchmarks/gen2_kernel_speed.py               # 0.25 s captures
    python benchmarks/gen2_kernel_speed.py --seconds 1.0
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dsp.gen2 import batch  # noqa: E402
from sdr_reader.gen2 import reply_block  # noqa: E402

from benchmarks.gen2_speed import make, run_full  # noqa: E402


def record_windows(meta):
    """Every window the reply block passes to ``decode_replies`` on capture ``meta``:
    {kind: [(x, link, noise_ref, search_s), ...]} plus the common keyword arguments."""
    calls = {}
    kw = {}
    orig = reply_block.decode_replies

    def spy(xs, rate, links, kind, noise_refs, search_s=None, **k):
        links_l = list(links) if isinstance(links, (list, tuple)) else [links] * len(xs)
        kinds = [kind] * len(xs) if isinstance(kind, str) else list(kind)
        ss = search_s if search_s is not None else [None] * len(xs)
        for x, lk, kd, nr, s in zip(xs, links_l, kinds, noise_refs, ss):
            calls.setdefault(kd, []).append((x, lk, nr, s))
            calls.setdefault("mixed", []).append((x, lk, nr, s, kd))
        kw.update(k, rate=rate)
        return orig(xs, rate, links, kind, noise_refs, search_s=search_s, **k)

    reply_block.decode_replies = spy
    try:
        run_full(meta)
    finally:
        reply_block.decode_replies = orig
    return calls, kw


def run_batches(calls, kw, size, mixed=False):
    """(CPU s per kind, fallback windows, valid reads) of decoding every recorded window in
    batches of ``size`` windows of one kind, or (``mixed``) of the windows in the order the
    reply block met them, every kind in one call (as the reply block calls it)."""
    rate = kw["rate"]
    opts = {k: v for k, v in kw.items() if k not in ("rate", "fallback")}
    cpu, n_fb, n_valid = {}, 0, 0
    for kind, items in calls.items():
        if (kind == "mixed") != mixed:
            continue
        t = 0.0
        for k in range(0, len(items), size):
            part = items[k:k + size]
            xs = [p[0] for p in part]
            kinds = [p[4] for p in part] if mixed else kind
            args = (xs, rate, [p[1] for p in part], kinds, [p[2] for p in part])
            t0 = time.process_time()
            res = batch.decode_replies(*args, search_s=[p[3] for p in part], fallback=True, **opts)
            t += time.process_time() - t0
            fast = batch.decode_replies(*args, search_s=[p[3] for p in part], fallback=False, **opts)
            n_fb += sum(r is None for r in fast)
            n_valid += sum(bool(r is not None and r.valid) for r in res)
        cpu[kind] = t
    return cpu, n_fb, n_valid


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=0.25)
    p.add_argument("--cases", default="1tag,4tags")
    p.add_argument("--sizes", default="30,90,180")
    p.add_argument("--repeat", type=int, default=3, help="passes per row (best CPU time kept)")
    p.add_argument("--quick", action="store_true", help="one batch size (90), one pass per row")
    a = p.parse_args(argv)
    if a.quick:
        a.sizes, a.repeat = "90", 1
    sizes = [int(s) for s in a.sizes.split(",")]
    print("Gen2 reply kernel (decode_replies, fallback included), CPU us per window, one thread "
          "(noisy under contention)")
    print(f"{'capture':<8}{'batch':>6}{'calls':>7}{'windows':>8}{'us/window':>10}{'rn16 us':>9}{'epc us':>8}"
          f"{'fallback':>9}{'valid':>6}")
    with tempfile.TemporaryDirectory() as d:
        for case in a.cases.split(","):
            base = os.path.join(d, case)
            make(base, a.seconds, case)
            calls, kw = record_windows(base + ".sigmf-meta")
            n_win = len(calls.get("mixed", ()))
            for size in sizes:
                for mixed in (False, True):
                    best = None
                    for _ in range(max(a.repeat, 1)):
                        cpu, n_fb, n_valid = run_batches(calls, kw, size, mixed)
                        if best is None or sum(cpu.values()) < sum(best[0].values()):
                            best = (cpu, n_fb, n_valid)
                    cpu, n_fb, n_valid = best
                    per = {k: 1e6 * cpu[k] / max(len(calls[k]), 1) for k in cpu}
                    print(f"{case:<8}{size:>6}{'mixed' if mixed else 'kind':>7}{n_win:>8}"
                          f"{1e6 * sum(cpu.values()) / max(n_win, 1):>10.1f}"
                          f"{per.get('rn16', float('nan')):>9.1f}{per.get('epc', float('nan')):>8.1f}"
                          f"{n_fb / max(n_win, 1):>9.1%}{n_valid:>6}")
                sys.stdout.flush()


if __name__ == "__main__":
    main()
