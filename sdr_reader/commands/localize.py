"""``sdr-reader localize``: phase-based tag localization from reads (one estimate per EPC).

    sdr-reader localize READS --search xmin,xmax,ymin,ymax,zmin,zmax --out estimates.jsonl
                        [--method ml|ml-wall|rdpf1|rdpf2|relock|backpos|hologram]
                        [--calibration FILE] [--phase-sign +|-] [--poses FILE] [--truth FILE]
                        [--plot FILE.png]
    sdr-reader localize multistatic ...   (sdr_reader.commands.localize_multistatic)
    sdr-reader localize wall ...          (sdr_reader.commands.localize_wall)

READS: JSON Lines (gen2 records or minimal reads), an AdaRF CSV directory/file, or an
Impinj/LLRP CSV (``--format llrp --hop-table ...``). Output: one JSON object per EPC with
``epc``, ``x``, ``y``, ``z`` (m, local frame; null when no estimate), ``method``,
``n_reads``, ``sigma_x/y/z`` (m, 1-sigma from the covariance), ``cov`` (3x3, m^2),
``quality`` (0..1), ``reliable``, ``residual_rms_rad``, ``runtime_s`` and ``notes``;
``error_m`` when ``--truth`` is given. The default method ``ml`` (global profile-likelihood
search + local ML with per-antenna offsets; ``ml-wall`` when known reflecting planes are given
with ``--wall``) is the most accurate on the common bench (benchmarks/localization.py).

``--method ml-wall`` without ``--wall`` estimates ONE unknown reflecting plane shared by all
tags (:mod:`sdr_reader.localization.wall_estimate`): per-tag LoS ML first, then a coarse
search over the wall's distance (and azimuth) scored by the tags' wall-model likelihoods, a
joint least-squares fit of the wall with the search tags, then per-tag known-wall ML with the
estimated wall. The wall is logged and recorded in every row (``wall``: point, normal,
``estimated``); when it does not explain the reads clearly better than line of sight the
LoS estimates are kept (note "wall not supported"). Needs several tags (>= 3 advisable).
"""

import argparse
import csv
import json
import math
import os
import time
from typing import Dict, List, Optional

import numpy as np

from ..errors import InputError

HELP = "locate tags from phase reads (RDPF, ML, ReLock, BackPos, hologram); 'multistatic'/'wall' subfamilies"

METHODS = ("ml", "ml-wall", "rdpf1", "rdpf2", "relock", "backpos", "hologram")
SUBFAMILIES = {"multistatic": "sdr_reader.commands.localize_multistatic",
               "wall": "sdr_reader.commands.localize_wall"}


def _add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--search", metavar="XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX",
                   help="search box in metres (required); ZMIN == ZMAX fixes z (2D)")
    p.add_argument("--out", metavar="FILE", help="estimates, .jsonl or .csv (required)")
    p.add_argument("--method", choices=METHODS, default=None,
                   help="estimator (default: ml, or ml-wall when --wall is given: the most accurate on the bench); "
                        "ml-wall without --wall estimates one reflecting wall shared by all tags first")
    p.add_argument("--format", choices=("auto", "jsonl", "adarf", "llrp"), default=None,
                   help="input format (default: by content)")
    p.add_argument("--calibration", metavar="FILE", help="per-antenna/channel/tag phase offsets (JSON)")
    p.add_argument("--phase-sign", choices=("+", "-"), default=None,
                   help="phase convention of minimal reads: + grows with distance (Impinj, default)")
    p.add_argument("--poses", metavar="FILE", help="antenna pose CSV (time,x,y,z[,antenna]) joined by time")
    p.add_argument("--hop-table", metavar="LIST", help="LLRP: channel frequencies (MHz list or start:step:count)")
    p.add_argument("--antenna-xyz", metavar="PORT=X,Y,Z", action="append", default=None,
                   help="LLRP: fixed antenna position (repeatable)")
    p.add_argument("--offsets", choices=("auto", "antenna", "antenna-channel"), default=None,
                   help="unknown-offset groups: per antenna, or per antenna and channel (auto: per "
                        "channel when a tag was read on several carriers)")
    p.add_argument("--aggregate", action="store_true", default=None,
                   help="circular-mean reads at the same position, antenna and channel first")
    p.add_argument("--epc", action="append", default=None, help="only this EPC (repeatable)")
    p.add_argument("--min-reads", type=int, default=None, help="fewer reads -> no estimate (default 5)")
    p.add_argument("--particles", type=int, default=None, help="RDPF particles (default 1e5 rdpf1, 1e4 rdpf2)")
    p.add_argument("--sigma-m", type=float, default=None, help="RDPF kernel sigma in metres (default 0.1 lambda)")
    p.add_argument("--multipath", choices=("light", "strong"), default=None,
                   help="RDPF sigma per environment (seed): light 0.1 lambda, strong 1 lambda")
    p.add_argument("--phase-sigma", type=float, default=None, help="phase noise for ML, rad (default 0.1)")
    p.add_argument("--no-refine", action="store_true", default=None, help="RDPF: skip the ML refinement")
    p.add_argument("--wall", metavar="X,Y,Z,NX,NY,NZ", action="append", default=None,
                   help="known reflecting plane (point and normal, m; repeatable): used by ml-wall and by the "
                        "RDPF refinement (ml-wall without it estimates the wall)")
    p.add_argument("--truth", metavar="FILE", help="true positions (JSON {epc: [x,y,z]} or CSV epc,x,y,z)")
    p.add_argument("--plot", metavar="FILE.png", help="draw antennas, estimates with 2-sigma ellipses, truth")
    p.add_argument("--seed", type=int, default=None, help="random seed of the particle searches (default 0)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", metavar="READS|multistatic|wall",
                        help="reads file (or 'multistatic' / 'wall' for those families)")
    _add_options(parser)
    parser.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)


