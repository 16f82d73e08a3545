"""Sample formats of capture files (SigMF datatypes) and sample-rate values.

A SigMF datatype name is ``[c|r]`` (complex or real) + ``f32|f64|i32|i16|i8|u32|u16|u8``
+ ``_le|_be`` (byte order; omitted for 8-bit types), e.g. ``cf32_le``, ``ci16_le``, ``cu8``.

Scaling convention (the usual one for SDR captures; full scale maps to about +-1.0):

* floats are taken as they are;
* signed N-bit integers: ``x / 2**(N-1)`` (ci16: ``x / 32768``, ci8: ``x / 128``);
* unsigned N-bit integers: ``(x - (2**N - 1) / 2) / 2**(N-1)`` (cu8: ``(x - 127.5) / 128``).

Real datatypes become complex64 with a zero imaginary part. Every conversion is vectorized
and, for integer types of up to 16 bits, exactly invertible: ``to_raw(from_raw(b)) == b``
(32-bit integer types keep the 24-bit precision of complex64).
"""

import math
import re
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Dict, Optional

import numpy as np

from sdr_reader.errors import InputError
from sdr_reader.timebase import as_rate

_NAME = re.compile(r"^([cr])([fiu])(8|16|32|64)(?:_(le|be))?$")


@dataclass(frozen=True)
class DataType:
    """One sample format.

    ``name``: canonical SigMF name; ``component``: numpy dtype of one component (I or Q, or the
    real value) with its byte order; ``is_complex``; ``sample_size``: bytes per sample (both
    components for complex types); ``scale`` / ``offset``: normalized = (raw - offset) * scale;
    ``clip_level``: smallest normalized magnitude of a component at an extreme code (integer
    types), or 1.0 for float types (nominal full scale).
    """

    name: str
    component: np.dtype
    is_complex: bool
    scale: float
    offset: float

    @property
    def sample_size(self) -> int:
        return self.component.itemsize * (2 if self.is_complex else 1)

    @property
    def is_float(self) -> bool:
        return self.component.kind == "f"

    @property
    def clip_level(self) -> float:
        if self.is_float:
            return 1.0
        info = np.iinfo(self.component)
        return float(min(info.max - self.offset, self.offset - info.min) * self.scale)

    # ------------------------------------------------------------------ reading
    def from_raw(self, raw: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """Components ``raw`` (1-D, dtype ``component``; I,Q interleaved for complex types) ->
        complex64 samples (a new array, or ``out`` of the right length)."""
        n = len(raw) // 2 if self.is_complex else len(raw)
        if out is None:
            out = np.empty(n, np.complex64)
        flat = out.view(np.float32)
        if self.is_complex:
            target = flat
        else:
            flat[1::2] = 0.0
            target = flat[0::2]
        if self.is_float:
            # a float64 value beyond float32's range becomes inf without numpy's warning: the
            # capture reader's non-finite check reports it (nonfinite="error" / "zero")
            with np.errstate(over="ignore", invalid="ignore"):
                np.copyto(target, raw, casting="unsafe")
        elif self.offset:
            np.subtract(raw, np.float32(self.offset), out=target, casting="unsafe")
            target *= np.float32(self.scale)
        else:
            np.multiply(raw, np.float32(self.scale), out=target, casting="unsafe")
        return out

    def from_bytes(self, data: bytes) -> np.ndarray:
        """Raw bytes (a whole number of samples) -> complex64 samples."""
        if len(data) % self.sample_size:
            raise ValueError(f"{len(data)} bytes is not a whole number of {self.name} samples")
        return self.from_raw(np.frombuffer(data, dtype=self.component))

    # ------------------------------------------------------------------ writing
    def to_raw(self, samples: np.ndarray) -> np.ndarray:
        """Complex (or real) samples -> components of this type, ready for ``tobytes()``.

        Integer types are scaled, rounded to the nearest code and clipped to the code range;
        real types keep the real part. Raises ValueError for NaN/Inf samples with an integer
        type (they have no code).
        """
        x = np.asarray(samples)
        if np.iscomplexobj(x) and self.is_complex:
            comps = x.astype(np.complex128 if self.component.itemsize == 8 else np.complex64, copy=False)
            comps = comps.view(comps.real.dtype)
        elif self.is_complex:
            comps = np.zeros(2 * x.size, np.float64)
            comps[0::2] = x.ravel()
        else:
            comps = np.real(x).ravel()
        if self.is_float:
            return comps.astype(self.component)
        if not np.isfinite(comps).all():
            raise ValueError(f"NaN/Inf samples cannot be written as {self.name}")
        info = np.iinfo(self.component)
        codes = np.rint(comps.astype(np.float64) / self.scale + self.offset)
        np.clip(codes, info.min, info.max, out=codes)
        return codes.astype(self.component)

    def to_bytes(self, samples: np.ndarray) -> bytes:
        return self.to_raw(samples).tobytes()


_CACHE: Dict[str, DataType] = {}


def lookup(name: Any, where: str = "") -> DataType:
    """The DataType named ``name`` (SigMF spelling, case-insensitive; ``_le`` may be omitted
    for little-endian). Raises InputError (prefixed with ``where``) for an unknown name."""
    prefix = f"{where}: " if where else ""
    if not isinstance(name, str):
        raise InputError(f"{prefix}datatype {name!r} is not a string")
    key = name.strip().lower()
    if key in _CACHE:
        return _CACHE[key]
    m = _NAME.match(key)
    if not m:
        raise InputError(f"{prefix}unknown datatype {name!r} (expected e.g. cf32_le, ci16_le, ci8, cu8)")
    cr, kind, bits, order = m.groups()
    bits = int(bits)
    if kind == "f" and bits not in (32, 64) or kind in "iu" and bits == 64:
        raise InputError(f"{prefix}unknown datatype {name!r} (no {kind}{bits} in SigMF)")
    if bits == 8 and order:
        raise InputError(f"{prefix}unknown datatype {name!r} (8-bit types have no byte order)")
    order = order or "le"
    dtype = np.dtype(("<" if order == "le" else ">") + kind + str(bits // 8))
    if kind == "f":
        scale, offset = 1.0, 0.0
    elif kind == "i":
        scale, offset = 1.0 / 2 ** (bits - 1), 0.0
    else:
        scale, offset = 1.0 / 2 ** (bits - 1), (2 ** bits - 1) / 2.0
    canon = cr + kind + str(bits) + ("" if bits == 8 else "_" + order)
    dt = DataType(canon, dtype, cr == "c", scale, offset)
    _CACHE[key] = dt
    return dt


# ---------------------------------------------------------------------- rates and freqs
MIN_RATE, MAX_RATE = 1e-3, 1e13   # S/s: plausible sample rates (keeps times finite floats)


def parse_rate(value: Any, where: str) -> Fraction:
    """A sample rate in samples/s (number or numeric text like ``"2e6"``) -> exact Fraction.

    Raises InputError naming ``where`` (file or option) for a missing, non-numeric, zero,
    negative, non-finite or implausible (outside ``MIN_RATE..MAX_RATE``) rate. Booleans are rejected (JSON ``true`` is not a rate).
    """
    if value is None:
        raise InputError(f"{where}: sample rate is missing")
    if isinstance(value, bool) or not isinstance(value, (int, float, str, Fraction, np.number)):
        raise InputError(f"{where}: sample rate {value!r} is not a number")
    if isinstance(value, str):
        try:
            value = float(value.strip())
        except ValueError:
            raise InputError(f"{where}: sample rate {value!r} is not a number") from None
    if isinstance(value, np.number):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(f"{where}: sample rate {value!r} is not finite")
    if value <= 0:
        raise InputError(f"{where}: sample rate {value!r} must be positive")
    if not MIN_RATE <= value <= MAX_RATE:
        raise InputError(f"{where}: sample rate {value!r} is outside {MIN_RATE:g}..{MAX_RATE:g} S/s")
    try:
        return as_rate(value)
    except (ValueError, OverflowError) as e:
        raise InputError(f"{where}: sample rate {value!r} is invalid ({e})") from None


def parse_freq(value: Any, where: str) -> Optional[float]:
    """A centre frequency in Hz (number or numeric text) -> float, None stays None.

    Raises InputError naming ``where`` for non-numeric or non-finite values (negative values
    are allowed: baseband files may be described relative to another reference).
    """
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, str, np.number)):
        raise InputError(f"{where}: frequency {value!r} is not a number")
    try:
        f = float(value.strip() if isinstance(value, str) else value)
    except (ValueError, OverflowError):
        raise InputError(f"{where}: frequency {value!r} is not a number") from None
    if not math.isfinite(f):
        raise InputError(f"{where}: frequency {value!r} is not finite")
    return f
