"""Common localization bench: every method on the same seeded scenes.

    python benchmarks/localization.py [--quick] [--seed N] [--scenes los2d,library3d,...]

Methods: ``ml``, ``ml-wall`` (known wall planes), ``ml-wall-est`` (the wall unknown: one shared
wall estimated from all tags' reads, then per-tag known-wall ML with it; runtime per tag
includes the LoS pass and the wall search divided over the tags; notes give the wall's
position and angle errors), ``rdpf1``/``rdpf2`` (particle filter +
ML refinement; ``+wall``: then the known-wall refinement), ``rdpf1-raw`` (the seed's particle
mean alone), ``rdpf2-seed`` (the seed's plain mean over theta, no refinement), ``relock``,
``backpos``, ``hologram``. Prints one table row per (scene, method): n tags, n_ok (finite estimates), MAE, RMSE,
median, 90th percentile (metres; degrees for DoA rows), mean runtime per tag, notes. Scenes
(``sdr_reader.localization.scene``): los2d (seed's 2D line of sight, sigma 0.1 rad, 300
reads), los2d-sparse (read spacing 6-14 cm > lambda/8), los2d-hop (4 channels, unknown
offset per channel, 12-bit phase), los2d-robust (3 % outliers, 5 % theta/theta+pi flips,
12-bit phase), bookshelf (15 tags, back wall + 10 scatterers), library3d
(70 tags, 3 antennas at 1.06/1.46/1.86 m with independent offsets, reflecting back wall,
1 % outliers), the RDPF1 runtime check (1e5 particles x 300 reads) and the AdaRF real data
(along-rail error). Rows from ``sdr_reader.localization.bench_multistatic.run`` and
``bench_wall.run`` are appended when those modules exist. Runtimes (s/tag) are CPU seconds of
this process with single-threaded BLAS (the machine is shared, so wall-clock is noisier).
"""

import argparse
import math
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # "one core" figures: single-threaded BLAS
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdr_reader.commands.localize import estimate_reads  # noqa: E402
from sdr_reader.localization import metrics, rdpf, scene  # noqa: E402
from sdr_reader.localization.reads import make_problem  # noqa: E402

METHODS = {
    "los2d": ["ml", "rdpf1-raw", "rdpf1", "rdpf2-seed", "rdpf2", "relock", "backpos", "hologram"],
    "los2d-sparse": ["ml", "rdpf1-raw", "rdpf1", "rdpf2", "relock", "backpos", "hologram"],
    "los2d-hop": ["ml", "rdpf2", "relock", "backpos", "hologram"],
    "los2d-robust": ["ml", "rdpf1-raw", "rdpf1", "relock", "backpos", "hologram"],
    "bookshelf": ["ml", "ml-wall", "rdpf1-raw", "rdpf1", "rdpf2", "relock", "backpos", "hologram"],
    "library3d": ["ml", "ml-wall", "ml-wall-est", "rdpf1", "rdpf1+wall", "hologram", "relock", "backpos"],
}
QUICK_SKIP = {"rdpf2-seed"}


def _run_raw(prob, kind, sc: scene.Scene, seed):
    rng = np.random.default_rng(seed)
    if kind == "rdpf1-raw":
        return rdpf.rdpf1(prob, 100000, sigma_m=sc.sigma_m, rng=rng).x
    if kind == "rdpf2-seed":
        return rdpf.rdpf2(prob, 10000, sigma_m=sc.sigma_m, combine="mean", rng=rng).x
    raise KeyError(kind)


