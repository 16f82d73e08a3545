"""Analog (frequency-coded) tag profiles: the ``analog-555`` defaults and user profile files.

A profile describes a tag *family* (its 555 parts and band plan) and the receiver settings;
a deployment (``deployment.py``) then lists the individual tags. Profile file (TOML, or JSON
by suffix), every key optional::

    name = "my-555"
    protocol = "analog"            # if given, must be "analog"
    r2_ohm = 100000                # 555 timing resistor (ohm)
    cp_pf = 47                     # parallel capacitance (pF)
    cs_pf = 150                    # series capacitor (pF)
    sensor_range_pf = [5.5, 455]   # sensor capacitance range (pF): sets the default band
    width_hz = 1500                # per-tag band width (Hz) in deployments
    guard_hz = 1000                # per-tag guard (Hz)
    window_s = 0.5                 # estimate window (s)
    harmonics = [1, 3]             # odd harmonics whose line pairs are combined
    cfo_search_hz = 250000         # carrier search range +- (Hz) around the SDR centre
    carrier_min_snr_db = 25        # carrier detection threshold (peak bin over noise bin)
    min_snr_db = 12                # tag detection threshold (fundamental line, bin SNR)

Without a deployment, the receiver looks for one tag of the profile anywhere in the band its
``sensor_range_pf`` spans (analog-555: about 45.1-137.9 kHz).
"""

import math
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

from dsp.capacitance import frequency_from_sensor

from ..errors import InputError
from .deployment import TagSpec, read_mapping


@dataclass(frozen=True)
class AnalogProfile:
    """Receiver and tag-family settings (units in the field names; see the module docstring)."""

    name: str = "analog-555"
    r2_ohm: float = 100e3
    cp_pf: float = 47.0
    cs_pf: float = 150.0
    sensor_range_pf: Tuple[float, float] = (5.5, 455.0)
    width_hz: float = 1500.0
    guard_hz: float = 1000.0
    window_s: float = 0.5
    harmonics: Tuple[int, ...] = (1, 3)
    cfo_search_hz: float = 250e3
    carrier_min_snr_db: float = 25.0
    min_snr_db: float = 12.0

    def frequency_span_hz(self) -> Tuple[float, float]:
        """(low, high) Hz of F over ``sensor_range_pf`` (largest capacitance = lowest F)."""
        f = [float(frequency_from_sensor(c * 1e-12, self.r2_ohm, self.cp_pf * 1e-12, self.cs_pf * 1e-12))
             for c in self.sensor_range_pf]
        return (min(f), max(f))

    def tag_defaults(self) -> Dict[str, Any]:
        """Keys for :func:`~sdr_reader.sensors.deployment.load_deployment`'s ``tag_defaults``."""
        return {"r2_ohm": self.r2_ohm, "cp_pf": self.cp_pf, "cs_pf": self.cs_pf,
                "width_hz": self.width_hz, "guard_hz": self.guard_hz}

    def default_tag(self) -> TagSpec:
        """The single wide-band tag used when no deployment is given (id = profile name)."""
        lo, hi = self.frequency_span_hz()
        return TagSpec(id=self.name, protocol="analog", center_hz=(lo + hi) / 2, width_hz=hi - lo,
                       guard_hz=self.guard_hz, r2_ohm=self.r2_ohm, cp_pf=self.cp_pf, cs_pf=self.cs_pf)


ANALOG_555 = AnalogProfile()

_KEYS = {f.name for f in fields(AnalogProfile)} | {"protocol", "description"}


def _pos(d, key, where, integer=False, allow_zero=False):
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"{where}: {key} must be a finite number (got {v!r})")
    if v < 0 or (v == 0 and not allow_zero):
        raise InputError(f"{where}: {key} must be > 0 (got {v!r})")
    return float(v)


def parse_analog_profile(data: Mapping[str, Any], where: str = "profile") -> AnalogProfile:
    """Validate a profile mapping on top of the analog-555 defaults (one-line InputErrors)."""
    for k in data:
        if k not in _KEYS:
            raise InputError(f"{where}: unknown key {k!r}; allowed: {', '.join(sorted(_KEYS))}")
    if data.get("protocol", "analog") != "analog":
        raise InputError(f"{where}: protocol must be 'analog' for --protocol analog (got {data['protocol']!r})")
    kw: Dict[str, Any] = {}
    if "name" in data:
        if not isinstance(data["name"], str) or not data["name"].strip():
            raise InputError(f"{where}: name must be non-empty text")
        kw["name"] = data["name"].strip()
    for k in ("r2_ohm", "cp_pf", "cs_pf", "width_hz", "window_s", "cfo_search_hz"):
        if k in data:
            kw[k] = _pos(data, k, where)
    if "guard_hz" in data:
        kw["guard_hz"] = _pos(data, "guard_hz", where, allow_zero=True)
    for k in ("carrier_min_snr_db", "min_snr_db"):
        if k in data:
            v = data[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"{where}: {k} must be a finite number (got {v!r})")
            kw[k] = float(v)
    if "sensor_range_pf" in data:
        r = data["sensor_range_pf"]
        if not isinstance(r, (list, tuple)) or len(r) != 2:
            raise InputError(f"{where}: sensor_range_pf must be [low, high] in pF")
        lo = _pos({"sensor_range_pf[0]": r[0]}, "sensor_range_pf[0]", where, allow_zero=True)
        hi = _pos({"sensor_range_pf[1]": r[1]}, "sensor_range_pf[1]", where)
        if not lo < hi:
            raise InputError(f"{where}: sensor_range_pf must be increasing (got {list(r)})")
        kw["sensor_range_pf"] = (lo, hi)
    if "harmonics" in data:
        h = data["harmonics"]
        if (not isinstance(h, (list, tuple)) or not h
                or any(isinstance(k, bool) or not isinstance(k, int) or k < 1 or k % 2 == 0 for k in h)):
            raise InputError(f"{where}: harmonics must be a list of odd integers >= 1, e.g. [1, 3] (got {h!r})")
        if 1 not in h:
            raise InputError(f"{where}: harmonics must include the fundamental 1 (got {h!r})")
        kw["harmonics"] = tuple(sorted(set(int(k) for k in h)))
    prof = replace(ANALOG_555, **kw)
    if prof.window_s > 60:
        raise InputError(f"{where}: window_s {prof.window_s:g} s is too long (at most 60 s)")
    return prof


def load_analog_profile(path: Optional[Union[str, Path]]) -> AnalogProfile:
    """The profile in ``path`` (TOML/JSON), or analog-555 when ``path`` is None."""
    if path is None:
        return ANALOG_555
    return parse_analog_profile(read_mapping(path), str(path))


def check_rate(profile: AnalogProfile, rate: float, tags, where: str = "capture") -> None:
    """InputError when a tag's fundamental lines cannot fit below Nyquist at ``rate`` with the
    carrier anywhere in the search range."""
    for t in tags:
        hi = t.occupied[1]
        if hi >= rate / 2:
            raise InputError(f"{where}: tag {t.id!r} band reaches {hi:.0f} Hz, above the Nyquist "
                             f"frequency {rate / 2:.0f} Hz of this capture")
