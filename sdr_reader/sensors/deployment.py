"""Deployment files: the tags of one field installation, their bands and calibrations.

A deployment file is TOML (or JSON, chosen by the ``.json`` suffix) with optional top-level
``name``/``description``, an optional ``[defaults]`` table whose keys apply to every tag that
does not set them, and one ``[[tag]]`` table per tag::

    name = "north field"

    [defaults]
    vref_expected = 1638          # expected reference code (12-bit ADC, 1.2 V of 3.0 V)
    vref_tolerance = 0.03         # relative; |vref - expected| <= tolerance * expected

    [[tag]]
    id = 7                        # FSK: the 16-bit packet tag_id (int, "7" or "0x0007")
    protocol = "fsk"
    subcarriers_hz = [100000, 150000]   # (F0, F1); default fsk-v1 pair
    [tag.calibration]
    coefficients = [-12.0, 85.0]  # ASCENDING powers: value = c0 + c1 x + c2 x^2 ...
    input = "ratio"               # FSK: sensor / vref
    unit = "%VWC"

    [[tag]]
    id = "soil-a"
    protocol = "analog"
    center_hz = 101000            # nominal band centre (Hz)
    width_hz = 1500               # band width (Hz), default 1500
    guard_hz = 1000               # guard (Hz) split half each side of the band, default 1000
    r2_ohm = 100000               # 555 parameters; defaults 100 kOhm, 47 pF, 150 pF
    cp_pf = 47
    cs_pf = 150
    [tag.calibration]
    coefficients = [-5.0, 0.25]
    input = "capacitance"         # analog: sensor capacitance in pF
    unit = "%VWC"
    temperature_coefficient = -0.02   # optional: + k (T - reference_temperature_c)
    reference_temperature_c = 25.0

Conventions: frequencies in Hz (subcarrier offsets from the carrier, positive), capacitances
in pF in the file and in :class:`TagSpec` (``*_pf``), resistance in ohm. A tag's *band* is
``center_hz +- width_hz/2``; its *occupied* interval adds ``guard_hz/2`` on each side, and the
occupied intervals of two analog tags must not overlap (touching is allowed). An FSK
subcarrier inside an analog tag's occupied interval is an error too. Every problem raises
:class:`~sdr_reader.errors.InputError` with one line naming the file and the key.
"""

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

from dsp.capacitance import frequency_range

from ..errors import InputError
from ..fileio import read_text

DEFAULT_VREF_CODE = 1638
DEFAULT_VREF_TOLERANCE = 0.03
FSK_DEFAULT_SUBCARRIERS = (100000.0, 150000.0)
ANALOG_DEFAULTS = {"r2_ohm": 100e3, "cp_pf": 47.0, "cs_pf": 150.0, "width_hz": 1500.0, "guard_hz": 1000.0}
PROTOCOLS = ("fsk", "analog")
CAL_INPUTS = {"fsk": "ratio", "analog": "capacitance"}
DEFAULT_UNITS = {"ratio": "ratio", "capacitance": "pF"}

_TOP_KEYS = {"name", "description", "defaults", "tag"}
_COMMON_KEYS = {"id", "protocol", "vref_expected", "vref_tolerance", "calibration", "description"}
_FSK_KEYS = {"subcarriers_hz"}
_ANALOG_KEYS = {"center_hz", "width_hz", "guard_hz", "r2_ohm", "cp_pf", "cs_pf"}
_DEFAULT_KEYS = {"protocol", "vref_expected", "vref_tolerance"} | _FSK_KEYS | (_ANALOG_KEYS - {"center_hz"})
_CAL_KEYS = {"coefficients", "input", "unit", "temperature_coefficient", "reference_temperature_c"}


