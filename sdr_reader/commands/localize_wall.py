"""``sdr-reader localize wall``: reflection-aware 2D tag localization, known or searched wall.

Reads (JSON Lines, monostatic): ``epc``, ``phase_rad`` ("+" convention unless
``--phase-sign -``; Gen2 decoder records are negated), ``antenna_xyz`` ([x, y] or [x, y, z]
metres; z is ignored: the model is 2D), ``freq_hz`` (or ``--freq-hz``), optional
``rssi_dbm`` (amplitude 10^(rssi/20); without it every read has amplitude 1).
Wall: ``--wall x0,y0,angle_deg`` (a point and the wall's direction from +x) or
``--wall-search x0,y0,angle_deg,offmin,offmax,step`` (walls parallel to that reference,
shifted along its normal (sin a, -cos a) by offmin..offmax in ``step`` metres, then random
refinement; all EPCs of the file share the one wall and are searched together). Without
either, LoS only. Output per EPC: ``epc``, ``x``, ``y`` (m), ``method``,
``orders``, ``n_reads``, ``residual`` (relative fit residual), ``path_power``, wall
(``wall_x0``, ``wall_y0``, ``wall_angle_deg``) when used, ``reliable``, ``runtime_s``.
"""

import math
from collections import defaultdict

import numpy as np

from ..errors import InputError
from ..localization import reflection as rf
from .localize_multistatic import load_jsonl, parse_floats, write_jsonl

HELP = "reflection-aware localization: LoS / K-path SpaRSA with a known or searched wall"


def add_arguments(parser) -> None:
    parser.add_argument("reads", help="reads, JSON Lines")
    parser.add_argument("--search", required=True, metavar="XMIN,XMAX,YMIN,YMAX",
                        help="tag search box (m)")
    parser.add_argument("--grid-step", type=float, default=0.03, help="tag grid step (m)")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--wall", metavar="X0,Y0,ANGLE_DEG", help="known wall line")
    g.add_argument("--wall-search", metavar="X0,Y0,ANGLE_DEG,OFFMIN,OFFMAX,STEP",
                   help="search walls parallel to the reference line")
    parser.add_argument("--orders", default="1,2",
                        help="reflection orders besides LoS: 1, 2 or 1,2 (default; the round trip h^2 holds both)")
    parser.add_argument("--phase-sign", choices=["+", "-"], default="+")
    parser.add_argument("--freq-hz", type=float, help="carrier frequency if reads lack freq_hz")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random wall refinement")
    parser.add_argument("--out", required=True, help="output estimates, JSON Lines")


