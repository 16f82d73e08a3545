"""Localization inputs: tag reads, antenna poses, importers and phase calibration.

Conventions
-----------
* Phase: ``phase_rad`` in [0, 2 pi) in the **"+" convention** (seed eq. 2.11, Impinj):
  phi = (4 pi d / lambda + theta) mod 2 pi grows with the antenna-tag distance d.
  Records of type ``gen2`` (this project's decoder, "-" convention, see
  ``sdr_reader/gen2/records.py``) are converted on load: phi_plus = (-phase_rad) mod 2 pi.
  Minimal-form reads follow ``phase_sign`` ("+" default, "-" negates them).
* Positions: metres in a local right-handed frame; ``xyz`` is the antenna (phase centre)
  position of the read, from the read itself (``antenna_xyz``) or from a pose file.
* Time: ``time_s`` seconds on whatever clock the reads and the pose file share (NaN when a
  read carries none).
* ``antenna``: text id of the antenna / RX chain (the unit of an unknown phase offset).

Bad input raises :class:`~sdr_reader.errors.InputError` naming the file, line and key;
unusable reads that can be skipped (NaN phase, undecoded gen2 replies) are counted in
:class:`LoadReport` instead.
"""

import csv
import json
import math
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from dsp.indexing import ix
from ..errors import InputError

C_LIGHT = 299792458.0
TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------- container
@dataclass
class Reads:
    """A set of phase reads (any number of tags), one row per read.

    ``epc`` (object array of upper-case hex text), ``phase_rad`` ("+" convention, [0, 2 pi)),
    ``freq_hz``, ``antenna`` (object array of text ids), ``xyz`` (n x 3, metres),
    ``time_s`` (NaN if unknown), ``channel`` (hop-channel index, -1 if unknown),
    ``rssi_dbm`` (NaN if unknown).
    """

    epc: np.ndarray
    phase_rad: np.ndarray
    freq_hz: np.ndarray
    antenna: np.ndarray
    xyz: np.ndarray
    time_s: np.ndarray = None
    channel: np.ndarray = None
    rssi_dbm: np.ndarray = None

    def __post_init__(self):
        n = len(self.phase_rad)
        self.epc = np.asarray(self.epc, dtype=object).reshape(n)
        self.phase_rad = np.mod(np.asarray(self.phase_rad, dtype=np.float64).reshape(n), TWO_PI)
        self.freq_hz = np.broadcast_to(np.asarray(self.freq_hz, dtype=np.float64), (n,)).copy()
        self.antenna = np.asarray(self.antenna, dtype=object).reshape(n)
        self.xyz = np.asarray(self.xyz, dtype=np.float64).reshape(n, 3)
        self.time_s = (np.full(n, np.nan) if self.time_s is None
                       else np.asarray(self.time_s, dtype=np.float64).reshape(n))
        self.channel = (np.full(n, -1, dtype=np.int64) if self.channel is None
                        else np.asarray(self.channel, dtype=np.int64).reshape(n))
        self.rssi_dbm = (np.full(n, np.nan) if self.rssi_dbm is None
                         else np.asarray(self.rssi_dbm, dtype=np.float64).reshape(n))

    def __len__(self) -> int:
        return len(self.phase_rad)

    @property
    def wavelength_m(self) -> np.ndarray:
        """Carrier wavelength of each read, metres."""
        return C_LIGHT / self.freq_hz

    def select(self, mask) -> "Reads":
        """Rows where ``mask`` (boolean or index array) selects."""
        return Reads(self.epc[mask], self.phase_rad[mask], self.freq_hz[mask], self.antenna[mask],
                     self.xyz[mask], self.time_s[mask], self.channel[mask], self.rssi_dbm[mask])

    def epcs(self) -> List[str]:
        """Distinct EPCs in order of first appearance."""
        seen: Dict[str, None] = {}
        for e in self.epc:
            seen.setdefault(e, None)
        return list(seen)

    def for_epc(self, epc: str) -> "Reads":
        return self.select(self.epc == epc)

    @staticmethod
    def concat(parts: Sequence["Reads"]) -> "Reads":
        parts = [p for p in parts if len(p)]
        if not parts:
            return empty_reads()
        return Reads(*(np.concatenate([getattr(p, f) for p in parts])
                       for f in ("epc", "phase_rad", "freq_hz", "antenna", "xyz",
                                 "time_s", "channel", "rssi_dbm")))


def empty_reads() -> Reads:
    return Reads(np.zeros(0, object), np.zeros(0), np.zeros(0), np.zeros(0, object), np.zeros((0, 3)))