# --------------------------------------------------------------------------- data
@dataclass(frozen=True)
class Calibration:
    """A per-tag calibration polynomial.

    ``value = sum(coefficients[k] * x**k) + temperature_coefficient * (T - reference_temperature_c)``
    with ``x`` the input quantity (``input``: "ratio" = sensor/vref code ratio for FSK,
    "capacitance" = sensor capacitance in pF for analog) and ``T`` in degrees C. Coefficients
    are in ASCENDING powers (``c0`` first).
    """

    coefficients: Tuple[float, ...] = (0.0, 1.0)
    input: str = "ratio"
    unit: str = "ratio"
    temperature_coefficient: float = 0.0
    reference_temperature_c: float = 25.0

    @property
    def has_temperature_term(self) -> bool:
        return self.temperature_coefficient != 0.0

    def polynomial(self, x: float) -> float:
        """The polynomial part (no temperature term) at ``x`` (Horner)."""
        acc = 0.0
        for c in reversed(self.coefficients):
            acc = acc * x + c
        return acc

    def apply(self, x: float, temperature_c: Optional[float] = None) -> float:
        """Engineering value at ``x``; the temperature term only when ``temperature_c`` is given."""
        v = self.polynomial(x)
        if self.has_temperature_term and temperature_c is not None:
            v += self.temperature_coefficient * (temperature_c - self.reference_temperature_c)
        return v

    def to_dict(self) -> Dict[str, Any]:
        d: Dict[str, Any] = {"coefficients": [float(c) for c in self.coefficients], "input": self.input, "unit": self.unit}
        if self.has_temperature_term:
            d["temperature_coefficient"] = self.temperature_coefficient
            d["reference_temperature_c"] = self.reference_temperature_c
        return d


def identity_calibration(protocol: str) -> Calibration:
    """The default calibration: the input quantity itself (ratio, or capacitance in pF)."""
    inp = CAL_INPUTS[protocol]
    return Calibration((0.0, 1.0), inp, DEFAULT_UNITS[inp])


@dataclass(frozen=True)
class TagSpec:
    """One tag of a deployment.

    ``id``: the tag's name as written (ints as decimal text); ``packet_id``: the integer FSK
    packet tag_id it answers to (None when ``id`` is not an integer). FSK: ``subcarriers_hz``
    = (F0, F1). Analog: ``center_hz``, ``width_hz``, ``guard_hz``, 555 parameters ``r2_ohm``,
    ``cp_pf``, ``cs_pf``. ``calibration`` is None when the file gave none (the decoder then
    uses :func:`identity_calibration`).
    """

    id: str
    protocol: str
    packet_id: Optional[int] = None
    subcarriers_hz: Optional[Tuple[float, float]] = None
    center_hz: Optional[float] = None
    width_hz: float = ANALOG_DEFAULTS["width_hz"]
    guard_hz: float = ANALOG_DEFAULTS["guard_hz"]
    r2_ohm: float = ANALOG_DEFAULTS["r2_ohm"]
    cp_pf: float = ANALOG_DEFAULTS["cp_pf"]
    cs_pf: float = ANALOG_DEFAULTS["cs_pf"]
    vref_expected: int = DEFAULT_VREF_CODE
    vref_tolerance: float = DEFAULT_VREF_TOLERANCE
    calibration: Optional[Calibration] = None
    description: str = ""

    @property
    def band(self) -> Tuple[float, float]:
        """Analog: (low, high) Hz of the band proper, centre +- width/2."""
        return (self.center_hz - self.width_hz / 2.0, self.center_hz + self.width_hz / 2.0)

    @property
    def occupied(self) -> Tuple[float, float]:
        """Analog: (low, high) Hz of band plus guard (guard/2 on each side)."""
        h = self.width_hz / 2.0 + self.guard_hz / 2.0
        return (self.center_hz - h, self.center_hz + h)

    @property
    def effective_calibration(self) -> Calibration:
        return self.calibration if self.calibration is not None else identity_calibration(self.protocol)

    def physical_range_hz(self) -> Tuple[float, float]:
        """Analog: (F_min, F_max) Hz reachable by this tag's 555 (Csens from inf to 0)."""
        return frequency_range(self.r2_ohm, self.cp_pf * 1e-12, self.cs_pf * 1e-12)

    def to_dict(self) -> Dict[str, Any]:
        """The tag as a deployment-file table (what :func:`dump_deployment` writes)."""
        d: Dict[str, Any] = {"id": self.packet_id if self.packet_id is not None and self.id == str(self.packet_id) else self.id,
                             "protocol": self.protocol}
        if self.description:
            d["description"] = self.description
        if self.protocol == "fsk":
            d["subcarriers_hz"] = [float(f) for f in self.subcarriers_hz]
        else:
            d.update(center_hz=self.center_hz, width_hz=self.width_hz, guard_hz=self.guard_hz,
                     r2_ohm=self.r2_ohm, cp_pf=self.cp_pf, cs_pf=self.cs_pf)
        d["vref_expected"] = self.vref_expected
        d["vref_tolerance"] = self.vref_tolerance
        if self.calibration is not None:
            d["calibration"] = self.calibration.to_dict()
        return d


