"""Per-channel receive phase offsets from a tone calibration (phy-reference.md section 6).

A tone emitter at a known position (or known angle) radiates before interrogation. For a
channel ``ch`` and the reference channel ``ref`` (baseband samples, same time span):

    offset_ch = arg(sum x_ch conj(x_ref)) - geometric_ch,

where ``geometric_ch = -2 pi (d_ch - d_ref) / lambda`` (the baseband phase of a wave that
travelled d metres is -2 pi d / lambda), or, for a far-field tone at known DoA theta
(signed, positive towards ``ch``, see :mod:`doa`) with the channel ``delta_x`` metres from the
reference, ``geometric_ch = +2 pi delta_x sin(theta) / lambda``. A tone equidistant from the
antennas (the seed's setup: 1 m in front of the midpoint, DoA 0) has geometric 0.

Conventions of the offset ``o`` (radians, in [-pi, pi)): channel ``ch``'s baseband leads the
reference by ``o`` beyond geometry. Correct baseband samples as ``x_ch * exp(-j o)``;
correct "+"-convention read phases (phase grows with distance) as ``(phi + o) mod 2 pi``;
correct "-"-convention phases (``arg h``) as ``(phi - o) mod 2 pi``. The reference channel's
offset is 0. Offsets are per channel *and* per LO frequency (they change on retune and
between runs: re-measure each start).

Calibration file (JSON)::

    {"format": "sdr-reader-tone-calibration", "version": 1, "reference": "rx1",
     "offsets": [{"antenna": "rx2", "freq_hz": 868e6, "offset_rad": 1.234,
                  "coherence": 0.999, "n_samples": 100000}, ...]}

``coherence`` = |sum x_ch conj(x_ref)| / sqrt(sum |x_ch|^2 sum |x_ref|^2) in [0, 1]
(1 for a clean tone; a low value means the tone was weak or absent on that channel).
"""

import json
import math
from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from ..errors import InputError

FORMAT = "sdr-reader-tone-calibration"
TWO_PI = 2.0 * math.pi
C_LIGHT = 299_792_458.0


def _wrap(x: float) -> float:
    return (x + math.pi) % TWO_PI - math.pi


def geometric_near(tone_xyz, ref_xyz, ch_xyz, wavelength: float) -> float:
    """Baseband phase of ``ch`` relative to ``ref`` for a tone at a known position (rad)."""
    t = np.asarray(tone_xyz, dtype=float)
    d_ch = float(np.linalg.norm(t - np.asarray(ch_xyz, dtype=float)))
    d_ref = float(np.linalg.norm(t - np.asarray(ref_xyz, dtype=float)))
    return -TWO_PI * (d_ch - d_ref) / wavelength


def geometric_far(delta_x: float, theta_rad: float, wavelength: float) -> float:
    """Far-field version: channel ``delta_x`` m from the reference along the array axis,
    tone at signed DoA ``theta_rad`` (positive towards the channel)."""
    return TWO_PI * delta_x * math.sin(theta_rad) / wavelength


def tone_offset(x_ref: np.ndarray, x_ch: np.ndarray, geometric_rad: float = 0.0) -> Tuple[float, float]:
    """(offset_rad, coherence) of one channel against the reference from tone samples."""
    a = np.asarray(x_ref).ravel()
    b = np.asarray(x_ch).ravel()
    if a.size == 0 or a.size != b.size:
        raise ValueError("tone_offset: need equal-length, non-empty sample arrays")
    s = complex(np.vdot(a, b))  # sum conj(x_ref) * x_ch
    p = float(np.sqrt(np.vdot(a, a).real * np.vdot(b, b).real))
    coh = abs(s) / p if p > 0 else 0.0
    return _wrap(math.atan2(s.imag, s.real) - geometric_rad), coh


