"""FSK tag profiles: the ``fsk-v1`` default and user profiles in TOML.

A profile describes one tag family: modulation, packet layout, CRC, field roles, and
optionally the tags themselves (their subcarrier pairs for FDMA and per-tag calibration,
in the deployment schema of :mod:`sdr_reader.sensors.deployment`). Every key is optional
and defaults to ``fsk-v1`` (docs/sensor-tags.md)::

    name = "fsk-v1"
    f0_hz = 100000            # subcarrier of a 0 bit, Hz
    f1_hz = 150000            # subcarrier of a 1 bit, Hz
    bit_rate = 1000           # bit/s
    clock_tolerance = 0.025   # searched tag clock error, relative (+-2.5 %)
    harmonics = [1]           # odd harmonic orders used when they fit in the band ([1, 3] adds the 3rd)
    detector = "auto"         # auto | coherent | noncoherent
    threshold = 6.0           # detection threshold, noise sigmas of the header correlation
    polarity = "normal"       # normal | inverted | auto (try both: real-data traces)
    preamble = "0xAAAA"       # "0x.." hex (4 bits a digit), "0b.." or "1010.." bit strings, "" none
    sync = "0x2DD4"
    crc = "crc16_ccitt_false" # or "none"
    crc_fields = ["tag_id", "seq", "sensor", "vref"]   # default: every field
    id_field = "tag_id"       # field roles ("" when the packet has none)
    seq_field = "seq"
    sensor_field = "sensor"
    vref_field = "vref"

    [[field]]                 # packet fields after the sync, MSB first
    name = "tag_id"
    bits = 16
    ...

    [[tag]]                   # optional: tags of this family (deployment schema)
    id = 7
    subcarriers_hz = [100000, 150000]
    [tag.calibration]
    coefficients = [-12.0, 85.0]
    unit = "%VWC"

Validation raises :class:`~sdr_reader.errors.InputError` with one line naming the file and
the key: unknown keys, bad types, impossible bit rates (a bit shorter than two subcarrier
cycles, or tones closer than the bit rate), overlapping subcarrier bands (F0/F1 of one
pair closer than a bit rate, or the bands of different tags' pairs), and, once the capture's rate is known
(:func:`check_rate`), subcarriers above the Nyquist frequency.
"""

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

from dsp.fsk import CRC_KINDS, FskConfig, PacketFormat, line_half_width

from ..errors import InputError
from .deployment import Deployment, parse_deployment
from .toml_loader import load as load_toml

_KEYS = {"name", "description", "f0_hz", "f1_hz", "bit_rate", "clock_tolerance", "harmonics", "detector",
         "threshold", "polarity", "preamble", "sync", "crc", "crc_fields", "id_field", "seq_field",
         "sensor_field", "vref_field", "field", "tag", "defaults"}
_FIELD_KEYS = {"name", "bits"}
_ROLE_KEYS = ("id_field", "seq_field", "sensor_field", "vref_field")


@dataclass(frozen=True)
class FskProfile:
    """A validated FSK profile.

    ``config``: modulation of the default pair; ``fmt``: packet layout; ``polarity``:
    "normal"/"inverted"/"auto"; field roles name which packet fields are the tag id,
    sequence counter, sensor code and reference code ("" = none); ``deployment``: tags the
    profile lists (None when it lists none); ``source``: the file ("" for built-ins).
    """

    name: str
    config: FskConfig
    fmt: PacketFormat
    polarity: str = "normal"
    id_field: str = "tag_id"
    seq_field: str = "seq"
    sensor_field: str = "sensor"
    vref_field: str = "vref"
    deployment: Optional[Deployment] = None
    source: str = ""
    description: str = ""

    def pairs(self, deployment: Optional[Deployment] = None) -> List[Tuple[float, float]]:
        """Subcarrier pairs (F0, F1) to listen on: from ``deployment`` (else the profile's own
        tags), in file order without repeats; the profile's pair when no tags are listed."""
        dep = deployment if deployment is not None else self.deployment
        out: List[Tuple[float, float]] = []
        if dep is not None:
            for t in dep.of_protocol("fsk"):
                sc = tuple(float(f) for f in t.subcarriers_hz)
                if sc not in out:
                    out.append(sc)
        return out or [(self.config.f0_hz, self.config.f1_hz)]

    def config_for(self, pair: Tuple[float, float]) -> FskConfig:
        return replace(self.config, f0_hz=float(pair[0]), f1_hz=float(pair[1]))


def fsk_v1() -> FskProfile:
    """The built-in default profile (docs/sensor-tags.md ``fsk-v1``)."""
    from dsp.fsk import fsk_v1_format

    return FskProfile("fsk-v1", FskConfig(), fsk_v1_format())