DEFAULTS = dict(format="auto", phase_sign="+", offsets="auto", min_reads=5,
                no_refine=False, seed=0, phase_sigma=0.1)


def _reparse(args) -> argparse.Namespace:
    """Options may follow READS (argparse's REMAINDER keeps them): parse them here."""
    from ..cli import _Parser
    p = _Parser(prog="sdr-reader localize", add_help=False)
    _add_options(p)
    p.add_argument("-q", "--quiet", action="store_true", default=None)
    p.add_argument("-v", "--verbose", action="store_true", default=None)
    later = p.parse_args(list(args.rest or []))
    for k, v in vars(later).items():
        if v is not None:
            setattr(args, k, v)
    for k, v in DEFAULTS.items():
        if getattr(args, k, None) is None:
            setattr(args, k, v)
    return args


def run(args, ui) -> int:
    if args.target in SUBFAMILIES:
        return _run_subfamily(args, ui)
    args = _reparse(args)
    if args.quiet and not ui.quiet:
        ui.quiet = True
    if args.verbose:
        ui.is_verbose = True
    if not args.search:
        raise InputError("localize: --search xmin,xmax,ymin,ymax,zmin,zmax is required")
    if not args.out:
        raise InputError("localize: --out FILE is required")
    from ..localization.reads import parse_box
    box = parse_box(args.search)
    reads = load_any(args, ui)
    if args.epc:
        want = {e.upper() for e in args.epc}
        reads = reads.select(np.array([e in want for e in reads.epc], dtype=bool))
        if not len(reads):
            raise InputError("%s: none of the EPCs %s was read" % (args.target, ", ".join(sorted(want))))
    calibrated = False
    known_offsets = set()
    if args.calibration:
        from ..localization.reads import load_calibration
        cal = load_calibration(args.calibration)
        reads = cal.apply(reads)
        calibrated = cal.relative_known
        known_offsets = set(cal.tags) if calibrated else set()
    if args.multipath and args.sigma_m is None:
        lam = float(np.median(reads.wavelength_m))
        args.sigma_m = (0.1 if args.multipath == "light" else 1.0) * lam
    walls = _parse_walls(args.wall)
    if args.method is None:
        args.method = "ml-wall" if walls else "ml"
    from ..localization.reads import check_box_reachable
    check_box_reachable(reads, box)
    truth = load_truth(args.truth) if args.truth else {}
    out_rows: List[Dict] = []
    epcs = reads.epcs()
    ui.info("localize: %d reads, %d tags, method %s" % (len(reads), len(epcs), args.method))
    los_pre: Dict[str, object] = {}
    wall_info = None
    if args.method == "ml-wall" and not walls:
        ui.info("localize: no --wall given: estimating one reflecting wall shared by all tags")
        est, los_pre = estimate_shared_wall(reads, {e: box for e in epcs}, calibrated=calibrated,
                                            known_offsets=known_offsets, offsets=args.offsets,
                                            min_reads=args.min_reads, phase_sigma=args.phase_sigma, seed=args.seed)
        wall_info = wall_record(est)
        if est is None:
            ui.warn("localize: no tag has enough reads to estimate a wall")
        elif wall_info["supported"]:
            walls = [est.wall]
            ui.info("localize: wall estimate: point (%.3f, %.3f, %.3f) m, normal (%.3f, %.3f, %.3f), Gamma %.2f, "
                    "fit %.4f vs LoS %.4f, %d tags, %.1f s" % (tuple(est.wall.point) + tuple(est.wall.unit_normal())
                                                              + (est.wall.gamma, est.score, est.los_score,
                                                                 len(est.tags), est.runtime_s)))
        else:
            ui.warn("localize: the estimated wall does not explain the reads better than line of sight "
                    "(fit %.4f vs %.4f): keeping the LoS estimates" % (est.score, est.los_score))
    bar = ui.progress(len(epcs), unit="tag")
    for epc in epcs:
        tr = reads.for_epc(epc)
        row = estimate_reads(tr, box, args.method, calibrated=calibrated, tag_offset_known=epc in known_offsets,
                             offsets=args.offsets, min_reads=args.min_reads, particles=args.particles,
                             sigma_m=args.sigma_m, phase_sigma=args.phase_sigma, refine=not args.no_refine,
                             walls=walls, seed=args.seed, los=los_pre.get(epc))
        if wall_info is not None:
            row["wall"] = wall_info
            if not walls:
                row["method"] = "ml"
                row["notes"].append("wall not supported: line-of-sight estimate")
        if epc in truth and row["x"] is not None:
            row["error_m"] = float(np.linalg.norm(np.array([row["x"], row["y"], row["z"]]) - truth[epc]))
        out_rows.append(row)
        ui.verbose("%s: %s" % (epc, _fmt(row)))
        bar.update(1)
    bar.close()
    write_estimates(args.out, out_rows)
    n_ok = sum(1 for r in out_rows if r["reliable"])
    ui.info("localize: %d estimates (%d reliable) -> %s" % (len(out_rows), n_ok, args.out))
    errs = [r["error_m"] for r in out_rows if "error_m" in r]
    if errs:
        ui.info("localize: error vs truth: MAE %.3f m, median %.3f m, max %.3f m (%d tags)"
                % (np.mean(errs), np.median(errs), np.max(errs), len(errs)))
    if args.plot:
        from ..localization.plot import plot_estimates
        plot_estimates(args.plot, reads, out_rows, truth=truth, box=box)
        ui.info("localize: plot -> %s" % args.plot)
    return 0