@dataclass
class LoadReport:
    """What a loader skipped, by reason (e.g. ``{"nan_phase": 3, "no_epc": 10}``)."""

    skipped: Dict[str, int] = field(default_factory=dict)

    def skip(self, reason: str, n: int = 1) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + n

    def text(self) -> str:
        return ", ".join("%d %s" % (v, k.replace("_", " ")) for k, v in sorted(self.skipped.items()))


def offset_groups(reads: Reads, per_channel: bool = False) -> Tuple[np.ndarray, List[str]]:
    """Index of the unknown phase-offset group of every read.

    One group per antenna, or per (antenna, carrier frequency) when ``per_channel`` (readers
    that hop have a different offset on every channel). Returns (group index per read, names).
    """
    if per_channel:
        keys = ["%s@%.0f" % (a, f) for a, f in zip(reads.antenna, reads.freq_hz)]
    else:
        keys = [str(a) for a in reads.antenna]
    names: Dict[str, int] = {}
    idx = np.array([names.setdefault(k, len(names)) for k in keys], dtype=np.int64)
    return idx, list(names)


# --------------------------------------------------------------------------- helpers
def _finite(v) -> bool:
    return v is not None and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _sign_factor(phase_sign: str) -> float:
    if phase_sign not in ("+", "-"):
        raise InputError("--phase-sign must be '+' or '-', got %r" % (phase_sign,))
    return 1.0 if phase_sign == "+" else -1.0


def parse_utc(v) -> float:
    """POSIX seconds from a number or an ISO 8601 text ("...Z" allowed); NaN when absent."""
    if v is None:
        return float("nan")
    if isinstance(v, (int, float)):
        return float(v)
    from datetime import datetime, timezone
    s = str(v).strip()
    if s.endswith("Z"):
        s = s[:-1] + "+00:00"
    d = datetime.fromisoformat(s)
    if d.tzinfo is None:
        d = d.replace(tzinfo=timezone.utc)
    return d.timestamp()


