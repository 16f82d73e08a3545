"""Record types: frozen dataclasses that leave the stream with their absolute index and time.

Every record has ``type`` (a string naming the record family, the first key of its JSON
form), ``sample`` (absolute sample index at the *capture's input rate* of the event's first
sample), ``time_s`` (seconds since capture start, sample clock) and ``utc`` (POSIX seconds or
None). Protocol records (``gen2``, ``sensor``, ...) are defined beside their decoders and
subclass :class:`Record`; the generic ones live here.

``to_dict()`` gives a JSON-ready dict (NaN/Inf -> None, numpy scalars -> Python, bytes -> hex),
which is what every sink writes, so JSON Lines, CSV and SQLite hold the same values.
"""

import dataclasses
import math
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any, ClassVar, Dict, Optional

import numpy as np


_SCALARS = (str, int, bool, type(None))


def _plain(v: Any) -> Any:
    t = type(v)
    if t in _SCALARS:                  # the common case first: no conversion
        return v
    if t is float:
        return v if math.isfinite(v) else None
    if isinstance(v, (np.generic,)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (bytes, bytearray)):
        return v.hex().upper()
    if isinstance(v, np.ndarray):
        return [_plain(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    return v


def utc_iso(utc: Optional[float]) -> Optional[str]:
    """POSIX seconds -> ISO 8601 UTC string with microseconds and a trailing Z (None stays None)."""
    if utc is None:
        return None
    return datetime.fromtimestamp(utc, tz=timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


@dataclass(frozen=True)
class Record:
    """Base of every record. Subclasses set the class attribute ``TYPE``."""

    TYPE: ClassVar[str] = "record"
    sample: int
    time_s: float
    utc: Optional[float] = None

    @property
    def type(self) -> str:
        return self.TYPE

    def field(self, key: str, default=None):
        """Value of decoded field ``key`` for records with a ``fields`` tuple of (name, value)
        pairs (pairs rather than a dict keep records frozen and hashable)."""
        for k, v in getattr(self, "fields", ()):
            if k == key:
                return v
        return default

    def to_dict(self) -> Dict[str, Any]:
        """JSON-ready dict: ``type`` first, ``utc`` as ISO 8601 text, NaN -> None.

        A dataclass field named ``fields`` holding (name, value) pairs becomes a JSON object.
        """
        d: Dict[str, Any] = {"type": self.TYPE}
        for name in _field_names(type(self)):
            v = getattr(self, name)
            if name == "fields":  # raw decoded fields: a tuple of (name, value) pairs
                v = dict(v)
            d[name] = _plain(v)
        d["utc"] = utc_iso(self.utc)
        return d


_FIELD_NAMES: Dict[type, tuple] = {}
_FAST_NAMES: Dict[type, Any] = {}     # frozenset of field names, None when __init__ is needed


def make_record(cls: type, values: Dict[str, Any]) -> "Record":
    """``cls(**values)`` for a frozen record dataclass, built by setting its ``__dict__``
    (about 5x cheaper than the frozen ``__init__``, which sets each field through
    ``object.__setattr__``; decoders emit a record every few milliseconds of stream).

    ``values`` must name every field exactly once (no defaults are filled in). Falls back to
    ``cls(**values)`` for a class with ``__post_init__`` or ``__slots__`` (which the shortcut
    would skip) and raises TypeError, like ``__init__``, on missing or unknown names."""
    names = _FAST_NAMES.get(cls, False)
    if names is False:                  # first record of this class
        fast = not hasattr(cls, "__post_init__") and "__slots__" not in cls.__dict__
        names = _FAST_NAMES[cls] = frozenset(_field_names(cls)) if fast else None
    if names is None:
        return cls(**values)
    if values.keys() != names:
        raise TypeError(f"{cls.__name__}: make_record needs exactly the fields {_field_names(cls)}, "
                        f"got {tuple(values)}")
    r = object.__new__(cls)
    object.__setattr__(r, "__dict__", dict(values))
    return r


def _field_names(cls: type) -> tuple:
    """Dataclass field names of ``cls`` in declaration order (cached: ``dataclasses.fields``
    costs several microseconds per call, and sinks call this once per record)."""
    names = _FIELD_NAMES.get(cls)
    if names is None:
        names = _FIELD_NAMES[cls] = tuple(f.name for f in dataclasses.fields(cls))
    return names


@dataclass(frozen=True)
class StreamHealth(Record):
    """Stream accounting, emitted by sources on events (overflow, drop, gap) and at the end.

    ``event``: "overflow" | "queue_drop" | "gap" | "timeout" | "nonfinite" | "clipping" |
    "no_carrier" | "summary" | ... ; ``lost_samples``: samples lost in this event;
    ``total_lost``: lost so far in the run; ``detail``: free text for humans.
    """

    TYPE: ClassVar[str] = "health"
    event: str = "summary"
    lost_samples: int = 0
    total_lost: int = 0
    detail: str = ""


@dataclass(frozen=True)
class WarningRecord(Record):
    """A condition worth a user's attention that is not a loss of samples (e.g. no carrier)."""

    TYPE: ClassVar[str] = "warning"
    code: str = ""
    message: str = ""
