"""``sdr-reader localize multistatic``: DoA / 2D / 3D localization with collinear receivers.

Reads (JSON Lines), one object per read and receiver: ``epc``, ``phase_rad``, ``antenna``
(receiver id); optional ``freq_hz``, ``rssi_dbm``, ``position`` (a label for a tag
placement; reads of one EPC at different positions are solved separately) and the key
that groups the simultaneous reads of one reply on all receivers (``round``, else
``sample``, else ``time_s``). Gen2 decoder records (``type`` "gen2") are accepted: their
phase ("-" convention) is negated and ``channel`` is the receiver id. Phases are "+"
convention unless ``--phase-sign -``.

Output (JSON Lines): per EPC/position ``epc``, ``position``, ``method``, ``x``/``y``/``z`` (m,
the receivers' frame) or ``doa_deg`` (DoA methods: signed from broadside, positive towards
Rx2), ``cov`` (3x3 m^2) and ``sigma_m``, ``reliable``, ``ambiguous``, ``n_reads``,
``runtime_s``.

``--method ground_shared`` models the floor bounce: the floor is the plane z = ``--ground-z``,
the receive antennas have an amplitude pattern cos^``--pattern-exp`` about ``--boresight``, and
one complex reflection coefficient is fitted for all positions of the run (written as
``gamma``), then every position is refitted with it. It needs amplitudes: ``rssi_dbm`` (or
``rssi_dbfs``) on every read; ``--tone-xyz`` (the calibration tone's position) lets it model the
tone's own bounce. With a wrong antenna pattern it is worse than ``equating``.
"""

import json
import math
import time
from collections import defaultdict
from typing import Dict, List, Tuple

import numpy as np

from ..errors import InputError
from ..localization import multistatic as mst
from ..localization.tone_calibration import C_LIGHT, Calibration

HELP = "multistatic EllDoA/MUSIC DoA and 2D/3D localization (carrier emitter + 3-4 receivers)"
GROUND = "ground_shared"
METHODS = mst.METHODS_2D + (GROUND, "elldoa", "elldoa_ellipses", "music")


def parse_floats(text: str, n: int, opt: str) -> List[float]:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise InputError(f"{opt}: expected {n} comma-separated numbers, got {text!r}")
    if len(v) != n or not all(math.isfinite(x) for x in v):
        raise InputError(f"{opt}: expected {n} finite comma-separated numbers, got {text!r}")
    return v


def add_arguments(parser) -> None:
    parser.add_argument("reads", help="reads, JSON Lines")
    parser.add_argument("--rx-xyz", action="append", required=True, metavar="ID=X,Y,Z",
                        help="receiver position (m); repeat in order Rx1 Rx2 Rx3 [Rx4]")
    parser.add_argument("--tx-xyz", metavar="X,Y,Z", help="carrier emitter position (m; needed by 'conic')")
    parser.add_argument("--calibration", help="tone calibration JSON (per-receiver phase offsets)")
    parser.add_argument("--method", choices=METHODS, default="equating",
                        help="localization (equating, conic, double_doa) or DoA (elldoa, elldoa_ellipses, music)")
    parser.add_argument("--phase-sign", choices=["+", "-"], default="+")
    parser.add_argument("--freq-hz", type=float, help="carrier frequency if reads lack freq_hz")
    parser.add_argument("--range-window", default="0.3,3.0", metavar="QMIN,QMAX",
                        help="allowed distance from the receiver line (m), resolves ambiguities")
    parser.add_argument("--z-window", metavar="ZMIN,ZMAX", help="allowed tag height for 3D (m)")
    g = parser.add_argument_group("ground_shared (floor-bounce model)")
    g.add_argument("--ground-z", type=float, default=0.0, help="floor height (m, default 0)")
    g.add_argument("--pattern-exp", type=float, default=1.74,
                   help="receive antenna amplitude pattern cos^E (0 isotropic; default 1.74, a 70-degree patch)")
    g.add_argument("--boresight", default="0,1,0", metavar="X,Y,Z", help="direction the antennas face")
    g.add_argument("--tone-xyz", metavar="X,Y,Z", help="position of the calibration tone (models its bounce)")
    parser.add_argument("--out", required=True, help="output estimates, JSON Lines")


def load_jsonl(path: str) -> List[dict]:
    try:
        fh = open(path)
    except OSError as e:
        raise InputError(f"{path}: cannot open ({e.strerror})")
    rows = []
    with fh:
        for i, line in enumerate(fh, 1):
            line = line.strip()
            if not line:
                continue
            try:
                d = json.loads(line)
            except json.JSONDecodeError as e:
                raise InputError(f"{path}:{i}: not valid JSON ({e.msg})")
            if not isinstance(d, dict):
                raise InputError(f"{path}:{i}: each line must be a JSON object")
            rows.append((i, d))
    return rows