def _run_subfamily(args, ui) -> int:
    import importlib
    from ..cli import _Parser
    name = SUBFAMILIES[args.target]
    try:
        mod = importlib.import_module(name)
    except ModuleNotFoundError as e:
        if e.name and name.startswith(e.name):
            raise InputError("localize %s: not available in this build (%s missing)" % (args.target, name))
        raise
    p = _Parser(prog="sdr-reader localize %s" % args.target, description=getattr(mod, "HELP", ""))
    mod.add_arguments(p)
    for flags in (("-q", "--quiet"), ("-v", "--verbose")):
        try:
            p.add_argument(*flags, action="store_true", default=False)
        except argparse.ArgumentError:  # the module defines it already
            pass
    sub = p.parse_args(list(args.rest or []))
    sub.quiet = bool(getattr(sub, "quiet", False) or args.quiet)
    sub.verbose = bool(getattr(sub, "verbose", False) or args.verbose)
    if sub.quiet and not ui.quiet:
        ui.quiet = True
    return int(mod.run(sub, ui) or 0)


def _fmt(row) -> str:
    if row["x"] is None:
        return "no estimate (%s)" % "; ".join(row["notes"])
    return "x=%.3f y=%.3f z=%.3f sigma=(%.3f,%.3f,%.3f) q=%.2f%s" % (
        row["x"], row["y"], row["z"], row["sigma_x"] or 0, row["sigma_y"] or 0, row["sigma_z"] or 0,
        row["quality"], "" if row["reliable"] else " UNRELIABLE")


def _parse_walls(specs):
    from ..localization.scene import Wall
    walls = []
    for s in specs or []:
        try:
            v = [float(t) for t in s.split(",")]
        except ValueError:
            v = []
        if len(v) != 6 or not all(math.isfinite(t) for t in v) or np.linalg.norm(v[3:]) == 0:
            raise InputError("--wall: expected X,Y,Z,NX,NY,NZ (point and non-zero normal, m), got %r" % s)
        walls.append(Wall(tuple(v[:3]), tuple(v[3:]), -0.5))
    return walls


