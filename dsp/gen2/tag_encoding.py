"""EPC Gen2 tag-to-reader baseband encoding: FM0 and Miller (M = 2, 4, 8).

Conventions
-----------
* A reply is described at two levels:

  - **half-symbol levels** ``L`` (+1/-1): two per bit. For FM0 a half-symbol is one half-bit;
    for Miller-M it is M subcarrier half-cycles whose sign pattern is ``q = (+1, -1, +1, ...)``
    (length M) times the level.
  - **chips**: the +-1 waveform in units of one chip = 1 / (2 BLF) seconds (an FM0 half-bit
    or a Miller subcarrier half-cycle). ``chips = kron(L, q)``.

* "+1" is the level of the first chip of the preamble (after the pilot); the pilot starts
  with the same level. This fixes the sign of the channel ``h`` reported per read
  (see ``sdr_reader/gen2/records.py``).
* FM0 (phy-reference.md section 2): the level inverts at every bit boundary, data-0 also
  inverts mid-bit. Preamble half-bits ``1 1 -1 1 -1 -1 1 -1 -1 -1 1 1`` ("1 0 1 0 v 1");
  TRext=1 adds a pilot of 12 data-0 before it.
* Miller-M: the baseband level inverts between two consecutive data-0 and mid-symbol for a
  data-1; the pilot is 4 (TRext=0) or 16 (TRext=1) symbols of unmodulated subcarrier and
  flows into the preamble ``010111`` without an inversion.
* Every reply ends with a dummy data-1 (added by :func:`reply_levels` when ``dummy``).

Waveforms at a sample rate: :func:`chips_to_waveform` evaluates the chip sequence on a sample
grid with any (fractional) number of samples per chip, either point-sampled at each sample
instant or averaged over each sample interval (integrate-and-dump ADC model). Time 0 of the
waveform is the first chip's leading edge; sample ``n`` covers ``[t0 + n / rate, t0 + (n+1) / rate)``.
"""

from typing import Sequence, Tuple

import numpy as np

ENCODINGS = ("FM0", "M2", "M4", "M8")

FM0_PREAMBLE_LEVELS = np.array([1, 1, -1, 1, -1, -1, 1, -1, -1, -1, 1, 1], dtype=np.int8)
MILLER_PREAMBLE_BITS = np.array([0, 1, 0, 1, 1, 1], dtype=np.uint8)


def miller_m(encoding: str) -> int:
    """Chips per half-symbol: 1 for FM0, M for Miller-M ("M2" -> 2)."""
    try:
        return {"FM0": 1, "M2": 2, "M4": 4, "M8": 8}[encoding]
    except KeyError:
        raise ValueError(f"unknown Gen2 tag encoding {encoding!r} (expected one of {ENCODINGS})") from None


def encoding_from_m_field(m_field: int) -> str:
    """Query's 2-bit M field (0..3) -> "FM0", "M2", "M4", "M8"."""
    if m_field not in (0, 1, 2, 3):
        raise ValueError(f"Query M field must be 0..3, got {m_field!r}")
    return ENCODINGS[m_field]


def bit_rate(encoding: str, blf_hz: float) -> float:
    """Tag data rate in bit/s: BLF for FM0, BLF / M for Miller-M."""
    return blf_hz / miller_m(encoding)


def chip_rate(blf_hz: float) -> float:
    """Chips per second (2 BLF for every encoding)."""
    return 2.0 * blf_hz


def half_symbol_pattern(encoding: str) -> np.ndarray:
    """Sign pattern ``q`` of the chips within one half-symbol: (+1) for FM0, (+1,-1,...) for Miller."""
    m = miller_m(encoding)
    return np.where(np.arange(m) % 2 == 0, 1, -1).astype(np.int8)


# --------------------------------------------------------------------------- levels
def fm0_levels(bits: Sequence[int], last_level: int = 1) -> np.ndarray:
    """FM0 half-bit levels of ``bits`` following a half-bit of level ``last_level``."""
    b = np.asarray(bits, dtype=np.int64).ravel()
    if b.size == 0:
        return np.zeros(0, dtype=np.int8)
    # The level inverts at every boundary; within a bit it inverts again for data-0.
    # Number of inversions up to the first half of bit j: j + 1 + (zeros before j).
    zeros_before = np.concatenate(([0], np.cumsum(b == 0)[:-1]))
    first = last_level * np.where((np.arange(b.size) + 1 + zeros_before) % 2 == 0, 1, -1)
    second = np.where(b == 0, -first, first)
    out = np.empty(2 * b.size, dtype=np.int8)
    out[0::2] = first
    out[1::2] = second
    return out


def miller_levels(bits: Sequence[int], last_level: int = 1, last_bit: int = 1) -> np.ndarray:
    """Miller baseband half-symbol levels of ``bits`` after a symbol that ended at ``last_level``
    with data bit ``last_bit`` (the pilot counts as ending in a 1: no inversion into a 0)."""
    b = np.asarray(bits, dtype=np.int64).ravel()
    if b.size == 0:
        return np.zeros(0, dtype=np.int8)
    prev = np.concatenate(([last_bit], b[:-1]))
    # inversions before the first half of bit j: boundary 0->0 ones plus mid-symbol ones of data-1s
    inv_boundary = (b == 0) & (prev == 0)
    inv_mid_before = np.concatenate(([0], np.cumsum(b == 1)[:-1]))
    n_inv = np.cumsum(inv_boundary) + inv_mid_before
    first = last_level * np.where(n_inv % 2 == 0, 1, -1)
    second = np.where(b == 1, -first, first)
    out = np.empty(2 * b.size, dtype=np.int8)
    out[0::2] = first
    out[1::2] = second
    return out


