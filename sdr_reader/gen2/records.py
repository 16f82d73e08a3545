"""Gen2 records: one per tag reply (``Gen2Read``) and one per decoded reader command (``Gen2Command``).

Conventions
-----------
* ``sample``: absolute index, at the capture's input sample rate, of the first sample of the
  reply's preamble (the pilot tone, when TRext=1, is excluded) or of the command's delimiter.
* ``time_s``: seconds since capture start on the sample clock; ``utc``: POSIX seconds or None.
* ``phase_rad``: arg(h) wrapped to [0, 2 pi), where h is the complex backscatter channel
  (tag "+1" state minus the mean, after carrier/DC removal) at the receiver's baseband.
  With a monostatic reader h ~ exp(-j 4 pi d / lambda + j theta): the receiver phase *falls*
  as the range grows ("-" convention of seed eq. 2.9). Localization uses the "+" convention
  (Impinj), so its importer negates it: phi_plus = (-phase_rad) mod 2 pi.
* ``rssi_dbfs``: 10 log10(|h|^2) relative to a full-scale complex sinusoid (|x| = 1);
  ``rssi_dbm`` only when a receive-chain gain calibration was given, else None.
* ``snr_db``: per-sample SNR estimate |h|^2 / noise variance over the reply.
"""

from dataclasses import dataclass
from typing import ClassVar, Optional, Tuple

from ..records import Record


@dataclass(frozen=True)
class Gen2Read(Record):
    """One decoded tag reply: an RN16 (or a Req_RN handle), PC+EPC+CRC, or a reply to Read
    (header, words or error code, handle = ``rn16``, CRC-16; ``kind`` "read")."""

    TYPE: ClassVar[str] = "gen2"
    kind: str = "rn16"                 # "rn16" (RN16, or a Req_RN handle) | "epc" | "read"
    epc: Optional[str] = None          # uppercase hex, only when crc_ok and not collided
    rn16: Optional[str] = None         # 4 hex digits
    pc: Optional[str] = None           # 4 hex digits (PC word), EPC replies
    xpc: Optional[str] = None          # XPC_W1 (and W2) as hex when the PC's XI bit is set
    crc_ok: Optional[bool] = None      # None for RN16 (no CRC)
    collided: bool = False
    status: str = "ok"                 # "ok" | "crc_fail" | "collided" | "partial" (cut by a command
                                       # or the end of the capture) | "undecoded"; only "ok" EPCs are valid
    phase_rad: Optional[float] = None
    rssi_dbfs: Optional[float] = None
    rssi_dbm: Optional[float] = None
    snr_db: Optional[float] = None
    blf_hz: Optional[float] = None
    encoding: str = "FM0"              # "FM0" | "M2" | "M4" | "M8"
    trext: bool = False
    freq_hz: Optional[float] = None    # RF centre frequency of the capture / channel
    channel: Optional[int] = None      # RX channel / antenna index
    t1_s: Optional[float] = None       # reply start minus end of the preceding command, seconds
    dc_i: Optional[float] = None       # carrier leakage (DC) vector estimated before the reply
    dc_q: Optional[float] = None
    bits: Optional[str] = None         # decoded payload bits as '0'/'1' text (debug/verbose)
    data: Optional[str] = None         # "read": the memory words read (hex), when crc_ok
    error_code: Optional[int] = None   # "read": the tag's error code (header bit 1), when crc_ok


@dataclass(frozen=True)
class Gen2Command(Record):
    """One decoded reader command (PIE).

    ``name``: "Query" | "QueryRep" | "QueryAdjust" | "ACK" | "NAK" | "Select" | "Req_RN" |
    "Read" | "unknown"; ``fields``: decoded fields (e.g. DR, M, TRext, Sel, Session, Target, Q
    for a Query, RN16 for an ACK); ``crc_ok``: CRC-5/CRC-16 result where the command has one.
    Timing in seconds: ``tari_s``, ``rtcal_s``, ``trcal_s`` (Query preamble only), ``pw_s``;
    ``depth``: modulation depth (1 - low/high amplitude, 0..1); ``end_sample``: absolute index
    (input rate) of the end of the command's last symbol.
    """

    TYPE: ClassVar[str] = "gen2_command"
    name: str = "unknown"
    bits: str = ""
    fields: Tuple[Tuple[str, object], ...] = ()
    crc_ok: Optional[bool] = None
    tari_s: Optional[float] = None
    rtcal_s: Optional[float] = None
    trcal_s: Optional[float] = None
    pw_s: Optional[float] = None
    depth: Optional[float] = None
    end_sample: Optional[int] = None
    freq_hz: Optional[float] = None
    channel: Optional[int] = None