def run_scene(name: str, seed: int, quick: bool) -> List[Dict]:
    sc = scene.scene_by_name(name, seed, quick)
    groups_note = "offsets per antenna x channel" if sc.per_channel else "offsets per antenna"
    rows = []
    errs_by: Dict[str, List[float]] = {}
    for method in METHODS[name]:
        if quick and method in QUICK_SKIP:
            continue
        if method == "ml-wall-est":
            rows.append(wall_estimated_row(sc, seed, groups_note))
            continue
        errs, times, axis, unrel = [], [], [], 0
        for epc in sc.reads.epcs():
            tr = sc.reads.for_epc(epc)
            t = sc.truth[epc]
            t0 = time.process_time()
            if method.endswith("-raw") or method == "rdpf2-seed":
                prob = make_problem(tr, sc.boxes[epc], groups="antenna_channel" if sc.per_channel else "antenna")
                x = _run_raw(prob, method, sc, seed)
            else:
                base, _, extra = method.partition("+")
                row = estimate_reads(tr, sc.boxes[epc], base, sigma_m=sc.sigma_m,
                                     walls=sc.walls if (extra == "wall" or base == "ml-wall") else (), seed=seed)
                x = np.array([np.nan if row[k] is None else row[k] for k in ("x", "y", "z")])
                unrel += 0 if row["reliable"] else 1
            times.append(time.process_time() - t0)
            errs.append(float(np.linalg.norm(x - t)))
            axis.append(np.abs(x - t))
        s = metrics.summarize(errs, times)
        ax = np.nanmean(np.array(axis), axis=0)
        note = "%s; axis MAE x/y/z %.3f/%.3f/%.3f" % (groups_note, ax[0], ax[1], ax[2])
        if unrel:
            note += "; %d flagged unreliable" % unrel
        rows.append(dict(scene=name, method=method, n=s["n"], n_ok=s["n_ok"], mae_m=s["mae"], rmse=s["rmse"],
                         median=s["median"], p90=s["p90"], runtime_s=s["runtime_s"], notes=note))
        errs_by[method] = errs
    return rows


def wall_estimated_row(sc: scene.Scene, seed: int, groups_note: str) -> Dict:
    """The scene with its wall unknown: estimate_shared_wall over all tags, then ml-wall per tag."""
    from sdr_reader.commands.localize import estimate_shared_wall, wall_record
    epcs = sc.reads.epcs()
    t0 = time.process_time()
    est, los = estimate_shared_wall(sc.reads, sc.boxes, seed=seed)
    shared = time.process_time() - t0
    rec = wall_record(est)
    errs, times, axis, unrel = [], [], [], 0
    for epc in epcs:
        t1 = time.process_time()
        row = estimate_reads(sc.reads.for_epc(epc), sc.boxes[epc], "ml-wall",
                             walls=[est.wall] if rec["supported"] else (), seed=seed, los=los.get(epc))
        times.append(time.process_time() - t1 + shared / len(epcs))
        x = np.array([np.nan if row[k] is None else row[k] for k in ("x", "y", "z")])
        errs.append(float(np.linalg.norm(x - sc.truth[epc])))
        axis.append(np.abs(x - sc.truth[epc]))
        unrel += 0 if row["reliable"] else 1
    s = metrics.summarize(errs, times)
    ax = np.nanmean(np.array(axis), axis=0)
    tw = sc.walls[0]
    centre = np.mean([sc.truth[e] for e in epcs], axis=0)
    note = ("%s; wall estimated from %d tags in %.1f s: position error %.3f m, angle error %.2f deg, Gamma %.2f "
            "(true %.2f)%s; axis MAE x/y/z %.3f/%.3f/%.3f" % (
                groups_note, len(est.tags), est.runtime_s, est.distance_error(tw, centre), est.angle_error_deg(tw),
                est.wall.gamma, float(np.real(tw.gamma)), "" if rec["supported"] else " NOT SUPPORTED (LoS kept)",
                ax[0], ax[1], ax[2]))
    if unrel:
        note += "; %d flagged unreliable" % unrel
    return dict(scene=sc.name, method="ml-wall (wall estimated)", n=s["n"], n_ok=s["n_ok"], mae_m=s["mae"],
                rmse=s["rmse"], median=s["median"], p90=s["p90"], runtime_s=s["runtime_s"], notes=note)


def runtime_rdpf1(seed: int, repeats: int = 3) -> Dict:
    """RDPF1 alone: 1e5 particles x 300 reads per tag (2D LoS, z fixed, one offset)."""
    sc = scene.los_line_2d(seed, n_tags=repeats)
    ts, wall = [], []
    for epc in sc.reads.epcs():
        prob = make_problem(sc.reads.for_epc(epc), sc.boxes[epc])
        t0 = time.process_time()
        w0 = time.perf_counter()
        rdpf.rdpf1(prob, 100000, sigma_m=sc.sigma_m, seed=seed)
        ts.append(time.process_time() - t0)
        wall.append(time.perf_counter() - w0)
    return dict(scene="runtime", method="rdpf1 1e5x300", n=len(ts), n_ok=len(ts), mae_m=float("nan"),
                rmse=float("nan"), median=float(np.median(ts)), p90=float(np.max(ts)), runtime_s=float(np.mean(ts)),
                notes="median/p90 columns: CPU seconds (median, max); wall-clock mean %.3f s" % np.mean(wall))