# --------------------------------------------------------------------------- JSON Lines
def load_reads_jsonl(path: str, phase_sign: str = "+", poses: Optional["Poses"] = None,
                     report: Optional[LoadReport] = None) -> Reads:
    """Load reads from JSON Lines.

    Each line is either a ``gen2`` record of this project's decoder (``type`` == "gen2"; only
    EPC replies with ``crc_ok`` true and not collided are used; the "-" phase is converted to
    "+"; the antenna id is ``channel``) or a minimal read
    ``{"epc", "phase_rad", "freq_hz", "antenna", "antenna_xyz": [x, y, z]}`` (``time_s``,
    ``channel``, ``rssi_dbm`` optional). Without ``antenna_xyz``, ``poses`` must be given and
    the read needs ``time_s`` (or ``utc`` when the pose file is on UTC).
    ``phase_sign`` applies to minimal reads: "-" means they use the "-" convention.
    Lines of other record types (health, warnings, commands) are ignored.
    """
    sign = _sign_factor(phase_sign)
    report = report if report is not None else LoadReport()
    cols: Dict[str, list] = {k: [] for k in ("epc", "phase", "freq", "ant", "xyz", "t", "utc", "ch", "rssi")}
    name = os.path.basename(path)
    try:
        fh = open(path, "r", encoding="utf-8")
    except OSError as e:
        raise InputError("%s: cannot open reads file (%s)" % (path, e.strerror or e))
    with fh:
        for lineno, line in enumerate(fh, 1):
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except ValueError:
                raise InputError("%s:%d: not valid JSON" % (name, lineno))
            if not isinstance(rec, dict):
                raise InputError("%s:%d: expected a JSON object" % (name, lineno))
            rtype = rec.get("type")
            if rtype not in (None, "gen2", "read"):
                continue
            is_gen2 = rtype == "gen2"
            if is_gen2:
                if rec.get("kind") != "epc" or not rec.get("epc") or rec.get("crc_ok") is False \
                        or rec.get("collided"):
                    report.skip("no_epc")
                    continue
            for key in ("epc", "phase_rad", "freq_hz"):
                if key not in rec:
                    raise InputError("%s:%d: missing '%s'" % (name, lineno, key))
            if not _finite(rec["phase_rad"]):
                report.skip("nan_phase")
                continue
            if not _finite(rec["freq_hz"]) or rec["freq_hz"] <= 0:
                raise InputError("%s:%d: 'freq_hz' must be a positive number" % (name, lineno))
            ant = rec.get("channel") if is_gen2 else rec.get("antenna")
            if ant is None:
                if is_gen2:
                    ant = 0
                else:
                    raise InputError("%s:%d: missing 'antenna'" % (name, lineno))
            xyz = rec.get("antenna_xyz")
            if xyz is None:
                if poses is None:
                    raise InputError("%s:%d: missing 'antenna_xyz' (or give a pose file)" % (name, lineno))
                xyz = [float("nan")] * 3
            elif (not isinstance(xyz, (list, tuple)) or len(xyz) != 3 or not all(_finite(v) for v in xyz)):
                raise InputError("%s:%d: 'antenna_xyz' must be three finite numbers (metres)" % (name, lineno))
            phase = float(rec["phase_rad"])
            phase = -phase if is_gen2 else sign * phase
            cols["epc"].append(str(rec["epc"]).upper())
            cols["phase"].append(phase)
            cols["freq"].append(float(rec["freq_hz"]))
            cols["ant"].append(str(ant))
            cols["xyz"].append([float(v) for v in xyz])
            t = rec.get("time_s")
            cols["t"].append(float(t) if _finite(t) else float("nan"))
            try:
                cols["utc"].append(parse_utc(rec.get("utc")))
            except ValueError:
                raise InputError("%s:%d: 'utc' is not an ISO 8601 time" % (name, lineno))
            ch = rec.get("hop_channel", rec.get("channel") if not is_gen2 else None)
            cols["ch"].append(int(ch) if isinstance(ch, int) and not isinstance(ch, bool) else -1)
            r = rec.get("rssi_dbm")
            cols["rssi"].append(float(r) if _finite(r) else float("nan"))
    if not cols["phase"]:
        extra = (" (skipped: %s)" % report.text()) if report.skipped else ""
        raise InputError("%s: no usable reads%s" % (path, extra))
    reads = Reads(np.array(cols["epc"], dtype=object), np.array(cols["phase"]), np.array(cols["freq"]),
                  np.array(cols["ant"], dtype=object), np.array(cols["xyz"]), np.array(cols["t"]),
                  np.array(cols["ch"]), np.array(cols["rssi"]))
    if poses is not None:
        missing = ~np.isfinite(reads.xyz).all(axis=1)
        if missing.any():
            times = np.array(cols["utc"]) if poses.on_utc else reads.time_s
            reads = poses.attach(reads, missing, times, report, source=name)
    return reads


def write_reads_jsonl(path: str, reads: Reads) -> None:
    """Write reads in the minimal JSON Lines form ("+" phase convention)."""
    with open(path, "w", encoding="utf-8") as fh:
        for i in range(len(reads)):
            d = {"epc": reads.epc[i], "phase_rad": float(reads.phase_rad[i]), "freq_hz": float(reads.freq_hz[i]),
                 "antenna": str(reads.antenna[i]), "antenna_xyz": [float(v) for v in reads.xyz[i]]}
            if math.isfinite(reads.time_s[i]):
                d["time_s"] = float(reads.time_s[i])
            if reads.channel[i] >= 0:
                d["hop_channel"] = int(reads.channel[i])
            if math.isfinite(reads.rssi_dbm[i]):
                d["rssi_dbm"] = float(reads.rssi_dbm[i])
            fh.write(json.dumps(d) + "\n")


