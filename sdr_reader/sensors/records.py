"""Sensor-tag records: one per decoded FSK packet or per analog estimate window.

Conventions
-----------
* ``sample``: absolute index (capture input rate) of the packet's first preamble sample, or
  of the estimate window's first sample; ``time_s`` seconds since capture start; ``utc``
  POSIX seconds or None.
* ``fields``: raw codes by name, e.g. ``{"sensor": 812, "vref": 1638}`` (FSK) or
  ``{"frequency_hz": 101234.5, "capacitance_pf": 83.2}`` (analog); a tuple of pairs so the
  record stays hashable; ``to_dict()`` turns it into a JSON object.
* ``value``/``unit``: the engineering value through the tag's calibration (None when the
  read failed its CRC or reference check, or had no calibration to apply).
* ``subcarrier_hz``: the subcarrier (FSK: F0 of the pair; analog: the estimated frequency).
* ``cfo_hz``: carrier offset from the SDR's centre (0 for monostatic).
* ``rssi_dbfs``: subcarrier power in dBFS (full-scale complex sinusoid = 0 dBFS);
  ``snr_db``: subcarrier-to-noise in the detection bandwidth.
* ``carrier_ref`` (FSK): the phase reference the packet was decoded against: "carrier" (the
  carrier's phasor, >= 15 dB over 1 ms), "weak" (the same phasor from a weaker carrier) or
  "none" (no usable phase: noncoherent per-bit energies); None for analog estimates.
"""

from dataclasses import dataclass
from typing import Any, ClassVar, Optional, Tuple

from ..records import Record


@dataclass(frozen=True)
class SensorRead(Record):
    """One sensor packet (FSK) or estimate window (analog)."""

    TYPE: ClassVar[str] = "sensor"
    protocol: str = "fsk"               # "fsk" | "analog"
    profile: str = "fsk-v1"
    tag_id: Optional[str] = None
    seq: Optional[int] = None
    fields: Tuple[Tuple[str, Any], ...] = ()
    value: Optional[float] = None
    unit: Optional[str] = None
    crc_ok: Optional[bool] = None
    vref_ok: Optional[bool] = None
    collided: bool = False
    subcarrier_hz: Optional[float] = None
    cfo_hz: Optional[float] = None
    rssi_dbfs: Optional[float] = None
    snr_db: Optional[float] = None
    carrier_ref: Optional[str] = None