# --------------------------------------------------------------------------- inputs
def _sniff(path: str) -> str:
    if os.path.isdir(path):
        return "adarf"
    try:
        with open(path, "r", encoding="utf-8-sig") as fh:
            head = fh.readline()
    except OSError as e:
        raise InputError("%s: cannot open (%s)" % (path, e.strerror or e))
    if head.lstrip().startswith("{"):
        return "jsonl"
    if "antennaIndex" in head:
        return "adarf"
    if "," in head:
        return "llrp"
    return "jsonl"


def load_any(args, ui):
    """Load READS per ``--format`` (or by content) and the optional pose file."""
    from ..localization import reads as R
    path = args.target
    if not os.path.exists(path):
        raise InputError("%s: no such file" % path)
    fmt = args.format if args.format != "auto" else _sniff(path)
    poses = R.load_poses_csv(args.poses) if args.poses else None
    rep = R.LoadReport()
    if fmt == "jsonl":
        reads = R.load_reads_jsonl(path, phase_sign=args.phase_sign, poses=poses, report=rep)
    elif fmt == "adarf":
        reads = R.import_adarf(path)
        if args.aggregate is None:
            args.aggregate = True  # ~1000 reads per point and channel: average them
    else:
        if not args.hop_table:
            raise InputError("%s: LLRP CSV needs --hop-table (channel frequencies)" % path)
        xyz = None
        if args.antenna_xyz:
            xyz = {}
            for s in args.antenna_xyz:
                port, _, v = s.partition("=")
                try:
                    xyz[port.strip()] = [float(t) for t in v.split(",")]
                except ValueError:
                    raise InputError("--antenna-xyz: expected PORT=X,Y,Z, got %r" % s)
                if len(xyz[port.strip()]) != 3:
                    raise InputError("--antenna-xyz: expected PORT=X,Y,Z, got %r" % s)
        reads = R.import_llrp_csv(path, R.parse_hop_table(args.hop_table), xyz, poses, rep)
    if rep.skipped:
        ui.warn("%s: skipped %s" % (path, rep.text()))
    if args.aggregate:
        reads, _ = R.aggregate(reads)
    return reads


def load_truth(path: str) -> Dict[str, np.ndarray]:
    """True positions: JSON {epc: [x, y, z]} (or {"tags": {...}}) or CSV with epc,x,y,z."""
    try:
        with open(path, "r", encoding="utf-8-sig") as fh:
            text = fh.read()
    except OSError as e:
        raise InputError("%s: cannot open truth file (%s)" % (path, e.strerror or e))
    out = {}
    if text.lstrip().startswith("{"):
        try:
            d = json.loads(text)
        except ValueError:
            raise InputError("%s: not valid JSON" % path)
        d = d.get("tags", d) if isinstance(d, dict) else d
        for k, v in d.items():
            if not isinstance(v, (list, tuple)) or len(v) != 3:
                raise InputError("%s: truth of %s must be [x, y, z]" % (path, k))
            out[str(k).upper()] = np.array(v, dtype=float)
        return out
    rd = csv.DictReader(text.splitlines())
    for i, row in enumerate(rd, 2):
        try:
            out[row["epc"].strip().upper()] = np.array([float(row["x"]), float(row["y"]), float(row["z"])])
        except (KeyError, TypeError, ValueError):
            raise InputError("%s:%d: expected epc,x,y,z" % (path, i))
    return out


def write_estimates(path: str, rows: List[Dict]) -> None:
    """Write estimates as JSON Lines (.jsonl/.json) or CSV (.csv; cov flattened)."""
    try:
        if path.lower().endswith(".csv"):
            keys = ["epc", "x", "y", "z", "method", "n_reads", "sigma_x", "sigma_y", "sigma_z", "quality",
                    "reliable", "residual_rms_rad", "runtime_s", "n_offset_groups", "error_m", "notes"]
            with open(path, "w", newline="", encoding="utf-8") as fh:
                w = csv.writer(fh)
                w.writerow(keys)
                for r in rows:
                    w.writerow(["; ".join(r[k]) if k == "notes" else ("" if r.get(k) is None else r.get(k))
                                for k in keys])
        else:
            with open(path, "w", encoding="utf-8") as fh:
                for r in rows:
                    fh.write(json.dumps(r) + "\n")
    except OSError as e:
        raise InputError("%s: cannot write estimates (%s)" % (path, e.strerror or e))


