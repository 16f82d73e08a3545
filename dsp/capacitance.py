"""555-timer frequency <-> capacitance model of frequency-coded (analog) sensor tags.

Model (``analog-555``, ``../shared/docs/sensor-tags.md``): the tag's 555 timer runs at 50 %
duty and switches its antenna load at

    F = 1 / (2 ln2 R2 (Cp + Ceff)),        Ceff = Csens Cs / (Csens + Cs)

where ``Csens`` is the sensor capacitance, ``Cs`` the series capacitor and ``Cp`` the parallel
(fixed) capacitance. Inverse:

    Ceff  = 1 / (2 ln2 R2 F) - Cp,         Csens = Cs Ceff / (Cs - Ceff)

Units: SI throughout (Hz, ohm, farad). Every function is vectorized over numpy arrays and
broadcasts its arguments. Physical range: ``Csens`` in [0, inf) maps to ``Ceff`` in [0, Cs)
and to ``F`` in (F_min, F_max] with ``F_max = 1/(2 ln2 R2 Cp)`` (no sensor) and
``F_min = 1/(2 ln2 R2 (Cp + Cs))`` (infinite sensor). A frequency outside that range, or not
finite, or not positive, has no physical capacitance: the inverse returns NaN there and a
``valid`` flag of False.
"""

from typing import Tuple

import numpy as np

TWO_LN2 = 2.0 * np.log(2.0)


def frequency_from_ceff(ceff_f, r2_ohm, cp_f):
    """Switching frequency (Hz) for an effective capacitance ``ceff_f`` (F)."""
    return 1.0 / (TWO_LN2 * np.asarray(r2_ohm, float) * (np.asarray(cp_f, float) + np.asarray(ceff_f, float)))


def ceff_from_sensor(csens_f, cs_f):
    """Series combination Ceff = Csens Cs / (Csens + Cs) (F); Csens = inf gives Cs."""
    csens = np.asarray(csens_f, float)
    cs = np.asarray(cs_f, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = csens * cs / (csens + cs)
    return np.where(np.isinf(csens) & (csens > 0), cs, out)


def frequency_from_sensor(csens_f, r2_ohm, cp_f, cs_f):
    """Switching frequency (Hz) for a sensor capacitance ``csens_f`` (F)."""
    return frequency_from_ceff(ceff_from_sensor(csens_f, cs_f), r2_ohm, cp_f)


def frequency_range(r2_ohm, cp_f, cs_f) -> Tuple[float, float]:
    """(F_min, F_max) in Hz of the physical range: Csens -> inf gives F_min, Csens = 0 F_max.

    F_min itself is not reachable (it needs an infinite sensor capacitance); F_max is.
    """
    fmin = float(frequency_from_ceff(cs_f, r2_ohm, cp_f))
    fmax = float(frequency_from_ceff(0.0, r2_ohm, cp_f))
    return fmin, fmax


def ceff_from_frequency(f_hz, r2_ohm, cp_f):
    """Effective capacitance (F) from frequency: 1/(2 ln2 R2 F) - Cp; no validity check."""
    f = np.asarray(f_hz, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return 1.0 / (TWO_LN2 * np.asarray(r2_ohm, float) * f) - np.asarray(cp_f, float)


def sensor_from_ceff(ceff_f, cs_f):
    """Sensor capacitance (F) from Ceff: Cs Ceff / (Cs - Ceff); NaN unless 0 <= Ceff < Cs."""
    ceff = np.asarray(ceff_f, float)
    cs = np.asarray(cs_f, float)
    ok = np.isfinite(ceff) & (ceff >= 0) & (ceff < cs)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = cs * ceff / (cs - ceff)
    return np.where(ok, out, np.nan)


def sensor_from_frequency(f_hz, r2_ohm, cp_f, cs_f):
    """Invert the model: frequency (Hz) -> (Ceff (F), Csens (F), valid (bool)).

    ``valid`` is False (and both capacitances NaN) where ``f_hz`` is not finite, not positive,
    above F_max (negative Ceff) or at/below F_min (Ceff >= Cs). Outputs are arrays broadcast
    from the inputs (0-d arrays for scalar input).
    """
    f = np.asarray(f_hz, float)
    ceff = ceff_from_frequency(f, r2_ohm, cp_f)
    cs = np.asarray(cs_f, float)
    # a tiny tolerance so that F_max itself (Ceff = 0 up to rounding) stays valid
    tol = 1e-9 * np.asarray(cp_f, float)
    ceff = np.where((ceff < 0) & (ceff > -tol), 0.0, ceff)
    # Ceff within 1e-9 of Cs means Csens > 1e9 Cs: treated as F_min itself, not physical
    valid = np.isfinite(f) & (f > 0) & np.isfinite(ceff) & (ceff >= 0) & (ceff < cs * (1.0 - 1e-9))
    csens = np.where(valid, sensor_from_ceff(np.where(valid, ceff, 0.0), cs), np.nan)
    return np.where(valid, ceff, np.nan), csens, valid