def run(args, ui) -> int:
    box = parse_floats(args.search, 4, "--search")
    if not (box[0] < box[1] and box[2] < box[3]):
        raise InputError("--search: need XMIN < XMAX and YMIN < YMAX")
    if not (0 < args.grid_step <= 0.5):
        raise InputError("--grid-step: must be in (0, 0.5] m")
    grid = rf.grid_points(box[0], box[1], box[2], box[3], args.grid_step)
    if len(grid) > 40000:
        raise InputError(f"--search/--grid-step: {len(grid)} grid points (max 40000); use a coarser step")
    try:
        orders = tuple(int(x) for x in args.orders.split(",") if x.strip())
    except ValueError:
        raise InputError(f"--orders: expected 1, 2 or 1,2, got {args.orders!r}")
    if any(o not in (1, 2) for o in orders) or len(set(orders)) != len(orders):
        raise InputError(f"--orders: expected 1, 2 or 1,2, got {args.orders!r}")
    wall = search = None
    if args.wall:
        x0, y0, a = parse_floats(args.wall, 3, "--wall")
        wall = rf.Wall((x0, y0), math.radians(a))
    elif args.wall_search:
        x0, y0, a, lo, hi, step = parse_floats(args.wall_search, 6, "--wall-search")
        if not (lo < hi and step > 0):
            raise InputError("--wall-search: need OFFMIN < OFFMAX and STEP > 0")
        wall = rf.Wall((x0, y0), math.radians(a))
        search = np.arange(lo, hi + step / 2, step)
    if wall is None:
        orders = ()

    per = defaultdict(list)
    for i, d in load_jsonl(args.reads):
        if d.get("type") not in (None, "gen2", "read"):
            continue
        if d.get("type") == "gen2" and d.get("epc") is None:
            continue
        for key in ("epc", "phase_rad", "antenna_xyz"):
            if d.get(key) is None:
                raise InputError(f"{args.reads}:{i}: field {key!r} is missing")
        try:
            ph = float(d["phase_rad"])
            xyz = [float(v) for v in d["antenna_xyz"]][:2]
            f = float(d.get("freq_hz") or args.freq_hz or float("nan"))
            rssi = d.get("rssi_dbm")
            amp = 10 ** (float(rssi) / 20) if rssi is not None else 1.0
        except (TypeError, ValueError):
            raise InputError(f"{args.reads}:{i}: phase_rad/antenna_xyz/freq_hz/rssi_dbm must be numbers")
        if len(xyz) < 2 or not all(math.isfinite(v) for v in xyz + [ph, amp]):
            raise InputError(f"{args.reads}:{i}: non-finite phase, amplitude or antenna position")
        if not math.isfinite(f):
            raise InputError(f"{args.reads}:{i}: freq_hz missing (give --freq-hz)")
        if d.get("type") == "gen2" or args.phase_sign == "-":
            ph = -ph
        per[str(d["epc"])].append((xyz[0], xyz[1], ph, amp, f))
    if not per:
        raise InputError(f"{args.reads}: no usable reads")

    out, todo = [], []
    for epc in sorted(per):
        r = np.array(per[epc])
        reader, ph, amp = r[:, :2], r[:, 2], r[:, 3]
        freqs = np.unique(r[:, 4])
        if freqs.size > 1:
            raise InputError(f"{args.reads}: EPC {epc} has reads on {freqs.size} frequencies; "
                             "this model needs one (unknown offsets per channel)")
        rec = {"epc": epc, "n_reads": int(len(r)), "orders": list(orders)}
        spread = float(np.max(np.linalg.norm(reader - reader.mean(axis=0), axis=1)))
        if len(r) < 3 or spread < 0.01:
            rec.update(method="none", reliable=False,
                       notes="fewer than 3 reads" if len(r) < 3 else "all reads from one point")
        else:
            todo.append((rec, rf.measurements(ph, amp), reader, freqs))
        out.append(rec)
    if search is not None and todo:
        # one wall shared by every tag: the search uses all of them at once
        if any(abs(t[3][0] - todo[0][3][0]) > 1.0 for t in todo):
            raise InputError(f"{args.reads}: a wall search needs every EPC on one frequency")
        fits = rf.joint_wall_tags([t[1] for t in todo], [t[2] for t in todo], todo[0][3],
                                  [grid] * len(todo), wall, search, orders, seed=args.seed)
        method = "joint_wall_tag" if len(todo) == 1 else f"joint_wall_tag({len(todo)} tags)"
    else:
        fits, method = [], None
        for rec, y, reader, freqs in todo:
            if wall is not None:
                fits.append(rf.solve_known_wall(y, reader, freqs, grid, wall, orders))
                method = "sparsa_known_wall"
            else:
                fits.append(rf.solve_los(y, reader, freqs, grid))
                method = "sparsa_los"
    for (rec, _y, _r, _f), fit in zip(todo, fits):
        edge = (min(fit.xy[0] - box[0], box[1] - fit.xy[0], fit.xy[1] - box[2], box[3] - fit.xy[1])
                < args.grid_step)
        rec.update(method=method, x=float(fit.xy[0]), y=float(fit.xy[1]),
                   residual=fit.residual, path_power=[float(p) for p in fit.path_power],
                   reliable=bool(fit.residual < 0.5 and not edge),
                   notes="estimate on the search-box edge" if edge else None,
                   runtime_s=fit.runtime_s / (len(todo) if search is not None else 1))
        if fit.wall is not None:
            rec.update(wall_x0=fit.wall.point[0], wall_y0=fit.wall.point[1],
                       wall_angle_deg=math.degrees(fit.wall.angle_rad))
    write_jsonl(args.out, out)
    ui.info(f"{len(out)} estimate(s) -> {args.out}")
    return 0