# --------------------------------------------------------------------------- poses
@dataclass
class Poses:
    """Antenna trajectory samples: per antenna id (or ``"*"`` for all), sorted times and xyz.

    ``on_utc``: the time column is POSIX UTC (header ``utc``) rather than ``time``/``time_s``.
    """

    tracks: Dict[str, Tuple[np.ndarray, np.ndarray]]
    on_utc: bool = False
    path: str = ""

    def position(self, antenna: str, t: np.ndarray) -> np.ndarray:
        """Linear interpolation of the antenna's position at times ``t``; NaN outside the track."""
        key = antenna if antenna in self.tracks else "*"
        if key not in self.tracks:
            raise InputError("%s: no pose for antenna '%s'" % (self.path, antenna))
        tt, xyz = self.tracks[key]
        t = np.asarray(t, dtype=np.float64)
        out = np.empty((len(t), 3))
        for k in range(3):
            out[:, k] = np.interp(t, tt, xyz[:, k], left=np.nan, right=np.nan)
        if len(tt) == 1:
            out[t == tt[0]] = xyz[0]
        return out

    def attach(self, reads: Reads, mask: np.ndarray, times: np.ndarray, report: LoadReport,
               source: str = "") -> Reads:
        """Fill ``reads.xyz[mask]`` from the trajectory; drops reads outside it (counted)."""
        xyz = reads.xyz.copy()
        idx = np.nonzero(mask)[0]
        if not np.isfinite(times[idx]).all():
            raise InputError("%s: reads without 'antenna_xyz' need '%s' to join the pose file"
                             % (source, "utc" if self.on_utc else "time_s"))
        for ant in set(reads.antenna[idx]):
            sel = idx[reads.antenna[idx] == ant]
            xyz[sel] = self.position(ant, times[sel])
        reads = Reads(reads.epc, reads.phase_rad, reads.freq_hz, reads.antenna, xyz, reads.time_s,
                      reads.channel, reads.rssi_dbm)
        ok = np.isfinite(xyz).all(axis=1)
        if not ok.all():
            report.skip("outside_pose_time_span", int((~ok).sum()))
            if not ok.any():
                raise InputError("%s: no read falls inside the time span of the pose file %s"
                                 % (source, self.path))
            reads = reads.select(ok)
        return reads



@contextmanager
def _open_csv(path: str, what: str):
    """A CSV reader over ``path`` (UTF-8, BOM tolerated) whose field names are stripped and
    lower-cased; yields (reader, header). InputError naming ``what`` if it cannot be opened."""
    try:
        fh = open(path, "r", encoding="utf-8-sig", newline="")
    except OSError as e:
        raise InputError("%s: cannot open %s (%s)" % (path, what, e.strerror or e))
    with fh:
        rd = csv.DictReader(fh)
        hdr = [h.strip().lower() for h in (rd.fieldnames or [])]
        rd.fieldnames = hdr
        yield rd, hdr

def load_poses_csv(path: str) -> Poses:
    """Load a pose CSV with header ``time`` (or ``time_s``, or ``utc``), ``x``, ``y``, ``z`` (metres)
    and optionally ``antenna``; rows are interpolated linearly in time per antenna."""
    with _open_csv(path, "pose file") as (rd, hdr):
        tkey = next((k for k in ("time", "time_s", "utc") if k in hdr), None)
        for k in ("x", "y", "z"):
            if k not in hdr:
                raise InputError("%s: pose file needs a '%s' column" % (path, k))
        if tkey is None:
            raise InputError("%s: pose file needs a 'time' (or 'time_s' / 'utc') column" % path)
        rows: Dict[str, List[Tuple[float, float, float, float]]] = {}
        for lineno, row in enumerate(rd, 2):
            try:
                t = parse_utc(row[tkey]) if tkey == "utc" and not _is_number(row[tkey]) else float(row[tkey])
                x, y, z = float(row["x"]), float(row["y"]), float(row["z"])
            except (TypeError, ValueError):
                raise InputError("%s:%d: time/x/y/z must be numbers" % (path, lineno))
            if not all(math.isfinite(v) for v in (t, x, y, z)):
                raise InputError("%s:%d: non-finite pose value" % (path, lineno))
            ant = (row.get("antenna") or "*").strip() or "*"
            rows.setdefault(ant, []).append((t, x, y, z))
    if not rows:
        raise InputError("%s: pose file has no rows" % path)
    tracks = {}
    for ant, r in rows.items():
        a = np.array(sorted(r))
        if np.any(np.diff(a[:, 0]) == 0):
            raise InputError("%s: duplicate pose times for antenna '%s'" % (path, ant))
        tracks[ant] = (a[:, 0], a[:, 1:4])
    return Poses(tracks, on_utc=(tkey == "utc"), path=path)


def _is_number(s) -> bool:
    try:
        float(s)
        return True
    except (TypeError, ValueError):
        return False


# --------------------------------------------------------------------------- importers
def parse_hop_table(text: str) -> List[float]:
    """Hop table from text: comma-separated frequencies in Hz or MHz (values < 1e5 are MHz),
    or ``start:step:count`` in MHz (e.g. ``902.75:0.5:50``). Index 1 of the Impinj/LLRP
    ChannelIndex is the first entry."""
    s = text.strip()
    if s.count(":") == 2:
        a, b, n = s.split(":")
        try:
            start, step, cnt = float(a), float(b), int(n)
        except ValueError:
            raise InputError("hop table %r: expected start:step:count in MHz" % text)
        return [(start + i * step) * 1e6 for i in range(cnt)]
    out = []
    for part in s.replace(";", ",").split(","):
        part = part.strip()
        if not part:
            continue
        try:
            v = float(part)
        except ValueError:
            raise InputError("hop table: %r is not a frequency" % part)
        out.append(v * 1e6 if v < 1e5 else v)
    if not out:
        raise InputError("hop table is empty")
    return out