@dataclass
class Calibration:
    """Offsets by (antenna id, LO frequency). ``freq_tol_hz``: how far a read's frequency
    may be from a calibrated one and still use it (default 1 kHz: offsets change on retune)."""

    reference: str
    offsets: Dict[Tuple[str, float], float] = field(default_factory=dict)
    coherence: Dict[Tuple[str, float], float] = field(default_factory=dict)
    n_samples: Dict[Tuple[str, float], int] = field(default_factory=dict)
    freq_tol_hz: float = 1e3
    source: str = "<calibration>"

    # -------------------------------------------------------------- lookup
    def antennas(self) -> List[str]:
        return sorted({self.reference} | {a for a, _ in self.offsets})

    def offset(self, antenna: str, freq_hz: float) -> float:
        """Offset (rad) of ``antenna`` at ``freq_hz``; the reference is 0 at any frequency.
        Raises InputError naming the file if the antenna/frequency was not calibrated."""
        antenna = str(antenna)
        if antenna == self.reference:
            return 0.0
        best, best_df = None, None
        for (a, f), o in self.offsets.items():
            if a != antenna:
                continue
            df = abs(f - freq_hz)
            if best_df is None or df < best_df:
                best, best_df = o, df
        if best is None:
            raise InputError(f"{self.source}: antenna {antenna!r} is not in the calibration "
                             f"(calibrated: {', '.join(self.antennas())})")
        if best_df > self.freq_tol_hz:
            raise InputError(f"{self.source}: no offset for antenna {antenna!r} at "
                             f"{freq_hz / 1e6:.4f} MHz (nearest is {best_df / 1e3:.1f} kHz away)")
        return best

    def offsets_for(self, antennas: Sequence[str], freq_hz: float) -> np.ndarray:
        """Offsets (rad) of several antennas at one frequency, e.g. the columns of a read matrix."""
        return np.array([self.offset(a, freq_hz) for a in antennas], dtype=float)

    def correct_phases(self, phases, antennas: Sequence[str], freqs_hz, convention: str = "+") -> np.ndarray:
        """Apply the offsets to read phases (rad). ``antennas``/``freqs_hz``: one per phase
        (same shape after flattening; a scalar frequency applies to all)."""
        ph = np.asarray(phases, dtype=float)
        flat = ph.ravel()
        ants = list(np.asarray(antennas, dtype=object).ravel())
        if len(ants) != flat.size:
            raise ValueError("correct_phases: one antenna id per phase is needed")
        fr = np.broadcast_to(np.asarray(freqs_hz, dtype=float), ph.shape).ravel()
        cache = {}
        off = np.empty(flat.size)
        for i, (a, f) in enumerate(zip(ants, fr)):
            key = (str(a), float(f))
            if key not in cache:
                cache[key] = self.offset(key[0], key[1])
            off[i] = cache[key]
        sign = 1.0 if convention == "+" else -1.0
        return np.mod(flat + sign * off, TWO_PI).reshape(ph.shape)

    def correct_baseband(self, x: np.ndarray, antenna: str, freq_hz: float) -> np.ndarray:
        """Baseband samples of ``antenna`` with its offset removed (x exp(-j o))."""
        return np.asarray(x) * np.exp(-1j * self.offset(antenna, freq_hz))

    # -------------------------------------------------------------- file I/O
    def to_dict(self) -> dict:
        rows = []
        for (a, f), o in sorted(self.offsets.items()):
            rows.append({"antenna": a, "freq_hz": f, "offset_rad": o,
                         "coherence": self.coherence.get((a, f)),
                         "n_samples": self.n_samples.get((a, f))})
        return {"format": FORMAT, "version": 1, "reference": self.reference,
                "convention": "x_ch*exp(-j offset); '+' phases: phi+offset; '-' phases: phi-offset",
                "offsets": rows}

    def save(self, path: str) -> None:
        with open(path, "w") as fh:
            json.dump(self.to_dict(), fh, indent=1)
            fh.write("\n")

    @classmethod
    def from_dict(cls, d: dict, source: str = "<calibration>") -> "Calibration":
        if not isinstance(d, dict):
            raise InputError(f"{source}: calibration must be a JSON object")
        if d.get("format", FORMAT) != FORMAT:
            raise InputError(f"{source}: format is {d.get('format')!r}, expected {FORMAT!r}")
        ref = d.get("reference")
        if ref is None:
            raise InputError(f"{source}: key 'reference' is missing")
        rows = d.get("offsets")
        if not isinstance(rows, list):
            raise InputError(f"{source}: key 'offsets' must be a list")
        cal = cls(reference=str(ref), source=source)
        for i, r in enumerate(rows):
            if not isinstance(r, dict):
                raise InputError(f"{source}: offsets[{i}] is not an object")
            for key in ("antenna", "freq_hz", "offset_rad"):
                if r.get(key) is None:
                    raise InputError(f"{source}: offsets[{i}].{key} is missing")
            try:
                f = float(r["freq_hz"])
                o = float(r["offset_rad"])
            except (TypeError, ValueError):
                raise InputError(f"{source}: offsets[{i}] freq_hz/offset_rad must be numbers")
            if not (math.isfinite(f) and math.isfinite(o)) or f <= 0:
                raise InputError(f"{source}: offsets[{i}] has a non-finite or non-positive value")
            key = (str(r["antenna"]), f)
            if key in cal.offsets:
                raise InputError(f"{source}: offsets[{i}] duplicates antenna {key[0]!r} at {f} Hz")
            cal.offsets[key] = _wrap(o)
            if r.get("coherence") is not None:
                cal.coherence[key] = float(r["coherence"])
            if r.get("n_samples") is not None:
                cal.n_samples[key] = int(r["n_samples"])
        return cal

    @classmethod
    def load(cls, path: str) -> "Calibration":
        try:
            with open(path) as fh:
                d = json.load(fh)
        except OSError as e:
            raise InputError(f"{path}: cannot read calibration ({e.strerror})")
        except json.JSONDecodeError as e:
            raise InputError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})")
        return cls.from_dict(d, source=str(path))