def read_phase(path: str, i: int, d: dict, sign: str) -> Tuple[str, str, float, float]:
    """(epc, antenna, phase '+' rad, freq or NaN) of one read, or InputError."""
    gen2 = d.get("type") == "gen2"
    ant = d.get("channel") if gen2 else d.get("antenna")
    for key, v in (("epc", d.get("epc")), ("phase_rad", d.get("phase_rad")),
                   ("channel" if gen2 else "antenna", ant)):
        if v is None:
            raise InputError(f"{path}:{i}: field {key!r} is missing")
    try:
        ph = float(d["phase_rad"])
    except (TypeError, ValueError):
        raise InputError(f"{path}:{i}: phase_rad is not a number")
    if not math.isfinite(ph):
        raise InputError(f"{path}:{i}: phase_rad is NaN/Inf")
    if gen2 or sign == "-":
        ph = -ph
    f = d.get("freq_hz")
    return str(d["epc"]), str(ant), ph % (2 * math.pi), float(f) if f is not None else float("nan")


def run(args, ui) -> int:
    rx_ids, rx_xyz = [], []
    for spec in args.rx_xyz:
        if "=" not in spec:
            raise InputError(f"--rx-xyz: expected ID=X,Y,Z, got {spec!r}")
        rid, xyz = spec.split("=", 1)
        rx_ids.append(rid.strip())
        rx_xyz.append(parse_floats(xyz, 3, "--rx-xyz"))
    if len(set(rx_ids)) != len(rx_ids):
        raise InputError("--rx-xyz: receiver ids must be distinct")
    doa_method = args.method in ("elldoa", "elldoa_ellipses", "music")
    need = 2 if doa_method else 3
    if len(rx_ids) < need or len(rx_ids) > 4:
        raise InputError(f"--rx-xyz: method {args.method} needs {need}{'' if doa_method else '-4'} receivers, got {len(rx_ids)}")
    qwin = parse_floats(args.range_window, 2, "--range-window")
    zwin = parse_floats(args.z_window, 2, "--z-window") if args.z_window else None
    cal = Calibration.load(args.calibration) if args.calibration else None
    if cal is not None:
        extra = [a for a in cal.antennas() if a not in rx_ids]
        if extra:
            ui.warn(f"{args.calibration}: antennas {', '.join(extra)} are not in --rx-xyz (ignored)")

    groups: Dict[Tuple[str, str], Dict[str, Dict[str, float]]] = defaultdict(lambda: defaultdict(dict))
    amps: Dict[Tuple[str, str], Dict[str, Dict[str, float]]] = defaultdict(lambda: defaultdict(dict))
    freqs: Dict[Tuple[str, str], float] = {}
    unknown = set()
    rows = load_jsonl(args.reads)
    for i, d in rows:
        if d.get("type") not in (None, "gen2", "read"):
            continue
        if d.get("type") == "gen2" and d.get("epc") is None:
            continue  # RN16 replies carry no EPC
        epc, ant, ph, f = read_phase(args.reads, i, d, args.phase_sign)
        if ant not in rx_ids:
            unknown.add(ant)
            continue
        key = (epc, str(d.get("position", "")))
        snap = d.get("round", d.get("sample", d.get("time_s")))
        if snap is None:
            raise InputError(f"{args.reads}:{i}: no 'round'/'sample'/'time_s' to group simultaneous reads")
        f = f if math.isfinite(f) else (args.freq_hz or float("nan"))
        if not math.isfinite(f):
            raise InputError(f"{args.reads}:{i}: freq_hz missing (give --freq-hz)")
        if key in freqs and abs(freqs[key] - f) > 1.0:
            raise InputError(f"{args.reads}:{i}: EPC {epc} mixes carrier frequencies (one per position)")
        freqs[key] = f
        groups[key][str(snap)][ant] = ph
        rssi = d.get("rssi_dbm", d.get("rssi_dbfs"))
        if rssi is not None:
            amps[key][str(snap)][ant] = 10.0 ** (float(rssi) / 20.0)
    if unknown:
        ui.warn(f"{args.reads}: reads from receivers {', '.join(sorted(unknown))} not in --rx-xyz were ignored")
    if not groups:
        raise InputError(f"{args.reads}: no usable reads")

    tx = parse_floats(args.tx_xyz, 3, "--tx-xyz") if args.tx_xyz else None
    use = rx_ids[:2] if doa_method else rx_ids
    if args.method == GROUND:
        out = _ground_shared(args, groups, amps, freqs, rx_xyz, use, tx, cal, tuple(qwin), zwin)
        write_jsonl(args.out, out)
        ui.info(f"{len(out)} estimate(s) -> {args.out}")
        return 0
    out = []
    for key in sorted(groups):
        epc, pos = key
        f = freqs[key]
        lam = C_LIGHT / f
        snaps = [s for s in groups[key].values() if all(a in s for a in use)]
        rec = {"epc": epc, "position": pos or None, "method": args.method, "n_reads": len(snaps),
               "freq_hz": f}
        if len(snaps) < 1:
            rec.update(reliable=False, notes="no read seen on every receiver")
            out.append(rec)
            continue
        ph = np.array([[s[a] for a in use] for s in snaps])
        if cal is not None:
            ph = np.mod(ph + cal.offsets_for(use, f)[None, :], 2 * math.pi)
        t0 = time.perf_counter()
        if doa_method:
            a, b = np.array(rx_xyz[0]), np.array(rx_xyz[1])
            dx = float(np.linalg.norm(b - a))
            if not dx < lam / 2:
                raise InputError(f"--rx-xyz: Rx1-Rx2 spacing {dx:.3f} m must be < lambda/2 = {lam / 2:.3f} m")
            x_tx = float(np.dot(np.array(tx) - a, (b - a) / dx)) if tx is not None else None
            th = mst.doa_pair(ph, dx, lam, args.method, x_tx=x_tx)
            rec.update(doa_deg=math.degrees(th), reliable=bool(len(snaps) >= 2 and math.isfinite(th)))
        else:
            try:
                geom = mst.Geometry(tx if tx is not None else rx_xyz[0], rx_xyz, lam)
            except ValueError as e:
                raise InputError(f"--rx-xyz: {e}")
            if args.method == "conic" and tx is None:
                raise InputError("--method conic needs --tx-xyz (the emitter on the receiver line)")
            try:
                e = mst.locate(ph, geom, args.method, q_window=tuple(qwin), z_window=zwin)
            except ValueError as err:
                raise InputError(f"{args.reads}: EPC {epc}: {err}")
            rec.update(_estimate_fields(e, len(snaps)))
        rec["runtime_s"] = time.perf_counter() - t0
        out.append(rec)
    write_jsonl(args.out, out)
    ui.info(f"{len(out)} estimate(s) -> {args.out}")
    return 0