def parse_bits(v: Any, key: str, where: str) -> Tuple[int, ...]:
    """"0xAAAA" (4 bits per hex digit), "0b1010" or "1010" -> bit tuple (MSB first)."""
    if not isinstance(v, str):
        raise InputError(f"{where}: {key} must be a string like \"0xAAAA\" or \"1010\" (got {v!r})")
    s = v.strip().replace("_", "").replace(" ", "")
    if s.lower().startswith("0x"):
        digits = s[2:]
        try:
            val = int(digits, 16) if digits else 0
        except ValueError:
            raise InputError(f"{where}: {key} = {v!r} is not hexadecimal") from None
        n = 4 * len(digits)
        return tuple((val >> (n - 1 - i)) & 1 for i in range(n))
    if s.lower().startswith("0b"):
        s = s[2:]
    if any(c not in "01" for c in s):
        raise InputError(f"{where}: {key} = {v!r} must be hex (0x...) or a string of 0/1 bits")
    return tuple(int(c) for c in s)


def _num(d: Dict[str, Any], key: str, default: float, where: str) -> float:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"{where}: {key} must be a finite number (got {v!r})")
    return float(v)


def _band(cfg: FskConfig, f: float) -> Tuple[float, float]:
    w = line_half_width(cfg, 1, f, 0.0)
    return f - w, f + w


def check_pair(cfg: FskConfig, where: str, key: str = "f0_hz/f1_hz") -> None:
    """Bit rate and band checks of one pair (InputError naming ``key``)."""
    f0, f1 = cfg.tones
    if f0 <= 0 or f1 <= 0:
        raise InputError(f"{where}: {key}: subcarriers must be > 0 Hz (got {f0:g}, {f1:g})")
    if cfg.bit_rate > min(f0, f1) / 2:
        raise InputError(f"{where}: bit_rate = {cfg.bit_rate:g} bit/s is impossible: a bit must hold at least two "
                         f"cycles of the lower subcarrier ({min(f0, f1):g} Hz), so at most {min(f0, f1) / 2:g} bit/s")
    if abs(f1 - f0) < cfg.bit_rate:
        raise InputError(f"{where}: bit_rate = {cfg.bit_rate:g} bit/s is impossible with tones {abs(f1 - f0):g} Hz "
                         f"apart (FSK tones must be at least one bit rate apart)")
    # clock error moves both tones together, so within a pair only the spacing matters:
    # at the tolerance's extremes the tones must still be one bit rate apart
    if abs(f1 - f0) * (1 - cfg.clock_tolerance) < cfg.bit_rate:
        raise InputError(f"{where}: {key}: tones {f0:g} and {f1:g} Hz overlap: with clock tolerance "
                         f"{cfg.clock_tolerance:g} they must stay at least one bit rate ({cfg.bit_rate:g} Hz) apart")


def check_pairs(cfg: FskConfig, pairs: Sequence[Tuple[float, float]], where: str) -> None:
    """No two subcarrier bands of different pairs may overlap (key named ``tag[i].subcarriers_hz``)."""
    bands = []
    for i, p in enumerate(pairs):
        c = replace(cfg, f0_hz=p[0], f1_hz=p[1])
        check_pair(c, where, f"tag[{i}].subcarriers_hz")
        for f in p:
            lo, hi = _band(c, f)
            for j, lo2, hi2, f2 in bands:
                if j != i and lo < hi2 and lo2 < hi:
                    raise InputError(f"{where}: tag[{i}].subcarriers_hz: {f:g} Hz (band {lo:.0f}-{hi:.0f} Hz) overlaps "
                                     f"tag[{j}]'s {f2:g} Hz (band {lo2:.0f}-{hi2:.0f} Hz)")
            bands.append((i, lo, hi, f))


def check_rate(profile: FskProfile, rate: float, pairs: Sequence[Tuple[float, float]],
               cfo_hz: float = 0.0) -> None:
    """Subcarriers must sit below Nyquist for a capture at ``rate`` with the carrier at ``cfo_hz``."""
    ny = float(rate) / 2
    for p in pairs:
        for key, f in (("f0_hz", p[0]), ("f1_hz", p[1])):
            c = profile.config_for(p)
            top = abs(cfo_hz) + f + line_half_width(c, 1, f, 0.0)
            if top >= ny:
                where = profile.source or profile.name
                raise InputError(f"{where}: {key} = {f:g} Hz is above the Nyquist limit of a {float(rate):g} S/s "
                                 f"capture ({ny:g} Hz; with clock tolerance and keying the band reaches {top:.0f} Hz)")