def calibrate_tone(samples: np.ndarray, antennas: Sequence[str], freq_hz: float,
                   reference: int = 0, tone_xyz=None, antenna_xyz=None,
                   tone_doa_deg: Optional[float] = None, delta_x: Optional[Sequence[float]] = None,
                   calibration: Optional[Calibration] = None,
                   min_coherence: float = 0.5) -> Calibration:
    """Offsets of every channel from simultaneous tone samples.

    ``samples``: complex (n_channels, n) baseband, one row per antenna, time-aligned.
    ``antennas``: ids, one per row. ``freq_hz``: LO (tone) frequency. Geometry: either
    ``tone_xyz`` + ``antenna_xyz`` (rows, metres; exact near-field), or ``tone_doa_deg`` +
    ``delta_x`` (signed metres of each channel from the reference along the axis), or
    neither (tone equidistant, geometric 0). Adds to ``calibration`` if given (another
    frequency). Raises InputError if a channel's coherence is below ``min_coherence``.
    """
    x = np.asarray(samples)
    if x.ndim != 2 or x.shape[0] != len(antennas) or x.shape[0] < 2:
        raise InputError("tone calibration: need >= 2 channels, one antenna id per channel")
    if not np.all(np.isfinite(x)):
        raise InputError("tone calibration: samples contain NaN/Inf")
    lam = C_LIGHT / float(freq_hz)
    ref_id = str(antennas[reference])
    cal = calibration if calibration is not None else Calibration(reference=ref_id)
    if cal.reference != ref_id:
        raise InputError(f"tone calibration: reference {ref_id!r} differs from the existing "
                         f"calibration's {cal.reference!r}")
    for i, a in enumerate(antennas):
        if i == reference:
            continue
        if tone_xyz is not None:
            if antenna_xyz is None:
                raise InputError("tone calibration: tone position given without antenna positions")
            geo = geometric_near(tone_xyz, antenna_xyz[reference], antenna_xyz[i], lam)
        elif tone_doa_deg is not None:
            if delta_x is None:
                raise InputError("tone calibration: tone DoA given without antenna spacings")
            geo = geometric_far(float(delta_x[i]), math.radians(tone_doa_deg), lam)
        else:
            geo = 0.0
        o, coh = tone_offset(x[reference], x[i], geo)
        if coh < min_coherence:
            raise InputError(f"tone calibration: channel {a!r} coherence {coh:.2f} < "
                             f"{min_coherence} (tone missing or too weak?)")
        key = (str(a), float(freq_hz))
        cal.offsets[key] = o
        cal.coherence[key] = coh
        cal.n_samples[key] = int(x.shape[1])
    return cal


def load_channel_captures(paths: Sequence[str]) -> Tuple[np.ndarray, Optional[float]]:
    """Read one capture per channel (same length, time-aligned) into an (n_ch, n) array.

    ``.npy`` files are read directly; anything else goes through the project's capture
    reader (``drivers.capture.read_capture``). Returns (samples, center_freq or None).
    """
    rows, freq = [], None
    for p in paths:
        p = str(p)
        if p.endswith(".npy"):
            try:
                a = np.load(p)
            except (OSError, ValueError) as e:
                raise InputError(f"{p}: cannot read ({e})")
        else:
            try:
                from drivers.capture import read_capture  # written by the I/O engineer
            except ImportError:
                raise InputError(f"{p}: capture reader (drivers.capture) unavailable; use .npy")
            a, info = read_capture(p)
            f = getattr(info, "center_freq", None)
            freq = f if freq is None else freq
        rows.append(np.asarray(a).ravel())
    n = min(r.size for r in rows)
    if n == 0:
        raise InputError(f"{paths[0]}: empty capture")
    if any(r.size != n for r in rows):
        n = min(r.size for r in rows)  # trailing samples of longer captures are dropped
    return np.vstack([r[:n] for r in rows]).astype(np.complex128), freq
