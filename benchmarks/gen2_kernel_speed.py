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
    python benchmarks/gen2_kernel_speed.py --baseline HEAD~3 --sizes 180   # A/B, interleaved

``--baseline REV``: the kernel of git revision REV (``dsp/gen2`` and ``dsp/crc.py`` of that
commit, imported from a temporary package) decodes the same batches, alternating with the
working tree's call by call (A = REV, B = working tree, each best of ``--repeat``), and the rows
also count the windows whose decision (status, kind, payload, PC, CRC, collided) differs and the
largest relative change of the fitted channel h.
"""

import argparse
import importlib
import os
import subprocess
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


def load_baseline(rev, tmp):
    """``dsp.gen2.batch`` of git revision ``rev`` as an importable module (a copy of that
    revision's ``dsp/gen2`` and ``dsp/crc.py`` under a temporary package name)."""
    repo = Path(__file__).resolve().parents[1]
    pkg = Path(tmp) / "_gen2_baseline"
    (pkg / "gen2").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")

    def show(path):
        return subprocess.run(["git", "-C", str(repo), "show", f"{rev}:{path}"], check=True,
                              capture_output=True).stdout
    names = subprocess.run(["git", "-C", str(repo), "ls-tree", "--name-only", rev, "dsp/gen2/"], check=True,
                           capture_output=True, text=True).stdout.split()
    for name in names:
        if name.endswith(".py"):
            (pkg / "gen2" / Path(name).name).write_bytes(show(name))
    (pkg / "crc.py").write_bytes(show("dsp/crc.py"))
    sys.path.insert(0, str(tmp))
    return importlib.import_module("_gen2_baseline.gen2.batch")


DECISION_FIELDS = ("status", "kind", "epc", "rn16", "pc", "crc_ok", "collided")


def run_ab(calls, kw, size, base, mixed=False):
    """CPU s per kind of ``base`` (A) and the working tree (B) on the same batches, calls
    alternating; plus (decision differences, max relative |h| change)."""
    rate = kw["rate"]
    opts = {k: v for k, v in kw.items() if k not in ("rate", "fallback")}
    cpu = {"A": {}, "B": {}}
    n_diff, dh = 0, 0.0
    for kind, items in calls.items():
        if (kind == "mixed") != mixed:
            continue
        for m in cpu:
            cpu[m][kind] = 0.0
        for k in range(0, len(items), size):
            part = items[k:k + size]
            kinds = [p[4] for p in part] if mixed else kind
            args = ([p[0] for p in part], rate, [p[1] for p in part], kinds, [p[2] for p in part])
            res = {}
            for m, mod in (("A", base), ("B", batch)):
                t0 = time.process_time()
                res[m] = mod.decode_replies(*args, search_s=[p[3] for p in part], fallback=True, **opts)
                cpu[m][kind] += time.process_time() - t0
            for ra, rb in zip(res["A"], res["B"]):
                da, db = ra.__dict__, rb.__dict__
                n_diff += any(da.get(f) != db.get(f) for f in DECISION_FIELDS)
                ha, hb = da.get("h"), db.get("h")
                if ha is not None and hb is not None and abs(ha) > 0:
                    dh = max(dh, abs(ha - hb) / abs(ha))
    return cpu, n_diff, dh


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
    p.add_argument("--baseline", metavar="REV", help="also time git revision REV's kernel, interleaved (A/B)")
    a = p.parse_args(argv)
    if a.quick:
        a.sizes, a.repeat = "90", 1
    sizes = [int(s) for s in a.sizes.split(",")]
    with tempfile.TemporaryDirectory() as d:
        if a.baseline:
            ab_main(a, sizes, d, load_baseline(a.baseline, d))
            return
        print("Gen2 reply kernel (decode_replies, fallback included), CPU us per window, one thread "
              "(noisy under contention)")
        print(f"{'capture':<8}{'batch':>6}{'calls':>7}{'windows':>8}{'us/window':>10}{'rn16 us':>9}{'epc us':>8}"
              f"{'fallback':>9}{'valid':>6}")
        for case, calls, kw, n_win, size, mixed in _rows(a, sizes, d):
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


def _rows(a, sizes, d):
    """(case, calls, kw, windows, batch size, mixed) of every table row: each case's capture
    written and its reply windows recorded once, then every batch size x call form."""
    for case in a.cases.split(","):
        base = os.path.join(d, case)
        make(base, a.seconds, case)
        calls, kw = record_windows(base + ".sigmf-meta")
        n_win = len(calls.get("mixed", ()))
        for size in sizes:
            for mixed in (False, True):
                yield case, calls, kw, n_win, size, mixed


def ab_main(a, sizes, d, base):
    """The A/B table: per capture, batch size and call kind, A (the baseline) and B (the
    working tree) us per window, best of --repeat interleaved passes."""
    print(f"A = {a.baseline}, B = working tree; CPU us per window, best of {a.repeat} interleaved passes "
          "(noisy under contention)")
    print(f"{'capture':<8}{'batch':>6}{'calls':>7}{'windows':>8}{'A us':>8}{'B us':>8}{'B/A':>6}"
          f"{'A rn16':>8}{'B rn16':>8}{'A epc':>8}{'B epc':>8}{'differ':>7}{'max dh':>9}")
    for case, calls, kw, n_win, size, mixed in _rows(a, sizes, d):
        best = {"A": None, "B": None}
        n_diff, dh = 0, 0.0
        for _ in range(max(a.repeat, 1)):
            cpu, nd, dhh = run_ab(calls, kw, size, base, mixed)
            n_diff, dh = max(n_diff, nd), max(dh, dhh)
            for m in best:
                if best[m] is None or sum(cpu[m].values()) < sum(best[m].values()):
                    best[m] = cpu[m]
        us = {m: 1e6 * sum(best[m].values()) / max(n_win, 1) for m in best}
        per = {m: {k: 1e6 * best[m][k] / max(len(calls[k]), 1) for k in best[m]} for m in best}
        print(f"{case:<8}{size:>6}{'mixed' if mixed else 'kind':>7}{n_win:>8}{us['A']:>8.1f}{us['B']:>8.1f}"
              f"{us['B'] / max(us['A'], 1e-9):>6.2f}"
              f"{per['A'].get('rn16', float('nan')):>8.1f}{per['B'].get('rn16', float('nan')):>8.1f}"
              f"{per['A'].get('epc', float('nan')):>8.1f}{per['B'].get('epc', float('nan')):>8.1f}"
              f"{n_diff:>7}{dh:>9.1e}")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