def parse_profile(data: Dict[str, Any], where: str = "profile") -> FskProfile:
    """Validate a parsed profile mapping (schema in the module docstring)."""
    for k in data:
        if k not in _KEYS:
            raise InputError(f"{where}: unknown key {k!r}; allowed: {', '.join(sorted(_KEYS))}")
    base = fsk_v1()
    name = data.get("name", Path(where).stem if where != "profile" else "custom")
    if not isinstance(name, str):
        raise InputError(f"{where}: name must be text")
    desc = data.get("description", "")
    harm = data.get("harmonics", list(base.config.harmonics))
    if (not isinstance(harm, list) or not harm or
            any(isinstance(h, bool) or not isinstance(h, int) or h < 1 or h % 2 == 0 or h > 15 for h in harm)):
        raise InputError(f"{where}: harmonics must be a list of odd integers 1..15 (got {harm!r})")
    det = data.get("detector", "auto")
    if det not in ("auto", "coherent", "noncoherent"):
        raise InputError(f"{where}: detector must be auto, coherent or noncoherent (got {det!r})")
    pol = data.get("polarity", "normal")
    if pol not in ("normal", "inverted", "auto"):
        raise InputError(f"{where}: polarity must be normal, inverted or auto (got {pol!r})")
    tol = _num(data, "clock_tolerance", base.config.clock_tolerance, where)
    if not 0 <= tol <= 0.1:
        raise InputError(f"{where}: clock_tolerance must be between 0 and 0.1 (got {tol:g})")
    br = _num(data, "bit_rate", base.config.bit_rate, where)
    if br <= 0:
        raise InputError(f"{where}: bit_rate must be > 0 bit/s (got {br:g})")
    thr = _num(data, "threshold", base.config.threshold, where)
    if thr <= 0:
        raise InputError(f"{where}: threshold must be > 0 (got {thr:g})")
    cfg = FskConfig(_num(data, "f0_hz", base.config.f0_hz, where), _num(data, "f1_hz", base.config.f1_hz, where),
                    br, tol, tuple(sorted(set(harm))), det, thr)
    check_pair(cfg, where)
    pre = parse_bits(data["preamble"], "preamble", where) if "preamble" in data else base.fmt.preamble
    syn = parse_bits(data["sync"], "sync", where) if "sync" in data else base.fmt.sync
    if len(pre) + len(syn) < 8:
        raise InputError(f"{where}: preamble + sync must hold at least 8 known bits to detect packets "
                         f"(got {len(pre) + len(syn)})")
    if "field" in data:
        raw = data["field"]
        if not isinstance(raw, list) or not raw:
            raise InputError(f"{where}: field must be a non-empty array of tables ([[field]] name/bits)")
        fields = []
        for i, f in enumerate(raw):
            if not isinstance(f, dict):
                raise InputError(f"{where}: field[{i}] must be a table")
            for k in f:
                if k not in _FIELD_KEYS:
                    raise InputError(f"{where}: field[{i}]: unknown key {k!r}; allowed: bits, name")
            nm, nbits = f.get("name"), f.get("bits")
            if not isinstance(nm, str) or not nm:
                raise InputError(f"{where}: field[{i}].name must be non-empty text")
            if isinstance(nbits, bool) or not isinstance(nbits, int) or not 1 <= nbits <= 32:
                raise InputError(f"{where}: field[{i}].bits must be an integer 1..32 (got {nbits!r})")
            if any(nm == g for g, _ in fields):
                raise InputError(f"{where}: field[{i}].name {nm!r} repeats")
            fields.append((nm, nbits))
        fields = tuple(fields)
    else:
        fields = base.fmt.fields
    names = [n for n, _ in fields]
    crc = data.get("crc", base.fmt.crc)
    if crc not in CRC_KINDS:
        raise InputError(f"{where}: crc must be one of {', '.join(CRC_KINDS)} (got {crc!r})")
    crc_fields = data.get("crc_fields")
    if crc_fields is not None:
        if not isinstance(crc_fields, list) or any(c not in names for c in crc_fields):
            raise InputError(f"{where}: crc_fields must list field names among {names} (got {crc_fields!r})")
        crc_fields = tuple(crc_fields)
    roles = {}
    for rk in _ROLE_KEYS:
        default = getattr(base, rk) if "field" not in data or getattr(base, rk) in names else ""
        v = data.get(rk, default)
        if not isinstance(v, str) or (v and v not in names):
            raise InputError(f"{where}: {rk} = {v!r} must name a field ({', '.join(names)}) or be \"\"")
        roles[rk] = v
    fmt = PacketFormat(pre, syn, fields, crc, crc_fields)
    dep = None
    if "tag" in data:
        defaults = data.get("defaults", {})
        if not isinstance(defaults, dict):
            raise InputError(f"{where}: defaults must be a table")
        tags = data["tag"] if isinstance(data["tag"], list) else [data["tag"]]
        tags = [dict({"protocol": "fsk"}, **t) if isinstance(t, dict) else t for t in tags]
        dep = parse_deployment({"tag": tags, "defaults": defaults}, where,
                               tag_defaults={"subcarriers_hz": [cfg.f0_hz, cfg.f1_hz]})
    prof = FskProfile(name, cfg, fmt, pol, deployment=dep, source=where, description=str(desc), **roles)
    check_pairs(cfg, prof.pairs(), where)
    return prof


def load_profile(path: Union[str, Path, None]) -> FskProfile:
    """The profile in ``path`` (TOML), or ``fsk-v1`` when ``path`` is None or "fsk-v1"."""
    if path is None or str(path) == "fsk-v1":
        return fsk_v1()
    return parse_profile(load_toml(path), str(path))