# --------------------------------------------------------------------------- estimation
def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _problem_for(tag_reads, box, row: Dict, calibrated: bool = False, tag_offset_known: bool = False,
                 offsets: str = "auto", min_reads: int = 5):
    """The tag's :class:`TagProblem`, or None with the reason appended to ``row["notes"]``
    (too few reads, or every read from one antenna position)."""
    from ..localization.reads import make_problem
    n = len(tag_reads)
    if n < max(2, min_reads):
        row["notes"].append("too few reads (%d < %d)" % (n, max(2, min_reads)))
        return None
    lam = float(np.median(tag_reads.wavelength_m))
    if calibrated:
        groups = "single"
    elif offsets == "antenna-channel" or (offsets == "auto" and len(set(tag_reads.freq_hz.tolist())) > 1):
        groups = "antenna_channel"
    else:
        groups = "antenna"
    prob = make_problem(tag_reads, box, groups=groups, fixed_offsets=calibrated and tag_offset_known)
    row["n_offset_groups"] = 0 if prob.fixed_offsets else prob.n_groups
    span = float(np.max(np.linalg.norm(prob.xyz - prob.xyz.mean(axis=0), axis=1)))
    if span < lam / 8:
        row["notes"].append("all reads come from one antenna position (spread %.3f m < lambda/8): position "
                            "is unobservable" % span)
        return None
    return prob


def _empty_row(tag_reads, method: str) -> Dict:
    epc = str(tag_reads.epc[0]) if len(tag_reads) else ""
    return {"type": "tag_estimate", "epc": epc, "x": None, "y": None, "z": None, "method": method,
            "n_reads": len(tag_reads), "sigma_x": None, "sigma_y": None, "sigma_z": None, "cov": None,
            "quality": 0.0, "reliable": False, "residual_rms_rad": None, "runtime_s": 0.0, "n_offset_groups": 0,
            "notes": []}


def estimate_shared_wall(reads, boxes: Dict[str, tuple], calibrated: bool = False, known_offsets=(),
                         offsets: str = "auto", min_reads: int = 5, phase_sigma: float = 0.1, seed: int = 0,
                         **wall_kw):
    """Estimate one unknown wall shared by all tags of ``reads`` (search box per EPC in
    ``boxes``): per-tag LoS ML (:func:`~sdr_reader.localization.refine.search_and_refine`),
    then :func:`~sdr_reader.localization.wall_estimate.estimate_wall`. Returns
    (WallEstimate or None when no tag is usable, {epc: LoS RefineResult}); the LoS results
    are reused by :func:`estimate_reads` (``los=``) so they are computed once."""
    from ..localization import refine as rf
    from ..localization.wall_estimate import estimate_wall
    probs, los = [], {}
    for epc in reads.epcs():
        tr = reads.for_epc(epc)
        prob = _problem_for(tr, boxes[epc], _empty_row(tr, "ml-wall"), calibrated, epc in known_offsets, offsets,
                            min_reads)
        if prob is None:
            continue
        los[epc] = rf.search_and_refine(prob, sigma_rad=phase_sigma, rng=np.random.default_rng(seed))
        probs.append(prob)
    if not probs:
        return None, los
    try:
        est = estimate_wall(probs, [los[p.epc] for p in probs], sigma_rad=phase_sigma, seed=seed, **wall_kw)
    except ValueError:
        return None, los
    return est, los


#: minimum gain of the joint wall fit over line of sight (mean cos r of the search tags' reads)
WALL_MIN_GAIN = 0.002


def wall_record(est) -> Optional[Dict]:
    """JSON-able description of a wall estimate (None -> {"supported": False})."""
    if est is None:
        return {"estimated": True, "supported": False}
    return {"estimated": True, "supported": bool(est.score - est.los_score > WALL_MIN_GAIN),
            "point": [round(float(v), 4) for v in est.wall.point],
            "normal": [round(float(v), 5) for v in est.wall.unit_normal()],
            "gamma": round(float(est.wall.gamma), 3), "fit": round(est.score, 5), "los_fit": round(est.los_score, 5),
            "n_tags": len(est.tags), "runtime_s": round(est.runtime_s, 3)}