def realdata_rows(seed: int) -> List[Dict]:
    base = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "rfid_loc_adarf_D1test" / "181218-01-50-8"
    if not base.is_dir():
        return []
    from sdr_reader.localization import reads as R
    rd = R.import_adarf(str(base))
    ag, _ = R.aggregate(rd)
    truth = {"100000000000000000000001": 0.30, "100000000000000000000002": 0.50, "100000000000000000000003": 0.70}
    rows = []
    for label, box in (("range free", (0.0, 1.0, 0.3, 1.5, 0.0, 0.0)), ("range 0.88 (config)", (0.0, 1.0, 0.88, 0.88, 0.0, 0.0))):
        for method in ("ml", "rdpf1", "hologram", "relock"):
            errs, ts = [], []
            for epc, xt in truth.items():
                t0 = time.process_time()
                row = estimate_reads(ag.for_epc(epc), box, method, seed=seed)
                ts.append(time.process_time() - t0)
                errs.append(abs(row["x"] - xt) if row["x"] is not None else float("nan"))
            s = metrics.summarize(errs, ts)
            rows.append(dict(scene="adarf-D1 (x)", method=method, n=3, n_ok=s["n_ok"], mae_m=s["mae"], rmse=s["rmse"],
                             median=s["median"], p90=s["p90"], runtime_s=s["runtime_s"],
                             notes="%s; along-rail |dx| per tag %s" % (label, "/".join("%.3f" % e for e in errs))))
    return rows


def external_rows(seed: int, quick: bool) -> List[Dict]:
    rows = []
    for mod in ("bench_multistatic", "bench_wall"):
        try:
            m = __import__("sdr_reader.localization." + mod, fromlist=["run"])
        except ImportError as e:
            rows.append(dict(scene=mod, method="-", n=0, n_ok=0, mae_m=float("nan"), rmse=float("nan"),
                             median=float("nan"), p90=float("nan"), runtime_s=float("nan"),
                             notes="not available (%s)" % e))
            continue
        try:
            rows.extend(m.run(seed, quick))
        except Exception as e:  # report, keep the rest of the table
            rows.append(dict(scene=mod, method="-", n=0, n_ok=0, mae_m=float("nan"), rmse=float("nan"),
                             median=float("nan"), p90=float("nan"), runtime_s=float("nan"),
                             notes="failed: %s: %s" % (type(e).__name__, e)))
    return rows


def _f(v, w=7, p=4):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-".rjust(w)
    return ("%" + str(w) + "." + str(p) + "f") % v


def print_table(rows: List[Dict]) -> None:
    print("%-18s %-22s %4s %4s %8s %8s %8s %8s %9s  %s" % ("scene", "method", "n", "ok", "MAE", "RMSE", "median",
                                                          "p90", "cpu s/tag", "notes"))
    for r in rows:
        mae = r.get("mae_m", r.get("mae_deg"))
        unit = "" if "mae_m" in r else " (deg)"
        print("%-18s %-22s %4d %4s %8s %8s %8s %8s %9s  %s%s" % (
            str(r["scene"])[:18], str(r["method"])[:22], int(r.get("n", 0)), str(r.get("n_ok", "")),
            _f(mae, 8), _f(r.get("rmse"), 8), _f(r.get("median"), 8), _f(r.get("p90"), 8),
            _f(r.get("runtime_s"), 9, 3), r.get("notes", ""), unit))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a quarter of the tags, skip slow variants")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", default="los2d,los2d-sparse,los2d-hop,los2d-robust,bookshelf,library3d,runtime,realdata,external")
    a = ap.parse_args(argv)
    want = a.scenes.split(",")
    rows: List[Dict] = []
    for name in METHODS:
        if name in want:
            rows.extend(run_scene(name, a.seed, a.quick))
            print_table(rows[-len(METHODS[name]):] if False else [r for r in rows if r["scene"] == name])
            sys.stdout.flush()
    if "runtime" in want:
        rows.append(runtime_rdpf1(a.seed))
    if "realdata" in want:
        rows.extend(realdata_rows(a.seed))
    if "external" in want:
        rows.extend(external_rows(a.seed, a.quick))
    print("\n== all results (seed %d%s)" % (a.seed, ", quick" if a.quick else ""))
    print_table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