def import_llrp_csv(path: str, hop_table: Sequence[float], antenna_xyz: Optional[Dict[str, Sequence[float]]] = None,
                    poses: Optional[Poses] = None, report: Optional[LoadReport] = None) -> Reads:
    """Import Impinj/LLRP tag reports in sllurp-style CSV.

    Columns (case-insensitive, first match wins): EPC (``epc``/``epc-96``/``epc96``), antenna
    port (``antenna``/``antennaid``/``antenna_port``), ChannelIndex (``channel``/
    ``channelindex``, 1-based into ``hop_table``), Impinj RF phase angle (``phase``/
    ``impinjrfphaseangle``/``rfphaseangle``: 12-bit raw 0..4095, x 2 pi / 4096), and optional
    ``timestamp_us``/``lastseentimestamputc`` (microseconds) and ``peakrssi``/``rssi`` (dBm).
    Impinj phase is in the "+" convention. Positions come from ``antenna_xyz`` (per port) or
    ``poses`` (joined on the report time in seconds).
    """
    report = report if report is not None else LoadReport()
    with _open_csv(path, "LLRP CSV") as (rd, hdr):

        def col(*names):
            return next((n for n in names if n in hdr), None)

        c_epc = col("epc", "epc-96", "epc96", "epcdata")
        c_ant = col("antenna", "antennaid", "antenna_port", "antennaport")
        c_ch = col("channel", "channelindex", "channel_index")
        c_ph = col("phase", "impinjrfphaseangle", "rfphaseangle", "phase_raw")
        c_t = col("timestamp_us", "lastseentimestamputc", "firstseentimestamputc", "timestamp")
        c_rssi = col("peakrssi", "rssi", "peak_rssi")
        for key, c in (("EPC", c_epc), ("antenna port", c_ant), ("ChannelIndex", c_ch), ("phase", c_ph)):
            if c is None:
                raise InputError("%s: LLRP CSV has no %s column" % (path, key))
        out = {k: [] for k in ("epc", "ph", "f", "ant", "xyz", "t", "ch", "rssi")}
        for lineno, row in enumerate(rd, 2):
            try:
                raw = float(row[c_ph])
                chi = int(float(row[c_ch]))
                ant = str(int(float(row[c_ant])))
            except (TypeError, ValueError):
                raise InputError("%s:%d: phase/ChannelIndex/antenna must be numbers" % (path, lineno))
            if not math.isfinite(raw):
                report.skip("nan_phase")
                continue
            if raw < 0 or raw > 4095:
                raise InputError("%s:%d: 12-bit phase %g outside 0..4095" % (path, lineno, raw))
            if chi < 1 or chi > len(hop_table):
                raise InputError("%s:%d: ChannelIndex %d outside the hop table (1..%d)"
                                 % (path, lineno, chi, len(hop_table)))
            t = float(row[c_t]) * 1e-6 if c_t and row.get(c_t) not in (None, "") else float("nan")
            if antenna_xyz is not None:
                if ant not in antenna_xyz:
                    raise InputError("%s:%d: no position given for antenna port %s" % (path, lineno, ant))
                xyz = [float(v) for v in antenna_xyz[ant]]
            elif poses is not None:
                xyz = [float("nan")] * 3
            else:
                raise InputError("%s: give antenna positions or a pose file" % path)
            out["epc"].append((row[c_epc] or "").strip().upper())
            out["ph"].append(raw * TWO_PI / 4096.0)
            out["f"].append(hop_table[chi - 1])
            out["ant"].append(ant)
            out["xyz"].append(xyz)
            out["t"].append(t)
            out["ch"].append(chi)
            r = row.get(c_rssi) if c_rssi else None
            out["rssi"].append(float(r) if r not in (None, "") and _is_number(r) else float("nan"))
    if not out["ph"]:
        raise InputError("%s: no reads" % path)
    reads = Reads(np.array(out["epc"], dtype=object), np.array(out["ph"]), np.array(out["f"]),
                  np.array(out["ant"], dtype=object), np.array(out["xyz"]), np.array(out["t"]),
                  np.array(out["ch"]), np.array(out["rssi"]))
    if poses is not None and antenna_xyz is None:
        reads = poses.attach(reads, np.ones(len(reads), bool), reads.time_s, report, source=path)
    return reads