@dataclass(frozen=True)
class Deployment:
    """The validated tags of a deployment file (``source``: the file it came from, or "")."""

    tags: Tuple[TagSpec, ...] = ()
    name: str = ""
    description: str = ""
    source: str = ""

    def of_protocol(self, protocol: str) -> Tuple[TagSpec, ...]:
        """Tags of one protocol ("fsk" or "analog"), in file order."""
        return tuple(t for t in self.tags if t.protocol == protocol)

    def find(self, tag_id: Union[int, str, None], protocol: Optional[str] = None) -> Optional[TagSpec]:
        """The tag answering to ``tag_id`` (None when unknown).

        An int matches ``packet_id``; a string matches ``id`` exactly, else, when it parses as
        an integer ("7", "0x0007"), ``packet_id``. ``protocol`` restricts the search.
        """
        if tag_id is None:
            return None
        cands = self.tags if protocol is None else self.of_protocol(protocol)
        if isinstance(tag_id, bool):
            return None
        if isinstance(tag_id, int):
            return next((t for t in cands if t.packet_id == tag_id), None)
        s = str(tag_id)
        hit = next((t for t in cands if t.id == s), None)
        if hit is not None:
            return hit
        n = _parse_int(s)
        if n is None:
            return None
        return next((t for t in cands if t.packet_id == n), None)

    def with_calibration(self, tag_id: Union[int, str], calibration: Calibration) -> "Deployment":
        """A copy with one tag's calibration replaced (InputError when the tag is unknown)."""
        tag = self.find(tag_id)
        if tag is None:
            raise InputError(f"{self.source or 'deployment'}: no tag with id {tag_id!r}")
        want = CAL_INPUTS[tag.protocol]
        if calibration.input != want:
            raise InputError(f"{self.source or 'deployment'}: tag {tag.id!r} is {tag.protocol}; its calibration input must be {want!r}")
        return replace(self, tags=tuple(replace(t, calibration=calibration) if t is tag else t for t in self.tags))

    def to_dict(self) -> Dict[str, Any]:
        d: Dict[str, Any] = {}
        if self.name:
            d["name"] = self.name
        if self.description:
            d["description"] = self.description
        d["tag"] = [t.to_dict() for t in self.tags]
        return d


# --------------------------------------------------------------------------- loading
def _parse_int(s: str) -> Optional[int]:
    s = s.strip()
    try:
        return int(s, 0)
    except ValueError:
        try:
            return int(s, 10)  # "007" is not valid with base 0
        except ValueError:
            return None


