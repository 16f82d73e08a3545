"""Exact sample-index <-> time mapping for one stream.

Conventions
-----------
* A stream's samples have *absolute indices* counted from the first sample of the capture
  (or of the device's start), including samples that were lost: after a loss of ``n`` samples
  the next chunk's start index jumps by ``n``.
* ``time_s`` is seconds since the capture's first sample (index 0), on the sample clock.
* ``utc`` is POSIX seconds (UTC) when known, e.g. from SigMF ``core:datetime`` or a
  device's hardware time, else ``None``.
* Rates are ``fractions.Fraction`` so that rate changes map indices exactly: after a block
  with ratio ``r = out_rate / in_rate``, input index ``i`` corresponds to output position
  ``i * r`` (a Fraction, not necessarily an integer).
"""

import numbers
from dataclasses import dataclass, replace
from fractions import Fraction
from typing import Optional, Union

Number = Union[int, float, Fraction]


def as_rate(rate: Number) -> Fraction:
    """Convert a sample rate in samples/s to an exact positive Fraction.

    Floats are converted through their shortest decimal representation, so 2e6 -> 2000000
    and 1e6/3 keeps 17 significant digits. Raises ValueError for rates <= 0 or non-finite.
    """
    if isinstance(rate, Fraction):
        r = rate
    elif isinstance(rate, int):
        r = Fraction(rate)
    else:
        f = float(rate)
        if f != f or f in (float("inf"), float("-inf")):
            raise ValueError(f"sample rate {rate!r} is not finite")
        r = Fraction(repr(f))
    if r <= 0:
        raise ValueError(f"sample rate {rate!r} must be positive")
    return r


def _exact(index: Number) -> Fraction:
    """An index as an exact Fraction (numpy integers become Python ints first)."""
    if isinstance(index, numbers.Integral):
        return Fraction(int(index))
    return Fraction(index)


@dataclass(frozen=True)
class TimeAnchor:
    """Ties absolute sample index ``sample`` of a stream to a time.

    ``sample`` may be a Fraction after a rate change (a position between two output samples).
    ``t_s``: seconds since capture start at ``sample``; ``utc``: POSIX seconds at ``sample`` or
    None; ``host_monotonic``: the host's ``time.monotonic()`` at ``sample`` for live sources.
    """

    sample: Fraction
    rate: Fraction
    t_s: float = 0.0
    utc: Optional[float] = None
    host_monotonic: Optional[float] = None

    def __post_init__(self):
        object.__setattr__(self, "sample", Fraction(self.sample))
        object.__setattr__(self, "rate", as_rate(self.rate))

    def seconds(self, index: Number) -> float:
        """Seconds since capture start of absolute sample ``index`` (int or Fraction)."""
        return self.t_s + float((_exact(index) - self.sample) / self.rate)

    def utc_at(self, index: Number) -> Optional[float]:
        """POSIX UTC seconds of sample ``index``, or None when the anchor has no UTC."""
        if self.utc is None:
            return None
        return self.utc + float((_exact(index) - self.sample) / self.rate)

    def index_at(self, t_s: float) -> Fraction:
        """Absolute (fractional) sample index at ``t_s`` seconds since capture start."""
        return self.sample + Fraction(repr(float(t_s - self.t_s))) * self.rate

    def rescaled(self, ratio: Fraction) -> "TimeAnchor":
        """The same instant seen after a rate change by ``ratio = out_rate / in_rate``."""
        ratio = Fraction(ratio)
        return replace(self, sample=self.sample * ratio, rate=self.rate * ratio)

    def moved_to(self, index: Number) -> "TimeAnchor":
        """An equivalent anchor re-expressed at another sample ``index`` of the same stream."""
        idx = _exact(index)
        dt = float((idx - self.sample) / self.rate)
        return replace(
            self,
            sample=idx,
            t_s=self.t_s + dt,
            utc=None if self.utc is None else self.utc + dt,
            host_monotonic=None if self.host_monotonic is None else self.host_monotonic + dt,
        )