def import_adarf(path: str) -> Reads:
    """Import the AdaRF dataset CSVs (a directory of ``<point>.csv`` files or one file).

    Columns ``epc,antennaIndex,frequency,time,RSSI,phase,...,x,y,z,angle`` (UTF-8 with BOM);
    phase in rad, "+" convention (Impinj); frequency in Hz; the antenna position is
    (x, 0, 0): the dataset's ``y`` column and ``time`` are documented as invalid.
    """
    if os.path.isdir(path):
        files = sorted((os.path.join(path, f) for f in os.listdir(path) if f.endswith(".csv")),
                       key=lambda p: (len(os.path.basename(p)), os.path.basename(p)))
    else:
        files = [path]
    if not files:
        raise InputError("%s: no .csv files" % path)
    epc, ph, f, ant, x, rssi = [], [], [], [], [], []
    for fn in files:
        with open(fn, "r", encoding="utf-8-sig", newline="") as fh:
            rd = csv.reader(fh)
            hdr = [h.strip() for h in next(rd, [])]
            try:
                ie, ia, i_f, ir, ip, ix = (hdr.index(k) for k in ("epc", "antennaIndex", "frequency", "RSSI", "phase", "x"))
            except ValueError:
                raise InputError("%s: not an AdaRF CSV (header %s)" % (fn, ",".join(hdr)))
            for lineno, row in enumerate(rd, 2):
                if len(row) < len(hdr):
                    continue
                try:
                    p = float(row[ip])
                    fr = float(row[i_f])
                    xx = float(row[ix])
                except ValueError:
                    raise InputError("%s:%d: non-numeric phase/frequency/x" % (fn, lineno))
                epc.append(row[ie].strip().upper())
                ph.append(p)
                f.append(fr)
                ant.append(row[ia].strip())
                x.append(xx)
                rssi.append(float(row[ir]) if _is_number(row[ir]) else float("nan"))
    x = np.array(x)
    xyz = np.zeros((len(x), 3))
    xyz[:, 0] = x
    freq = np.array(f)
    chans = np.unique(freq)
    return Reads(np.array(epc, dtype=object), np.array(ph), freq, np.array(ant, dtype=object), xyz,
                 None, np.searchsorted(chans, freq), np.array(rssi))


def aggregate(reads: Reads, decimals: int = 4) -> Tuple[Reads, np.ndarray]:
    """Circular-mean the phase of reads sharing (EPC, antenna, frequency, position rounded to
    ``decimals`` metres). Returns (aggregated reads, number of reads per row)."""
    keys = [(e, a, float(fq), tuple(np.round(p, decimals)))
            for e, a, fq, p in zip(reads.epc, reads.antenna, reads.freq_hz, reads.xyz)]
    index: Dict[tuple, int] = {}
    inv = np.array([index.setdefault(k, len(index)) for k in keys], dtype=np.int64)
    m = len(index)
    z = np.zeros(m, dtype=np.complex128)
    np.add.at(z, inv, np.exp(1j * reads.phase_rad))
    cnt = np.bincount(ix(inv), minlength=m)
    first = np.zeros(m, dtype=np.int64)
    first[inv[::-1]] = np.arange(len(inv))[::-1]
    t = np.zeros(m)
    np.add.at(t, inv, np.nan_to_num(reads.time_s))
    out = reads.select(first)
    out.phase_rad = np.mod(np.angle(z), TWO_PI)
    rs = np.zeros(m)
    np.add.at(rs, inv, reads.rssi_dbm)
    out.rssi_dbm = rs / cnt
    out.time_s = np.where(np.isfinite(reads.time_s[first]), t / cnt, np.nan)
    return out, cnt


