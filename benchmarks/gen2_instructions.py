"""Instructions executed by ``process --protocol gen2`` per stream second (valgrind), for A/B
comparisons of speed changes on a shared, noisy host.

CPU seconds (``gen2_speed.py``) vary by up to 2x between runs when the host is contended;
the number of instructions a run executes does not (same capture, same code, same hash
seed). Each case is run in two child processes under ``valgrind --tool=callgrind``: one
decodes only a short warm-up capture, the other the warm-up and then the case's capture;
the difference is the instructions of that capture's run alone (imports, start-up and the
first calls cancel). Captures are gen2_speed.py's (``--cases``, same names).

The figure is instructions, not time: it does not see cache misses or SIMD width, and
valgrind runs ~50x slower than native (about 45 s per case for 1 s captures). Compare rows of
one machine and one numpy build.

    python benchmarks/gen2_instructions.py                     # 1tag, 4tags
    python benchmarks/gen2_instructions.py --cases 1tag_8db --seconds 0.5
    python benchmarks/gen2_instructions.py --quick             # 1tag, 0.25 s

Without valgrind it says so and exits 0 (``make bench`` goes on).
"""

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import gen2_speed  # noqa: E402

WARMUP_S = 0.05


def _child(warm_meta: str, meta: str) -> None:
    """Run in the child: decode the warm-up capture, then ``meta`` unless it is "-"."""
    gen2_speed.run_full(warm_meta)
    if meta != "-":
        gen2_speed.run_full(meta)


def instructions(warm_meta: str, meta: str) -> int:
    """Instructions (callgrind's "Collected") of a child that decodes the warm-up capture and
    then ``meta`` ("-": nothing more)."""
    env = dict(os.environ, PYTHONHASHSEED="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    cmd = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable, __file__,
           "--child", warm_meta, meta]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    m = re.search(r"Collected\s*:\s*(\d+)", out.stderr)
    if out.returncode != 0 or m is None:
        raise RuntimeError(f"valgrind run failed: {out.stderr.strip().splitlines()[-1:]}")
    return int(m.group(1))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default="1tag,4tags", help=f"comma-separated, of {', '.join(gen2_speed.CASES)}")
    p.add_argument("--seconds", type=float, default=1.0, help="capture length (s)")
    p.add_argument("--quick", action="store_true", help="the 1tag case, 0.25 s")
    p.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        _child(*a.child)
        return
    if shutil.which("valgrind") is None:
        print("gen2_instructions.py: skipped, valgrind is not installed (apt-get install valgrind)")
        return
    if a.quick:
        a.cases, a.seconds = "1tag", 0.25
    print(f"Gen2 process, instructions per stream second (valgrind callgrind; compiled kernels: "
          f"{gen2_speed.native_status()})")
    print(f"{'capture':<28}{'sec':>6}{'Minstr':>10}{'Minstr/s':>10}")
    with tempfile.TemporaryDirectory() as d:
        for case in a.cases.split(","):
            warm = os.path.join(d, f"warm_{case}")
            gen2_speed.make(warm, WARMUP_S, case)
            base = os.path.join(d, case)
            dur, _ = gen2_speed.make(base, a.seconds, case)
            n0 = instructions(warm + ".sigmf-meta", "-")
            n1 = instructions(warm + ".sigmf-meta", base + ".sigmf-meta")
            mi = (n1 - n0) / 1e6
            print(f"{gen2_speed.CASES[case]:<28}{dur:>6.2f}{mi:>10.1f}{mi / dur:>10.1f}")
            sys.stdout.flush()


if __name__ == "__main__":
    main()