def _estimate_fields(e, n_snaps: int) -> dict:
    """Output fields of one position estimate."""
    return dict(x=float(e.xyz[0]), y=float(e.xyz[1]), z=float(e.xyz[2]),
                cov=None if e.cov is None else e.cov.tolist(),
                sigma_m=None if e.cov is None else float(math.sqrt(max(np.trace(e.cov), 0.0))),
                reliable=bool(e.reliable and n_snaps >= 2), ambiguous=e.ambiguous,
                notes=e.notes or (None if n_snaps >= 2 else "a single read"))


def _ground_shared(args, groups, amps, freqs, rx_xyz, use, tx, cal, qwin, zwin) -> List[dict]:
    """Every position of one carrier frequency fitted with one shared floor Gamma."""
    from ..localization.ground import GroundModel

    model = GroundModel(ground_z=args.ground_z, pattern_exp=args.pattern_exp,
                        boresight=tuple(parse_floats(args.boresight, 3, "--boresight")))
    tone = parse_floats(args.tone_xyz, 3, "--tone-xyz") if args.tone_xyz else None
    by_freq: Dict[float, List[Tuple[str, str]]] = defaultdict(list)
    for key in sorted(groups):
        by_freq[round(freqs[key])].append(key)
    out = []
    for f_key, keys in by_freq.items():
        f = freqs[keys[0]]
        geom = mst.Geometry(tx if tx is not None else rx_xyz[0], rx_xyz, C_LIGHT / f)
        phases, amplitudes, counts = [], [], []
        for key in keys:
            snaps = [k for k, s in groups[key].items() if all(a in s for a in use)]
            if any(not all(a in amps[key].get(k, {}) for a in use) for k in snaps):
                raise InputError(f"{args.reads}: --method {GROUND} needs rssi_dbm (or rssi_dbfs) on every read"
                                 f" (EPC {key[0]} has reads without it)")
            if not snaps:
                raise InputError(f"{args.reads}: EPC {key[0]}: no read seen on every receiver")
            ph = np.array([[groups[key][k][a] for a in use] for k in snaps])
            if cal is not None:
                ph = np.mod(ph + cal.offsets_for(use, f)[None, :], 2 * math.pi)
            phases.append(ph)
            amplitudes.append(np.array([[amps[key][k][a] for a in use] for k in snaps]))
            counts.append(len(snaps))
        t0 = time.perf_counter()
        try:
            est, gamma = mst.locate_ground_shared(phases, geom, amplitudes, tone_xyz=tone, model=model,
                                                  q_window=qwin, z_window=zwin)
        except ValueError as err:
            raise InputError(f"{args.reads}: {err}")
        per = (time.perf_counter() - t0) / max(len(keys), 1)
        for key, e, n in zip(keys, est, counts):
            rec = {"epc": key[0], "position": key[1] or None, "method": GROUND, "n_reads": n, "freq_hz": f,
                   "gamma": [float(np.real(gamma)), float(np.imag(gamma))]}
            rec.update(_estimate_fields(e, n))
            rec["runtime_s"] = per
            out.append(rec)
    return out


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, list):
        return [_clean(x) for x in v]
    return v


def write_jsonl(path: str, recs: List[dict]) -> None:
    try:
        with open(path, "w") as fh:
            for r in recs:
                fh.write(json.dumps({k: _clean(v) for k, v in r.items()}) + "\n")
    except OSError as e:
        raise InputError(f"{path}: cannot write ({e.strerror})")
