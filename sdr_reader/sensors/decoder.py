"""Sensor decoder: engineering values with units from raw tag codes or frequencies.

* FSK (``fsk-v1`` and user profiles): ``ratio = sensor / vref`` (supply-independent), then
  ``value = poly(ratio)`` through the tag's calibration (default: the ratio, unit "ratio").
  The reference check :func:`vref_ok` accepts ``|vref - expected| <= tolerance * expected``
  (defaults 1638 and 3 %); a read that fails it gets ``value = None``.
* Analog (``analog-555``): frequency F (Hz) -> Ceff -> Csens (pF) through
  :mod:`dsp.capacitance` with the tag's R2/Cp/Cs, then ``value = poly(Csens in pF)``
  (default: the capacitance, unit "pF"). A frequency without a physical capacitance gives
  NaN capacitances, ``valid = False`` and ``value = None``.

Calibrations are looked up per tag in a :class:`~sdr_reader.sensors.deployment.Deployment`
(:meth:`SensorDecoder.tag`); unknown tags use the defaults (fsk-v1 / analog-555 parts and
the identity calibration).
"""

import math
from dataclasses import dataclass
from typing import Optional, Union

import numpy as np

from dsp.capacitance import sensor_from_frequency

from .deployment import (ANALOG_DEFAULTS, DEFAULT_VREF_CODE, DEFAULT_VREF_TOLERANCE, Calibration, Deployment,
                         TagSpec, identity_calibration)


def vref_ok(vref_code: Optional[float], expected: float = DEFAULT_VREF_CODE,
            tolerance: float = DEFAULT_VREF_TOLERANCE) -> bool:
    """True when the reported reference code is within ``tolerance`` (relative) of ``expected``.

    None, NaN and non-numbers give False. The bound is inclusive: with the defaults codes
    1589..1687 pass (1638 +- 49.14).
    """
    if vref_code is None or isinstance(vref_code, bool):
        return False
    try:
        v = float(vref_code)
    except (TypeError, ValueError):
        return False
    if not math.isfinite(v):
        return False
    return abs(v - expected) <= tolerance * expected + 1e-9


def _finite_or_none(x: float) -> Optional[float]:
    return float(x) if x is not None and math.isfinite(x) else None


@dataclass(frozen=True)
class FskValue:
    """Decoded FSK reading: ``ratio`` sensor/vref (None when vref is 0), ``value`` in ``unit``
    (None when vref_ok is False or the ratio is undefined), ``temperature_corrected`` True when
    the calibration's temperature term was applied."""

    ratio: Optional[float]
    value: Optional[float]
    unit: str
    vref_ok: bool
    temperature_corrected: bool = False


@dataclass(frozen=True)
class AnalogValue:
    """Decoded analog estimate: ``frequency_hz`` as given, ``ceff_pf``/``capacitance_pf``
    (sensor capacitance) in pF (NaN when invalid), ``valid`` (physical frequency), ``in_band``
    (inside the tag's band; True without a band), ``value`` in ``unit`` (None when invalid)."""

    frequency_hz: float
    ceff_pf: float
    capacitance_pf: float
    valid: bool
    in_band: bool
    value: Optional[float]
    unit: str
    temperature_corrected: bool = False


def _calibrated(cal: Calibration, x: float, temperature_c: Optional[float]):
    v = cal.apply(x, temperature_c)
    return _finite_or_none(v), bool(cal.has_temperature_term and temperature_c is not None)


def decode_fsk(sensor_code: float, vref_code: float, tag: Optional[TagSpec] = None,
               temperature_c: Optional[float] = None) -> FskValue:
    """Ratio, reference check and calibrated value of one FSK reading for ``tag`` (None: defaults)."""
    cal = tag.effective_calibration if tag is not None else identity_calibration("fsk")
    exp = tag.vref_expected if tag is not None else DEFAULT_VREF_CODE
    tol = tag.vref_tolerance if tag is not None else DEFAULT_VREF_TOLERANCE
    ok = vref_ok(vref_code, exp, tol)
    try:
        s, r = float(sensor_code), float(vref_code)
    except (TypeError, ValueError):
        return FskValue(None, None, cal.unit, ok)
    ratio = s / r if r != 0 and math.isfinite(s) and math.isfinite(r) else None
    if ratio is None or not ok:
        return FskValue(ratio, None, cal.unit, ok)
    value, tcorr = _calibrated(cal, ratio, temperature_c)
    return FskValue(ratio, value, cal.unit, ok, tcorr)


