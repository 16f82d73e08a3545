"""EPC Gen2 link timing: BLF tolerance, T1/T2/T3/T4 and the reply window after a command.

Units: seconds and Hz everywhere (floats). Times are measured as in the standard:
T1 runs from the end of the reader command's last symbol (the rising edge that ends its
last PIE low pulse) to the start of the tag reply (the first pilot/preamble symbol);
T2 from the end of the tag reply to the start of the next reader command (its
delimiter); T4 is the minimum time between two reader commands.

Formulas (``../shared/docs/phy-reference.md`` section 2):

* BLF = DR / TRcal, Tpri = 1 / BLF, DR in {8, 64/3}.
* T1 = max(RTcal, 10 Tpri) x (1 +- FT) +- 2 us  (nominal, min, max).
* T2 = 3 .. 20 Tpri.  T4 = 2 RTcal.  T3 = max(0, T4 - T1).
* FT from the DR/BLF table below (``frequency_tolerance``).
"""

from dataclasses import dataclass
from typing import Tuple

DR_8 = 8.0
DR_64_3 = 64.0 / 3.0
T1_ABS_TOL_S = 2e-6

# (low BLF exclusive, high BLF inclusive, FT) in Hz; first row's low edge is inclusive.
_FT_DR8 = ((0.0, 107e3, 0.04), (107e3, 160e3, 0.07), (160e3, 256e3, 0.10),
           (256e3, 320e3, 0.12), (320e3, 465e3, 0.19))
_FT_DR64_3 = ((0.0, 107e3, 0.05), (107e3, 160e3, 0.07), (160e3, 256e3, 0.10),
              (256e3, 320e3, 0.12), (320e3, 640e3, 0.22))
BLF_RANGE_HZ = {DR_8: (40e3, 465e3), DR_64_3: (95e3, 640e3)}


def dr_value(dr) -> float:
    """Normalise a divide ratio given as 8, 64/3 (any float within 1e-3) or the Query DR bit (0/1)."""
    if dr in (0, 1) and not isinstance(dr, float):
        return DR_8 if dr == 0 else DR_64_3
    d = float(dr)
    if abs(d - DR_8) < 1e-3:
        return DR_8
    if abs(d - DR_64_3) < 1e-3:
        return DR_64_3
    raise ValueError(f"divide ratio {dr!r} is neither 8 nor 64/3")


def blf_hz(dr, trcal_s: float) -> float:
    """Backscatter link frequency BLF = DR / TRcal (Hz)."""
    if not trcal_s > 0:
        raise ValueError(f"TRcal must be positive, got {trcal_s!r}")
    return dr_value(dr) / float(trcal_s)


def frequency_tolerance(dr, blf: float) -> float:
    """Tag BLF tolerance FT (fraction, e.g. 0.04) for divide ratio ``dr`` at nominal ``blf`` Hz.

    DR = 64/3 at exactly 640 kHz gives 0.15. A BLF outside the allowed range
    (``blf_in_spec``) gets the FT of the nearest table row, so callers still get a usable
    (conservative) search range for out-of-spec readers.
    """
    d = dr_value(dr)
    if d == DR_64_3 and abs(blf - 640e3) < 1.0:
        return 0.15
    table = _FT_DR8 if d == DR_8 else _FT_DR64_3
    for lo, hi, ft in table:
        if blf <= hi:
            return ft
    return table[-1][2]


def blf_in_spec(dr, blf: float) -> bool:
    """True when ``blf`` lies in the range Gen2 allows for ``dr`` (DR=8: 40-465 kHz, 64/3: 95-640 kHz)."""
    lo, hi = BLF_RANGE_HZ[dr_value(dr)]
    return lo * (1 - 1e-9) <= blf <= hi * (1 + 1e-9)


@dataclass(frozen=True)
class LinkTiming:
    """Timing implied by a Query's DR and the measured RTcal/TRcal (all seconds / Hz).

    ``blf_hz``: nominal BLF; ``ft``: tolerance fraction; ``blf_min_hz``/``blf_max_hz``:
    BLF x (1 -+ FT); ``tpri_s`` = 1/BLF; ``t1_nom_s``/``t1_min_s``/``t1_max_s``: T1 per the
    standard; ``t2_min_s``/``t2_max_s``: 3/20 Tpri; ``t4_s`` = 2 RTcal; ``t3_s`` = max(0, T4 - T1 nominal).
    """

    dr: float
    rtcal_s: float
    trcal_s: float
    blf_hz: float
    ft: float
    blf_min_hz: float
    blf_max_hz: float
    tpri_s: float
    t1_nom_s: float
    t1_min_s: float
    t1_max_s: float
    t2_min_s: float
    t2_max_s: float
    t3_s: float
    t4_s: float
    in_spec: bool


def t1_bounds(rtcal_s: float, tpri_s: float, ft: float) -> Tuple[float, float, float]:
    """(nominal, min, max) T1 in seconds: max(RTcal, 10 Tpri) x (1 -+ FT) -+ 2 us."""
    nom = max(float(rtcal_s), 10.0 * float(tpri_s))
    return nom, nom * (1.0 - ft) - T1_ABS_TOL_S, nom * (1.0 + ft) + T1_ABS_TOL_S


def t2_bounds(tpri_s: float) -> Tuple[float, float]:
    """(min, max) T2 in seconds: 3 Tpri .. 20 Tpri."""
    return 3.0 * tpri_s, 20.0 * tpri_s


def t4_s(rtcal_s: float) -> float:
    """T4 = 2 RTcal, the minimum time between two reader commands (seconds)."""
    return 2.0 * float(rtcal_s)


def link_timing(dr, rtcal_s: float, trcal_s: float) -> LinkTiming:
    """All link timing for a Query with divide ratio ``dr`` and measured RTcal/TRcal (seconds)."""
    d = dr_value(dr)
    blf = blf_hz(d, trcal_s)
    ft = frequency_tolerance(d, blf)
    tpri = 1.0 / blf
    t1n, t1lo, t1hi = t1_bounds(rtcal_s, tpri, ft)
    t2lo, t2hi = t2_bounds(tpri)
    t4 = t4_s(rtcal_s)
    return LinkTiming(dr=d, rtcal_s=float(rtcal_s), trcal_s=float(trcal_s), blf_hz=blf, ft=ft,
                      blf_min_hz=blf * (1 - ft), blf_max_hz=blf * (1 + ft), tpri_s=tpri,
                      t1_nom_s=t1n, t1_min_s=t1lo, t1_max_s=t1hi, t2_min_s=t2lo, t2_max_s=t2hi,
                      t3_s=max(0.0, t4 - t1n), t4_s=t4, in_spec=blf_in_spec(d, blf))


def reply_window(timing: LinkTiming, margin_s: float = 20e-6) -> Tuple[float, float]:
    """Where to search for a reply's first symbol after a command, seconds after its end.

    From T1min - margin to T1max + margin, where T1min/T1max are evaluated at the extreme
    tag BLFs BLF (1 +- FT) (a slower tag has a longer 10 Tpri) and with the standard's own
    (1 +- FT) +- 2 us tolerance on top, so any in-spec tag's reply start falls inside.
    The start is clipped at 0.
    """
    ft = timing.ft
    _, lo, _ = t1_bounds(timing.rtcal_s, 1.0 / timing.blf_max_hz, ft)
    _, _, hi = t1_bounds(timing.rtcal_s, 1.0 / timing.blf_min_hz, ft)
    return max(0.0, lo - margin_s), hi + margin_s