# --------------------------------------------------------------------------- calibration
@dataclass
class Calibration:
    """Known phase offsets (rad, "+" convention), subtracted per eq. 2.40: phi <- (phi - off) mod 2 pi.

    ``antennas``: {antenna id: offset}; ``channels``: {frequency Hz: offset};
    ``antenna_channels``: {antenna id: {frequency Hz: offset}}; ``tags``: {EPC: offset}.
    Antenna and channel offsets remove the *relative* offsets between chains/channels, so
    calibrated reads of a tag share one unknown offset (the tag's own), unless ``tags`` gives
    that too, in which case the tag's total offset is known.
    """

    antennas: Dict[str, float] = field(default_factory=dict)
    channels: Dict[float, float] = field(default_factory=dict)
    antenna_channels: Dict[str, Dict[float, float]] = field(default_factory=dict)
    tags: Dict[str, float] = field(default_factory=dict)
    path: str = ""

    @property
    def relative_known(self) -> bool:
        """True when the file calibrates the chains (antennas or channels)."""
        return bool(self.antennas or self.channels or self.antenna_channels)

    def apply(self, reads: Reads) -> Reads:
        """Subtract the offsets; raises InputError when the file does not fit the reads."""
        name = self.path or "calibration"
        epcs = set(reads.epc)
        unknown = sorted(set(self.tags) - epcs)
        if unknown:
            raise InputError("%s: EPC %s in 'tags' is not among the reads" % (name, unknown[0]))
        off = np.zeros(len(reads))
        ants = set(reads.antenna)
        if self.antennas or self.antenna_channels:
            covered = set(self.antennas) | set(self.antenna_channels)
            missing = sorted(ants - covered)
            if missing:
                raise InputError("%s: no offset for antenna '%s'" % (name, missing[0]))
        for a, v in self.antennas.items():
            off[reads.antenna == a] += v
        freqs = set(np.round(reads.freq_hz).tolist())
        if self.channels:
            missing = sorted(freqs - set(self.channels))
            if missing:
                raise InputError("%s: no offset for channel %.0f Hz" % (name, missing[0]))
            for fq, v in self.channels.items():
                off[np.round(reads.freq_hz) == fq] += v
        for a, tab in self.antenna_channels.items():
            sel = reads.antenna == a
            for fq in set(np.round(reads.freq_hz[sel]).tolist()):
                if fq not in tab:
                    raise InputError("%s: no offset for antenna '%s' at %.0f Hz" % (name, a, fq))
            for fq, v in tab.items():
                off[sel & (np.round(reads.freq_hz) == fq)] += v
        for e, v in self.tags.items():
            off[reads.epc == e] += v
        out = reads.select(np.arange(len(reads)))
        out.phase_rad = np.mod(reads.phase_rad - off, TWO_PI)
        return out


def load_calibration(path: str) -> Calibration:
    """Load a calibration JSON: ``{"antennas": {id: rad}, "channels": {Hz: rad},
    "antenna_channels": {id: {Hz: rad}}, "tags": {EPC: rad}}`` (all optional, "+" convention)."""
    try:
        with open(path, "r", encoding="utf-8") as fh:
            d = json.load(fh)
    except OSError as e:
        raise InputError("%s: cannot open calibration file (%s)" % (path, e.strerror or e))
    except ValueError:
        raise InputError("%s: not valid JSON" % path)
    if not isinstance(d, dict):
        raise InputError("%s: expected a JSON object" % path)
    known = {"antennas", "channels", "antenna_channels", "tags", "phase_sign", "comment"}
    bad = sorted(set(d) - known)
    if bad:
        raise InputError("%s: unknown key '%s'" % (path, bad[0]))

    def num(v, where):
        if not _finite(v):
            raise InputError("%s: %s must be a finite number (rad)" % (path, where))
        return float(v)

    def freq(k, where):
        try:
            return float(round(float(k)))
        except ValueError:
            raise InputError("%s: %s: %r is not a frequency in Hz" % (path, where, k))

    sign = _sign_factor(d.get("phase_sign", "+"))
    cal = Calibration(path=path)
    for k, v in (d.get("antennas") or {}).items():
        cal.antennas[str(k)] = sign * num(v, "antennas.%s" % k)
    for k, v in (d.get("channels") or {}).items():
        cal.channels[freq(k, "channels")] = sign * num(v, "channels.%s" % k)
    for a, tab in (d.get("antenna_channels") or {}).items():
        if not isinstance(tab, dict):
            raise InputError("%s: antenna_channels.%s must map Hz to rad" % (path, a))
        cal.antenna_channels[str(a)] = {freq(k, "antenna_channels.%s" % a): sign * num(v, "antenna_channels.%s.%s" % (a, k))
                                        for k, v in tab.items()}
    for k, v in (d.get("tags") or {}).items():
        cal.tags[str(k).upper()] = sign * num(v, "tags.%s" % k)
    return cal


# --------------------------------------------------------------------------- per-tag problem
BOX_KEYS = ("xmin", "xmax", "ymin", "ymax", "zmin", "zmax")