def pilot_levels(encoding: str, trext: bool) -> np.ndarray:
    """Half-symbol levels of the pilot (empty for FM0 without TRext)."""
    if miller_m(encoding) == 1:
        return np.tile(np.array([1, -1], dtype=np.int8), 12) if trext else np.zeros(0, dtype=np.int8)
    n = 16 if trext else 4
    return np.ones(2 * n, dtype=np.int8)


def preamble_levels(encoding: str) -> np.ndarray:
    """Half-symbol levels of the preamble proper (the part that ``Gen2Read.sample`` points at)."""
    if miller_m(encoding) == 1:
        return FM0_PREAMBLE_LEVELS.copy()
    return miller_levels(MILLER_PREAMBLE_BITS, last_level=1, last_bit=1)


def data_levels(encoding: str, bits: Sequence[int]) -> np.ndarray:
    """Half-symbol levels of data ``bits`` sent right after the preamble."""
    if miller_m(encoding) == 1:
        return fm0_levels(bits, last_level=int(FM0_PREAMBLE_LEVELS[-1]))
    pre = preamble_levels(encoding)
    return miller_levels(bits, last_level=int(pre[-1]), last_bit=1)


def reply_levels(encoding: str, bits: Sequence[int], trext: bool = False,
                 dummy: bool = True) -> Tuple[np.ndarray, int]:
    """Half-symbol levels of a whole reply: pilot + preamble + bits (+ dummy 1).

    Returns ``(levels, n_pilot_levels)``; the preamble starts at half-symbol ``n_pilot_levels``.
    """
    payload = np.concatenate((np.asarray(bits, dtype=np.uint8).ravel(), [1] if dummy else []))
    pil = pilot_levels(encoding, trext)
    lv = np.concatenate((pil, preamble_levels(encoding), data_levels(encoding, payload.astype(np.uint8))))
    return lv.astype(np.int8), len(pil)


_PATTERNS = {}


def levels_to_chips(encoding: str, levels: Sequence[int]) -> np.ndarray:
    """Expand half-symbol levels to chips (``kron(levels, q)``, int8)."""
    q = _PATTERNS.get(encoding)
    if q is None:
        q = _PATTERNS[encoding] = half_symbol_pattern(encoding)
    return (np.asarray(levels, dtype=np.int8)[:, None] * q[None, :]).ravel()


def reply_chips(encoding: str, bits: Sequence[int], trext: bool = False,
                dummy: bool = True) -> Tuple[np.ndarray, int]:
    """Chips of a whole reply; returns ``(chips, n_pilot_chips)``."""
    lv, npil = reply_levels(encoding, bits, trext, dummy)
    return levels_to_chips(encoding, lv), npil * miller_m(encoding)


def reply_duration_s(encoding: str, n_bits: int, blf_hz: float, trext: bool = False,
                     dummy: bool = True) -> float:
    """Duration in seconds of a reply carrying ``n_bits`` data bits (pilot and preamble included)."""
    m = miller_m(encoding)
    n_levels = len(pilot_levels(encoding, trext)) + 12 + 2 * (n_bits + (1 if dummy else 0))
    return n_levels * m / chip_rate(blf_hz)


def pilot_duration_s(encoding: str, blf_hz: float, trext: bool) -> float:
    """Duration of the pilot in seconds (0 when there is none)."""
    return len(pilot_levels(encoding, trext)) * miller_m(encoding) / chip_rate(blf_hz)


# --------------------------------------------------------------------------- sampling
def chips_to_waveform(chips: Sequence[int], rate: float, blf_hz: float, n_samples: int,
                      t0_s: float = 0.0, mode: str = "average") -> np.ndarray:
    """The +-1 chip waveform on a sample grid (float64; 0 outside the reply).

    ``rate``: samples/s; ``blf_hz``: the tag's *actual* BLF (nominal x (1 + error)), so chips
    last ``1 / (2 blf_hz)`` s; ``t0_s``: time of the first chip's leading edge relative to
    sample 0's start (may be fractional in samples, or negative). ``mode="average"`` gives each
    sample the mean of the waveform over its interval; ``"point"`` samples at each interval's start.
    Vectorized: cost O(n_samples + len(chips)).
    """
    c = np.asarray(chips, dtype=np.float64).ravel()
    tc = 1.0 / chip_rate(blf_hz)                       # chip length, s
    n = int(n_samples)
    if mode == "point":
        pos = (np.arange(n) / rate - t0_s) / tc         # in chips
        k = np.floor(pos).astype(np.int64)
        inside = (k >= 0) & (k < c.size)
        out = np.zeros(n)
        out[inside] = c[k[inside]]
        return out
    if mode != "average":
        raise ValueError(f"mode must be 'average' or 'point', got {mode!r}")
    # primitive F(p) = integral_0^p of the chip function, p in chips, clamped to [0, K]
    cum = np.concatenate(([0.0], np.cumsum(c)))
    edges = (np.arange(n + 1) / rate - t0_s) / tc
    p = np.clip(edges, 0.0, float(c.size))
    k = np.minimum(np.floor(p).astype(np.int64), max(c.size - 1, 0))
    if c.size == 0:
        return np.zeros(n)
    prim = cum[k] + (p - k) * c[k]
    return np.diff(prim) * (rate * tc)