def _read_toml_text(text: str, where: str) -> Dict[str, Any]:
    try:
        from .toml_loader import loads as project_loads  # tomllib / tomli with one-line errors
    except ImportError:
        project_loads = None
    if project_loads is not None:
        return project_loads(text, where)
    try:
        import tomllib as _toml  # Python >= 3.11
    except ImportError:
        try:
            import tomli as _toml  # type: ignore
        except ImportError:
            raise InputError(f"{where}: reading TOML on Python < 3.11 needs the 'tomli' package "
                             "(pip install tomli), or give the deployment as .json") from None
    try:
        return _toml.loads(text)
    except Exception as e:  # tomllib.TOMLDecodeError
        raise InputError(f"{where}: not valid TOML: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None


def read_mapping(path: Union[str, Path]) -> Dict[str, Any]:
    """Parse a TOML (or ``.json``) file into a dict; InputError for unreadable or invalid files."""
    p = Path(path)
    where = str(p)
    text = read_text(p)
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(f"{where}: not valid JSON: {e}") from None
    else:
        data = _read_toml_text(text, where)
    if not isinstance(data, dict):
        raise InputError(f"{where}: the top level must be a table/object")
    return data


def load_deployment(path: Union[str, Path], tag_defaults: Optional[Mapping[str, Any]] = None) -> Deployment:
    """Read and validate a deployment file (TOML, or JSON by suffix).

    ``tag_defaults``: defaults from a profile (e.g. an analog profile's R2/Cp/Cs, band width
    and guard), applied under the file's own ``[defaults]``. A JSON file whose top level has
    a ``deployment`` object and no ``tag`` (a simulator's ``BASE.truth.json``) is read from
    that object.
    """
    data = read_mapping(path)
    if "deployment" in data and isinstance(data["deployment"], dict) and "tag" not in data:
        data = data["deployment"]  # a simulator's BASE.truth.json carries its tags' deployment
    return parse_deployment(data, str(path), tag_defaults)


def _num(v: Any, key: str, where: str, *, positive=False, nonneg=False, integer=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(f"{where}: {key} must be a number (got {v!r})")
    if not math.isfinite(v):
        raise InputError(f"{where}: {key} must be finite (got {v!r})")
    if integer and int(v) != v:
        raise InputError(f"{where}: {key} must be an integer (got {v!r})")
    if positive and not v > 0:
        raise InputError(f"{where}: {key} must be > 0 (got {v!r})")
    if nonneg and v < 0:
        raise InputError(f"{where}: {key} must be >= 0 (got {v!r})")
    return int(v) if integer else float(v)


def _check_keys(d: Mapping[str, Any], allowed: Iterable[str], where: str) -> None:
    allowed = set(allowed)
    for k in d:
        if k not in allowed:
            hint = " (did you mean 'tag'?)" if k == "tags" else ""
            raise InputError(f"{where}: unknown key {k!r}{hint}; allowed: {', '.join(sorted(allowed))}")


def parse_calibration(d: Any, protocol: str, where: str) -> Calibration:
    """Validate one ``calibration`` table for a tag of ``protocol``."""
    if not isinstance(d, dict):
        raise InputError(f"{where}: must be a table")
    _check_keys(d, _CAL_KEYS, where)
    want = CAL_INPUTS[protocol]
    inp = d.get("input", want)
    if inp not in CAL_INPUTS.values():
        raise InputError(f"{where}.input: must be 'ratio' or 'capacitance' (got {inp!r})")
    if inp != want:
        raise InputError(f"{where}.input: a {protocol} tag is calibrated in {want!r}, not {inp!r}")
    if "coefficients" not in d:
        raise InputError(f"{where}.coefficients is missing")
    co = d["coefficients"]
    if not isinstance(co, (list, tuple)) or not co:
        raise InputError(f"{where}.coefficients: must be a non-empty list of numbers, c0 first")
    coeffs = tuple(_num(c, f"coefficients[{i}]", where) for i, c in enumerate(co))
    unit = d.get("unit", DEFAULT_UNITS[inp])
    if not isinstance(unit, str):
        raise InputError(f"{where}.unit: must be text (got {unit!r})")
    tc = _num(d.get("temperature_coefficient", 0.0), "temperature_coefficient", where)
    tref = _num(d.get("reference_temperature_c", 25.0), "reference_temperature_c", where)
    if tref < -273.15:
        raise InputError(f"{where}.reference_temperature_c: below absolute zero (got {tref!r})")
    return Calibration(coeffs, inp, unit, tc, tref)


def _parse_tag(raw: Any, defaults: Dict[str, Any], index: int, src: str) -> TagSpec:
    where0 = f"{src}: tag[{index}]"
    if not isinstance(raw, dict):
        raise InputError(f"{where0}: must be a table")
    if "id" not in raw:
        raise InputError(f"{where0}.id is missing")
    rid = raw["id"]
    if isinstance(rid, bool) or not isinstance(rid, (int, str)) or (isinstance(rid, str) and not rid.strip()):
        raise InputError(f"{where0}.id: must be a non-empty string or an integer (got {rid!r})")
    if isinstance(rid, int):
        if not 0 <= rid <= 0xFFFF:
            raise InputError(f"{where0}.id: integer ids are 16-bit packet ids, 0..65535 (got {rid})")
        tid, pid = str(rid), rid
    else:
        tid = rid.strip()
        pid = _parse_int(tid)
        if pid is not None and not 0 <= pid <= 0xFFFF:
            pid = None
    where = f"{src}: tag[{index}] ({tid!r})"
    d = dict(defaults)
    d.update(raw)
    proto = d.get("protocol")
    if proto is None:
        raise InputError(f"{where}.protocol is missing (fsk or analog)")
    if proto not in PROTOCOLS:
        raise InputError(f"{where}.protocol: must be 'fsk' or 'analog' (got {proto!r})")
    allowed = _COMMON_KEYS | (_FSK_KEYS if proto == "fsk" else _ANALOG_KEYS)
    _check_keys(raw, allowed, where)
    # defaults may carry keys of the other protocol: drop them for this tag
    d = {k: v for k, v in d.items() if k in allowed}

    vexp = _num(d.get("vref_expected", DEFAULT_VREF_CODE), "vref_expected", where, integer=True)
    if not 1 <= vexp <= 4095:
        raise InputError(f"{where}.vref_expected: must be a 12-bit code 1..4095 (got {vexp})")
    vtol = _num(d.get("vref_tolerance", DEFAULT_VREF_TOLERANCE), "vref_tolerance", where)
    if not 0 < vtol < 1:
        raise InputError(f"{where}.vref_tolerance: must be a fraction in (0, 1) (got {vtol})")
    desc = d.get("description", "")
    if not isinstance(desc, str):
        raise InputError(f"{where}.description: must be text")
    cal = parse_calibration(d["calibration"], proto, f"{where}.calibration") if "calibration" in d else None
    kw: Dict[str, Any] = dict(id=tid, protocol=proto, packet_id=pid, vref_expected=vexp, vref_tolerance=vtol,
                              calibration=cal, description=desc)
    if proto == "fsk":
        sc = d.get("subcarriers_hz", list(FSK_DEFAULT_SUBCARRIERS))
        if not isinstance(sc, (list, tuple)) or len(sc) != 2:
            raise InputError(f"{where}.subcarriers_hz: must be a pair [F0, F1] in Hz (got {sc!r})")
        f0 = _num(sc[0], "subcarriers_hz[0]", where, positive=True)
        f1 = _num(sc[1], "subcarriers_hz[1]", where, positive=True)
        if f0 == f1:
            raise InputError(f"{where}.subcarriers_hz: F0 and F1 must differ (both {f0:g} Hz)")
        kw["subcarriers_hz"] = (f0, f1)
    else:
        if "center_hz" not in d:
            raise InputError(f"{where}.center_hz is missing (the band's nominal centre, Hz)")
        kw["center_hz"] = _num(d["center_hz"], "center_hz", where, positive=True)
        kw["width_hz"] = _num(d.get("width_hz", ANALOG_DEFAULTS["width_hz"]), "width_hz", where, positive=True)
        kw["guard_hz"] = _num(d.get("guard_hz", ANALOG_DEFAULTS["guard_hz"]), "guard_hz", where, nonneg=True)
        kw["r2_ohm"] = _num(d.get("r2_ohm", ANALOG_DEFAULTS["r2_ohm"]), "r2_ohm", where, positive=True)
        kw["cp_pf"] = _num(d.get("cp_pf", ANALOG_DEFAULTS["cp_pf"]), "cp_pf", where, positive=True)
        kw["cs_pf"] = _num(d.get("cs_pf", ANALOG_DEFAULTS["cs_pf"]), "cs_pf", where, positive=True)
        if kw["width_hz"] / 2 >= kw["center_hz"]:
            raise InputError(f"{where}.width_hz: the band {kw['width_hz']:g} Hz wide reaches 0 Hz from centre {kw['center_hz']:g} Hz")
    tag = TagSpec(**kw)
    if proto == "analog":
        fmin, fmax = tag.physical_range_hz()
        lo, hi = tag.band
        if hi <= fmin or lo > fmax:
            raise InputError(f"{where}.center_hz: band {lo:.0f}-{hi:.0f} Hz is outside what R2={tag.r2_ohm:g} ohm, "
                             f"Cp={tag.cp_pf:g} pF, Cs={tag.cs_pf:g} pF can reach ({fmin:.0f}-{fmax:.0f} Hz)")
    return tag


def parse_deployment(data: Mapping[str, Any], source: str = "deployment",
                     tag_defaults: Optional[Mapping[str, Any]] = None) -> Deployment:
    """Validate a parsed deployment mapping (see the module docstring for the schema).

    ``tag_defaults`` (keys of ``[defaults]``) sit under the file's own ``[defaults]``.
    """
    _check_keys(data, _TOP_KEYS, source)
    file_defaults = data.get("defaults", {})
    if not isinstance(file_defaults, dict):
        raise InputError(f"{source}: defaults must be a table")
    _check_keys(file_defaults, _DEFAULT_KEYS, f"{source}: defaults")
    defaults = dict(tag_defaults or {})
    _check_keys(defaults, _DEFAULT_KEYS, f"{source}: profile defaults")
    defaults.update(file_defaults)
    raw_tags = data.get("tag", [])
    if isinstance(raw_tags, dict):
        raw_tags = [raw_tags]
    if not isinstance(raw_tags, list):
        raise InputError(f"{source}: tag must be an array of tables ([[tag]])")
    if not raw_tags:
        raise InputError(f"{source}: no tags (add at least one [[tag]] table)")
    tags = [_parse_tag(t, defaults, i, source) for i, t in enumerate(raw_tags)]
    _check_unique(tags, source)
    check_band_plan(tags, source)
    name = data.get("name", "")
    desc = data.get("description", "")
    if not isinstance(name, str) or not isinstance(desc, str):
        raise InputError(f"{source}: name and description must be text")
    return Deployment(tuple(tags), name, desc, source)


def _check_unique(tags: Sequence[TagSpec], source: str) -> None:
    seen: Dict[str, int] = {}
    pids: Dict[Tuple[str, int], int] = {}
    for i, t in enumerate(tags):
        if t.id in seen:
            raise InputError(f"{source}: tag[{i}].id: {t.id!r} repeats tag[{seen[t.id]}]")
        seen[t.id] = i
        if t.packet_id is not None:
            key = (t.protocol, t.packet_id)
            if key in pids:
                raise InputError(f"{source}: tag[{i}].id: packet id {t.packet_id} repeats tag[{pids[key]}]")
            pids[key] = i


def check_band_plan(tags: Sequence[TagSpec], source: str = "deployment") -> None:
    """InputError when two analog tags' occupied intervals overlap or an FSK subcarrier
    falls inside an analog tag's occupied interval."""
    analog = sorted(((t.occupied, i, t) for i, t in enumerate(tags) if t.protocol == "analog"), key=lambda x: x[0])
    for (a, ia, ta), (b, ib, tb) in zip(analog, analog[1:]):
        if b[0] < a[1]:
            raise InputError(f"{source}: tag[{ib}].center_hz: band+guard {b[0]:.0f}-{b[1]:.0f} Hz of {tb.id!r} "
                             f"overlaps {a[0]:.0f}-{a[1]:.0f} Hz of tag[{ia}] {ta.id!r}")
    for i, t in enumerate(tags):
        if t.protocol != "fsk":
            continue
        for f in t.subcarriers_hz:
            for (lo, hi), j, ta in analog:
                if lo <= f <= hi:
                    raise InputError(f"{source}: tag[{i}].subcarriers_hz: {f:g} Hz lies in the band of analog tag[{j}] {ta.id!r}")


# --------------------------------------------------------------------------- writing
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(float(v)) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def deployment_to_toml(dep: Deployment) -> str:
    """TOML text of a deployment (round-trips through :func:`parse_deployment`)."""
    d = dep.to_dict()
    lines: List[str] = []
    for k in ("name", "description"):
        if k in d:
            lines.append(f"{k} = {_toml_value(d[k])}")
    for t in d["tag"]:
        lines.append("")
        lines.append("[[tag]]")
        cal = t.pop("calibration", None)
        for k, v in t.items():
            lines.append(f"{k} = {_toml_value(v)}")
        if cal is not None:
            lines.append("[tag.calibration]")
            for k, v in cal.items():
                lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def dump_deployment(dep: Deployment, path: Union[str, Path]) -> None:
    """Write a deployment as TOML, or JSON when ``path`` ends in ``.json``."""
    p = Path(path)
    text = json.dumps(dep.to_dict(), indent=2) + "\n" if p.suffix.lower() == ".json" else deployment_to_toml(dep)
    try:
        p.write_text(text, encoding="utf-8")
    except OSError as e:
        raise InputError(f"{p}: cannot write ({e})") from None