def estimate_reads(tag_reads, box, method: str = "ml", calibrated: bool = False, tag_offset_known: bool = False,
                   offsets: str = "auto", min_reads: int = 5, particles: Optional[int] = None,
                   sigma_m: Optional[float] = None, phase_sigma: float = 0.1, refine: bool = True, walls=(),
                   seed: int = 0, max_sigma_m: float = 0.15, los=None) -> Dict:
    """Estimate one tag from its reads; returns the output row (see module doc).

    Too few reads, or reads from a single antenna position, give a row with x = y = z = None
    and ``reliable`` False (with the reason in ``notes``); a fit whose quality is below 0.5,
    whose 1-sigma exceeds ``max_sigma_m`` on a free axis, or that sits on the box boundary is
    reported but flagged unreliable. ``los``: a precomputed line-of-sight ML result for this
    tag (ml / ml-wall reuse it instead of searching again).
    """
    t0 = time.perf_counter()
    row = _empty_row(tag_reads, method)
    prob = _problem_for(tag_reads, box, row, calibrated, tag_offset_known, offsets, min_reads)
    if prob is None:
        return row
    res = _run_method(prob, method, particles, sigma_m, phase_sigma, refine, walls, seed, los)
    x = res.x
    row.update(x=_num(x[0]), y=_num(x[1]), z=_num(x[2]), quality=round(float(res.quality), 4),
               residual_rms_rad=_num(res.residual_rms))
    cov = res.cov
    if np.isfinite(cov).all():
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
        row.update(sigma_x=float(sd[0]), sigma_y=float(sd[1]), sigma_z=float(sd[2]), cov=cov.tolist())
    notes = list(res.notes)
    reliable = bool(res.success)
    if res.quality < 0.5:
        reliable = False
        notes.append("poor fit (quality %.2f)" % res.quality)
    if not np.isfinite(cov).all():
        reliable = False
        notes.append("geometry does not constrain the position (singular information)")
    elif np.max(np.sqrt(np.maximum(np.diag(cov), 0))[prob.free]) > max_sigma_m:
        reliable = False
        notes.append("uncertainty above %.2f m" % max_sigma_m)
    edge = prob.free & ((np.abs(x - prob.lo) < 1e-3) | (np.abs(x - prob.hi) < 1e-3))
    if edge.any():
        reliable = False
        notes.append("estimate on the search-box boundary (%s)" % ",".join("xyz"[i] for i in np.nonzero(edge)[0]))
    row["reliable"] = reliable
    row["notes"] = notes
    row["runtime_s"] = round(time.perf_counter() - t0, 4)
    return row


def _run_method(prob, method, particles, sigma_m, phase_sigma, refine, walls, seed, los=None):
    from ..localization import baselines, rdpf
    from ..localization import refine as rf
    rng = np.random.default_rng(seed)
    if method == "ml" or (method == "ml-wall" and not walls):
        return los if los is not None else rf.search_and_refine(prob, sigma_rad=phase_sigma, rng=rng)
    if method == "ml-wall":
        # ball search around the LoS estimate: on library3d as accurate as the global
        # wall_estimate.locate_with_wall and ~1.5x faster
        if los is None:
            los = rf.search_and_refine(prob, sigma_rad=phase_sigma, rng=rng)
        return rf.wall_search_and_refine(prob, los.x, walls, sigma_rad=phase_sigma, rng=rng)
    if method in ("rdpf1", "rdpf2"):
        if method == "rdpf1":
            pf = rdpf.rdpf1(prob, particles or 100000, sigma_m=sigma_m, rng=rng)
        else:
            pf = rdpf.rdpf2(prob, particles or 10000, sigma_m=sigma_m, rng=rng)
        res = rf.refine_if_better(prob, pf.x, phase_sigma) if refine else rf.evaluate_at(prob, pf.x)
        if not refine:
            res.cov = pf.cov
        elif walls:
            res = rf.wall_search_and_refine(prob, res.x, walls, sigma_rad=phase_sigma, rng=rng)
        if method == "rdpf2":
            res.notes.append("multipath score %.2f" % rdpf.multipath_score(pf, float(np.median(prob.lam))))
        return res
    if method == "relock":
        return baselines.relock(prob)
    if method == "backpos":
        return baselines.backpos(prob)
    if method == "hologram":
        return baselines.hologram(prob)
    raise InputError("--method: unknown method %r (choose from %s)" % (method, ", ".join(METHODS)))
