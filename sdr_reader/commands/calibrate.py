"""``sdr-reader calibrate two-point``: fit a tag's linear calibration from two known conditions.

    sdr-reader calibrate two-point --tag ID --deployment FILE \\
        --point RAW1=VALUE1 --point RAW2=VALUE2 [--unit U] [--out FILE | --in-place]

``RAW`` is the tag's calibration input at a known condition ``VALUE`` (engineering units):

* a number: the ratio sensor/vref (FSK tags) or the sensor capacitance in pF (analog tags);
* ``SENSOR/VREF`` raw codes (FSK tags), e.g. ``812/1638``;
* a records file (``.jsonl``/``.csv``/``.db`` written by ``process``): the median input of
  that tag's good reads in it (FSK: CRC and vref OK, ratio from the ``sensor``/``vref``
  fields; analog: detected windows' ``capacitance_pf``).

The fit is ``value = c0 + c1 x`` through both points (``c1 = (v2 - v1) / (x2 - x1)``);
points with equal (or nearly equal) inputs, equal values or non-finite numbers are refused.
A temperature term already in the tag's calibration is kept. The deployment is written with
the new coefficients to ``--out`` (default ``<name>.calibrated<suffix>`` beside the input, or
the input itself with ``--in-place``); comments in the original file are not carried over.
"""

import json
import math
from pathlib import Path
from statistics import median
from typing import Any, Dict, List, Optional, Tuple

from ..errors import InputError
from ..sensors.deployment import CAL_INPUTS, Calibration, TagSpec, dump_deployment, load_deployment

HELP = "fit a tag's calibration polynomial (two-point) and write it into a deployment file"

RECORD_SUFFIXES = (".jsonl", ".json", ".csv", ".db", ".sqlite", ".sqlite3")


def add_arguments(parser) -> None:
    sub = parser.add_subparsers(dest="method", metavar="METHOD", parser_class=type(parser))
    p = sub.add_parser("two-point", help="linear calibration through two known conditions",
                       description="linear calibration value = c0 + c1 x through two known conditions")
    p.add_argument("--tag", required=True, help="tag id (as in the deployment file)")
    p.add_argument("--deployment", required=True, help="deployment file (TOML/JSON)")
    p.add_argument("--point", action="append", default=[], metavar="RAW=VALUE",
                   help="known condition: RAW (number, SENSOR/VREF codes, or a records file) = VALUE; give two")
    p.add_argument("--unit", help="unit of the values (default: the tag's current calibration unit)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--out", help="write the calibrated deployment here (default NAME.calibrated.SUFFIX)")
    g.add_argument("--in-place", action="store_true", help="overwrite the deployment file")