def parse_box(text: str) -> Tuple[float, ...]:
    """``xmin,xmax,ymin,ymax,zmin,zmax`` (metres) -> tuple; zmin == zmax fixes z (2D)."""
    parts = [p for p in str(text).replace(" ", "").split(",") if p != ""]
    if len(parts) != 6:
        raise InputError("--search: expected xmin,xmax,ymin,ymax,zmin,zmax (6 numbers), got %r" % text)
    try:
        b = tuple(float(p) for p in parts)
    except ValueError:
        raise InputError("--search: %r contains a non-number" % text)
    check_box(b)
    return b


def check_box(box: Sequence[float], where: str = "--search") -> None:
    if len(box) != 6 or not all(math.isfinite(v) for v in box):
        raise InputError("%s: the box needs 6 finite numbers" % where)
    for i in range(3):
        if box[2 * i] > box[2 * i + 1]:
            raise InputError("%s: %s (%g) is greater than %s (%g)"
                             % (where, BOX_KEYS[2 * i], box[2 * i], BOX_KEYS[2 * i + 1], box[2 * i + 1]))


def check_box_reachable(reads: Reads, box: Sequence[float], max_range_m: float = 30.0) -> None:
    """InputError when the box lies farther than ``max_range_m`` from every antenna position."""
    if not len(reads):
        return
    lo, hi = np.asarray(box)[0::2], np.asarray(box)[1::2]
    nearest = float(np.linalg.norm(np.clip(reads.xyz, lo, hi) - reads.xyz, axis=1).min())
    if nearest > max_range_m:
        raise InputError("--search: the box is %.1f m from the nearest antenna position (more than a read "
                         "range of %.0f m; check units and frame)" % (nearest, max_range_m))


@dataclass
class TagProblem:
    """Everything an estimator needs for one tag.

    ``phase`` ("+" convention, rad), ``lam`` (wavelength per read, m), ``xyz`` (antenna per read,
    m), ``group`` (unknown-offset group per read, 0..n_groups-1), ``box`` (search box, m),
    ``free`` (which of x, y, z are estimated: an axis with min == max is fixed at that value),
    ``fixed_offsets`` (True: offsets are known, i.e. all calibrated, theta = 0),
    ``time_s`` (NaN if unknown; orders reads along the trajectory).
    """

    epc: str
    phase: np.ndarray
    lam: np.ndarray
    xyz: np.ndarray
    group: np.ndarray
    group_names: List[str]
    box: Tuple[float, ...]
    fixed_offsets: bool = False
    time_s: Optional[np.ndarray] = None

    @property
    def n(self) -> int:
        return len(self.phase)

    @property
    def n_groups(self) -> int:
        return len(self.group_names)

    @property
    def free(self) -> np.ndarray:
        b = np.asarray(self.box)
        return b[1::2] > b[0::2]

    @property
    def lo(self) -> np.ndarray:
        return np.asarray(self.box)[0::2]

    @property
    def hi(self) -> np.ndarray:
        return np.asarray(self.box)[1::2]

    def order(self) -> np.ndarray:
        """Read order along the trajectory: by time when known, else as given."""
        if self.time_s is not None and np.isfinite(self.time_s).all():
            return np.argsort(self.time_s, kind="stable")
        return np.arange(self.n)


def make_problem(reads: Reads, box: Sequence[float], groups: str = "antenna", fixed_offsets: bool = False,
                 max_range_m: float = 30.0) -> TagProblem:
    """Build the per-tag problem from one tag's reads.

    ``groups``: "antenna" (one unknown offset per antenna chain), "antenna_channel" (per
    antenna and carrier: hopping readers), "single" (calibrated chains: one common unknown
    offset). ``fixed_offsets``: the total offset is known (phases already corrected).
    Raises InputError when the box is malformed or lies farther than ``max_range_m`` from
    every antenna position (wrong units or frame).
    """
    check_box(box)
    if len(set(reads.epc)) > 1:
        raise ValueError("make_problem expects the reads of one tag")
    check_box_reachable(reads, box, max_range_m)
    if groups == "antenna":
        g, names = offset_groups(reads, per_channel=False)
    elif groups == "antenna_channel":
        g, names = offset_groups(reads, per_channel=True)
    elif groups == "single":
        g, names = np.zeros(len(reads), dtype=np.int64), ["all"]
    else:
        raise ValueError("groups must be antenna, antenna_channel or single")
    epc = str(reads.epc[0]) if len(reads) else ""
    return TagProblem(epc, reads.phase_rad.copy(), reads.wavelength_m, reads.xyz.copy(), g, names,
                      tuple(float(v) for v in box), fixed_offsets, reads.time_s.copy())