def decode_analog(frequency_hz: float, tag: Optional[TagSpec] = None,
                  temperature_c: Optional[float] = None) -> AnalogValue:
    """Frequency (Hz) -> Ceff, Csens (pF) and calibrated value for ``tag`` (None: analog-555 parts)."""
    if tag is not None:
        r2, cp, cs = tag.r2_ohm, tag.cp_pf, tag.cs_pf
        cal = tag.effective_calibration
    else:
        r2, cp, cs = ANALOG_DEFAULTS["r2_ohm"], ANALOG_DEFAULTS["cp_pf"], ANALOG_DEFAULTS["cs_pf"]
        cal = identity_calibration("analog")
    f = float(frequency_hz) if frequency_hz is not None else float("nan")
    ceff, csens, valid = sensor_from_frequency(f, r2, cp * 1e-12, cs * 1e-12)
    ceff_pf, csens_pf, valid = float(ceff) * 1e12, float(csens) * 1e12, bool(valid)
    in_band = True
    if tag is not None and tag.center_hz is not None:
        lo, hi = tag.band
        in_band = bool(lo <= f <= hi)
    if not valid:
        return AnalogValue(f, ceff_pf, csens_pf, False, in_band, None, cal.unit)
    value, tcorr = _calibrated(cal, csens_pf, temperature_c)
    return AnalogValue(f, ceff_pf, csens_pf, True, in_band, value, cal.unit, tcorr)


class SensorDecoder:
    """Per-tag decoding through a deployment (or the defaults when ``deployment`` is None).

    >>> dec = SensorDecoder(load_deployment("field.toml"))
    >>> dec.fsk(7, sensor=812, vref=1638).value
    >>> dec.analog("soil-a", 101234.5).capacitance_pf
    """

    def __init__(self, deployment: Optional[Deployment] = None):
        self.deployment = deployment

    def tag(self, tag_id: Union[int, str, None], protocol: Optional[str] = None) -> Optional[TagSpec]:
        """The deployment's entry for ``tag_id`` (int packet id or string id), else None."""
        if self.deployment is None:
            return None
        return self.deployment.find(tag_id, protocol)

    def calibration(self, tag_id: Union[int, str, None], protocol: str) -> Calibration:
        """The calibration that applies to ``tag_id`` (identity when none is configured)."""
        t = self.tag(tag_id, protocol)
        return t.effective_calibration if t is not None else identity_calibration(protocol)

    def fsk(self, tag_id: Union[int, str, None], sensor: float, vref: float,
            temperature_c: Optional[float] = None) -> FskValue:
        return decode_fsk(sensor, vref, self.tag(tag_id, "fsk"), temperature_c)

    def analog(self, tag_id: Union[int, str, None], frequency_hz: float,
               temperature_c: Optional[float] = None) -> AnalogValue:
        return decode_analog(frequency_hz, self.tag(tag_id, "analog"), temperature_c)


def analog_values(frequency_hz, tag: Optional[TagSpec] = None) -> np.ndarray:
    """Vectorized sensor capacitance (pF) for an array of frequencies (NaN where invalid)."""
    if tag is not None:
        r2, cp, cs = tag.r2_ohm, tag.cp_pf, tag.cs_pf
    else:
        r2, cp, cs = ANALOG_DEFAULTS["r2_ohm"], ANALOG_DEFAULTS["cp_pf"], ANALOG_DEFAULTS["cs_pf"]
    _, csens, _ = sensor_from_frequency(np.asarray(frequency_hz, float), r2, cp * 1e-12, cs * 1e-12)
    return csens * 1e12