def _float(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"--point {what}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise InputError(f"--point {what}: {text!r} is not finite")
    return v


def _fields(rec: Dict[str, Any]) -> Dict[str, Any]:
    f = rec.get("fields") or {}
    if isinstance(f, str):
        try:
            f = json.loads(f)
        except json.JSONDecodeError:
            f = {}
    return f if isinstance(f, dict) else {}


def _truthy(v: Any) -> bool:
    return v is True or v == 1 or (isinstance(v, str) and v.strip().lower() in ("true", "1"))


def _num_or_none(v: Any) -> Optional[float]:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def input_from_records(path: str, tag: TagSpec) -> Tuple[float, int]:
    """(median calibration input, number of reads used) of ``tag``'s good reads in a records file."""
    from ..storage import read_records

    xs: List[float] = []
    for rec in read_records(path):
        if rec.get("type") != "sensor" or rec.get("protocol") != tag.protocol:
            continue
        tid = rec.get("tag_id")
        if tid is None or (str(tid) != tag.id and not (tag.packet_id is not None and _num_or_none(tid) == tag.packet_id)):
            continue
        f = _fields(rec)
        if tag.protocol == "fsk":
            if not (_truthy(rec.get("crc_ok")) and _truthy(rec.get("vref_ok"))):
                continue
            s, r = _num_or_none(f.get("sensor")), _num_or_none(f.get("vref"))
            if s is None or not r:
                continue
            xs.append(s / r)
        else:
            c = _num_or_none(f.get("capacitance_pf"))
            if c is None or not _truthy(f.get("detected", True)):
                continue
            xs.append(c)
    if not xs:
        raise InputError(f"{path}: no good {tag.protocol} reads of tag {tag.id!r} to take a calibration point from")
    return float(median(xs)), len(xs)


def parse_point(text: str, tag: TagSpec) -> Tuple[float, float, str]:
    """``RAW=VALUE`` -> (input x, value, how x was obtained)."""
    if "=" not in text:
        raise InputError(f"--point {text!r}: expected RAW=VALUE, e.g. 0.42=18.5")
    raw, val = text.rsplit("=", 1)
    raw, val = raw.strip(), val.strip()
    value = _float(val, text)
    p = Path(raw)
    if p.suffix.lower() in RECORD_SUFFIXES or (p.exists() and p.is_file()):
        x, n = input_from_records(raw, tag)
        return x, value, f"median of {n} reads in {raw}"
    if "/" in raw:
        if tag.protocol != "fsk":
            raise InputError(f"--point {text!r}: SENSOR/VREF codes apply to FSK tags; {tag.id!r} is analog (give pF)")
        s, r = raw.split("/", 1)
        sv, rv = _float(s, text), _float(r, text)
        if rv == 0:
            raise InputError(f"--point {text!r}: vref code is 0")
        return sv / rv, value, f"codes {raw}"
    return _float(raw, text), value, "given"


def fit_two_point(x1: float, v1: float, x2: float, v2: float) -> Tuple[float, float]:
    """(c0, c1) of the line through (x1, v1) and (x2, v2); InputError when degenerate."""
    for v in (x1, v1, x2, v2):
        if not math.isfinite(v):
            raise InputError("calibrate two-point: points must be finite numbers")
    scale = max(abs(x1), abs(x2), 1e-300)
    if abs(x2 - x1) <= 1e-9 * scale:
        raise InputError(f"calibrate two-point: both points have the same raw input ({x1:.6g}); "
                         "measure two different conditions")
    if v1 == v2:
        raise InputError(f"calibrate two-point: both points have the same value ({v1:g}); a calibration needs two different conditions")
    c1 = (v2 - v1) / (x2 - x1)
    c0 = v1 - c1 * x1
    return c0, c1


def run(args, ui) -> int:
    if getattr(args, "method", None) != "two-point":
        raise InputError("calibrate: choose a method: two-point")
    dep = load_deployment(args.deployment)
    tag = dep.find(args.tag)
    if tag is None:
        raise InputError(f"{args.deployment}: no tag with id {args.tag!r} (have: {', '.join(t.id for t in dep.tags)})")
    if len(args.point) != 2:
        raise InputError(f"calibrate two-point: give exactly two --point RAW=VALUE (got {len(args.point)})")
    (x1, v1, how1), (x2, v2, how2) = (parse_point(p, tag) for p in args.point)
    c0, c1 = fit_two_point(x1, v1, x2, v2)
    old = tag.calibration
    inp = CAL_INPUTS[tag.protocol]
    unit = args.unit or (old.unit if old is not None else None)
    if not unit:
        raise InputError(f"calibrate two-point: tag {tag.id!r} has no calibration unit yet; give --unit (e.g. %VWC)")
    cal = Calibration((c0, c1), inp, unit,
                      old.temperature_coefficient if old is not None else 0.0,
                      old.reference_temperature_c if old is not None else 25.0)
    new = dep.with_calibration(tag.id, cal)
    src = Path(args.deployment)
    out = src if args.in_place else Path(args.out) if args.out else src.with_name(f"{src.stem}.calibrated{src.suffix}")
    dump_deployment(new, out)
    xu = "ratio" if inp == "ratio" else "pF"
    ui.verbose(f"point 1: x = {x1:.6g} {xu} ({how1}) -> {v1:g} {unit}")
    ui.verbose(f"point 2: x = {x2:.6g} {xu} ({how2}) -> {v2:g} {unit}")
    ui.info(f"tag {tag.id}: value = {c0:.6g} + {c1:.6g} * {inp} [{unit}]; wrote {out}")
    return 0
