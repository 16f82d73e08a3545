"""FSK sensor-tag demodulation: channelizer, packet detection, timing/clock recovery, decoding.

Signal model (complex baseband around the carrier)::

    r(t) = (C + a u s(x(t))) exp(j theta_c(t)) + noise,   s = +-1 square wave (dsp/squarewave.py),
    x(t) = x0 + 2 pi integral f_b(t) dt,  f_b = F0 (bit 0) or F1 (bit 1), times (1 + eps)

``theta_c`` is the carrier's phase (CFO, drift, phase noise), ``u`` the tag channel's
phase, ``eps`` the tag's clock error (subcarriers and bit rate scale together: F (1 + eps),
bit period T / (1 + eps)). The tag's lines sit at ``k F (1 + eps)`` from the carrier for
odd signed ``k`` (``k = -1`` is the lower sideband).

Receiver (:class:`FskReceiver`):

1. :class:`Channelizer` -- an overlap-save FFT filter bank extracts one narrow channel per
   used line (tone x k) and one at the carrier, decimating by ``D`` in the same step
   (zero-phase: channel sample ``m`` is input sample ``m D``); cost ~ one FFT per hop at the
   input rate (rows in batches of 4, pocketfft's vector width). The carrier channel's
   smoothed phasor is the phase reference of the lines; its SNR is measured per packet
   (:func:`reference_snr_db`) and a carrier too weak to be a reference (< 5 dB over 1 ms)
   is not used: that packet is decoded noncoherently (``PacketResult.reference``).
2. Detection (per tag) -- per-bit tone-energy difference of the fundamental lines of both
   sidebands, each energy that of a bit-long matched filter (r-sample block DFTs at the
   hypothesis' line offset added coherently over the bit, on a 1/6-bit grid), correlated
   with the preamble+sync pattern at every clock-error hypothesis of a grid fine enough
   that the residual offset over one bit stays <= ~0.16 cycle, scaled by a robust noise
   estimate; peaks above ``threshold`` (sigmas) with non-maximum suppression over a header
   length are candidates (start, eps hypothesis). (Adding sub-bit block energies instead,
   as before, cost ~3-4 dB of detection statistic at 10 dB.)
3. Decoding (:func:`decode_packet`) -- the clock error from the header's lines gated by the
   known header tones, the two tones of each line order added coherently (phase-continuous
   keying), on a fine eps grid around the hypothesis (:func:`estimate_clock_offset`; no
   keying sidelobes, unlike a plain line spectrum); the timing from the header's coherent
   metric; then both again over the whole packet with the decided bits. Decisions: per-bit
   correlators on every line with fractional bit edges (interpolated cumulative sums);
   when every tone has an integer number of cycles per bit (``fsk-v1``) the lines are
   combined coherently with decision-directed amplitude estimates (sliding window), else
   their energies add. CRC check; collision flags.

Indices: channel indices count from the receiver's first input sample (index 0);
:class:`PacketResult.sample` is an input-rate index in the same count. Frequencies in Hz.
"""

import math
from dataclasses import dataclass, field, replace
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import scipy.fft as sfft

from .carrier import phasor
from .crc import bits_to_int, crc16_ccitt_false, int_to_bits
from .indexing import ix

try:   # scipy's pocketfft binding: strided input and out= (scipy.fft.fft allocates and copies)
    from scipy.fft._pocketfft.pypocketfft import c2c as _C2C
except ImportError:   # pragma: no cover - other scipy layouts: the public API (same values)
    _C2C = None

CRC_KINDS = ("crc16_ccitt_false", "none")
CARRIER = (-1, 0)   # key of the carrier reference channel in a receiver's channel map


# --------------------------------------------------------------------------- packet format
@dataclass(frozen=True)
class PacketFormat:
    """Bit layout of one packet, MSB first.

    ``preamble`` and ``sync``: known bits (tuples of 0/1); ``fields``: (name, n_bits) in
    transmission order after the sync; ``crc``: "crc16_ccitt_false" (16 bits after the
    fields) or "none"; ``crc_fields``: names the CRC covers (default: every field).
    """

    preamble: Tuple[int, ...]
    sync: Tuple[int, ...]
    fields: Tuple[Tuple[str, int], ...]
    crc: str = "crc16_ccitt_false"
    crc_fields: Optional[Tuple[str, ...]] = None

    @property
    def header(self) -> Tuple[int, ...]:
        return tuple(self.preamble) + tuple(self.sync)

    @property
    def crc_bits(self) -> int:
        return 16 if self.crc == "crc16_ccitt_false" else 0

    @property
    def payload_bits(self) -> int:
        return sum(n for _, n in self.fields)

    @property
    def n_bits(self) -> int:
        return len(self.header) + self.payload_bits + self.crc_bits

    def _crc_input(self, bits: np.ndarray) -> np.ndarray:
        covered = set(self.crc_fields) if self.crc_fields is not None else None
        parts, pos = [], len(self.header)
        for name, n in self.fields:
            if covered is None or name in covered:
                parts.append(bits[pos:pos + n])
            pos += n
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.uint8)

    def encode(self, values: Dict[str, int]) -> np.ndarray:
        """Packet bits (uint8) for field ``values`` (missing fields are 0), CRC appended."""
        out = [np.asarray(self.header, dtype=np.uint8)]
        for name, n in self.fields:
            v = int(values.get(name, 0))
            if not 0 <= v < (1 << n):
                raise ValueError(f"field {name}={v} does not fit in {n} bits")
            out.append(int_to_bits(v, n))
        bits = np.concatenate(out)
        if self.crc_bits:
            bits = np.concatenate([bits, int_to_bits(crc16_ccitt_false(self._crc_input(bits)), 16)])
        return bits

    def decode(self, bits: np.ndarray) -> Tuple[Dict[str, int], Optional[bool]]:
        """(field values, crc_ok) from a whole packet's bits (crc_ok None without a CRC)."""
        bits = np.asarray(bits, dtype=np.uint8)
        vals, pos = {}, len(self.header)
        for name, n in self.fields:
            vals[name] = bits_to_int(bits[pos:pos + n])
            pos += n
        if not self.crc_bits:
            return vals, None
        got = bits_to_int(bits[pos:pos + 16])
        return vals, got == crc16_ccitt_false(self._crc_input(bits))


def fsk_v1_format() -> PacketFormat:
    """The project's default packet (docs/sensor-tags.md ``fsk-v1``)."""
    return PacketFormat(tuple(int_to_bits(0xAAAA, 16)), tuple(int_to_bits(0x2DD4, 16)),
                        (("tag_id", 16), ("seq", 8), ("sensor", 12), ("vref", 12)), "crc16_ccitt_false")


# --------------------------------------------------------------------------- modulation params
@dataclass(frozen=True)
class FskConfig:
    """Modulation of one tag family / subcarrier pair.

    ``f0_hz``/``f1_hz``: subcarriers for bit 0 / bit 1 (Hz, nominal); ``bit_rate`` bit/s;
    ``clock_tolerance``: maximum relative tag clock error searched (0.025 = +-2.5 %);
    ``harmonics``: odd harmonic orders used in decoding (1 = fundamentals only; 3 adds the
    third harmonics when they fit in the band); ``detector``: "auto" (coherent when every
    tone has an integer number of cycles per bit), "coherent" or "noncoherent";
    ``threshold``: detection threshold in noise sigmas of the header correlation;
    ``sidebands``: "both" (complex baseband) -- a real-valued input has both by symmetry.
    """

    f0_hz: float = 100e3
    f1_hz: float = 150e3
    bit_rate: float = 1000.0
    clock_tolerance: float = 0.025
    harmonics: Tuple[int, ...] = (1,)
    detector: str = "auto"
    threshold: float = 6.0

    @property
    def tones(self) -> Tuple[float, float]:
        return (float(self.f0_hz), float(self.f1_hz))

    def cycles_per_bit(self) -> Tuple[float, float]:
        return (self.f0_hz / self.bit_rate, self.f1_hz / self.bit_rate)

    def coherent(self) -> bool:
        if self.detector == "coherent":
            return True
        if self.detector == "noncoherent":
            return False
        return all(abs(c - round(c)) < 1e-6 for c in self.cycles_per_bit())


def line_half_width(cfg: FskConfig, k: int, f: float, cfo_margin_hz: float = 300.0) -> float:
    """Half-width (Hz) a channel around line ``k`` of tone ``f`` must pass: clock error,
    two bit-rate lobes of the keying and a residual-CFO margin."""
    return abs(k) * f * cfg.clock_tolerance + 2.0 * cfg.bit_rate + cfo_margin_hz


# --------------------------------------------------------------------------- channelizer
def kaiser_lowpass(K: int, cutoff: float, beta: float) -> np.ndarray:
    """Zero-phase windowed-sinc low-pass of ``2 K + 1`` taps (index ``n = -K..K``): cutoff
    ``cutoff`` as a fraction of Nyquist (0..1), Kaiser window ``beta``, unit gain at DC.
    (The window method of scipy.signal.firwin, without importing scipy.signal.)"""
    n = np.arange(-K, K + 1, dtype=np.float64)
    h = cutoff * np.sinc(cutoff * n) * np.kaiser(2 * K + 1, beta)
    return h / np.sum(h)


class Channelizer:
    """Overlap-save FFT filter bank: narrow channels at arbitrary centres, decimated by ``D``.

    ``centres_hz``: wanted centres (Hz, relative to DC of the input); each is rounded to the
    nearest FFT bin, the exact centre used is ``self.centres[i]`` and the channel output is
    ``c_i[m] = (x * h)[m D] exp(-j 2 pi centres[i] m D / rate)``, with ``h`` a zero-phase
    Kaiser-window low-pass (pass ``half_width_hz``, stop at ``rate / (2 D)``, ~70 dB): the
    mixing phase is referenced to input index 0, so channel sample ``m`` is input sample
    ``m D`` exactly. ``D`` is the largest power of two with ``rate / D >= 4 half_width``.

    ``process(x)`` returns a (n_channels, n_out) complex64 array of the outputs that became
    available; the input is delayed internally by the filter's half-length ``K`` samples
    (the outputs are still indexed exactly); ``flush()`` pads zeros to release the rest.
    """

    def __init__(self, rate: float, centres_hz: Sequence[float], half_width_hz: float,
                 atten_db: float = 70.0, min_rate_hz: Optional[float] = None):
        self.rate = float(rate)
        hw = float(half_width_hz)
        self.half_width = hw
        need = max(4.0 * hw, float(min_rate_hz or 0.0))
        D = 1
        while self.rate / (2 * D) >= need:
            D *= 2
        self.D = D
        self.out_rate = self.rate / D
        trans = self.out_rate / 2.0 - hw
        if trans <= 0:
            raise ValueError(f"half-width {hw:g} Hz is too wide for rate {self.rate:g}")
        ntaps = int(math.ceil((atten_db - 8.0) / (2.285 * 2 * math.pi * trans / self.rate))) + 1
        K = -(-(ntaps // 2) // D) * D
        K = max(K, D)
        N = 1 << max(12, int(math.ceil(math.log2(16 * K))))
        while N // D < 32:
            N *= 2
        self.N, self.K = N, K
        self.L = (N - 2 * K) // D * D
        beta = 0.1102 * (atten_db - 8.7)
        h = kaiser_lowpass(K, (hw + trans / 2.0) / (self.rate / 2.0), beta)
        hc = np.zeros(N)
        hc[:K + 1] = h[K:]
        hc[-K:] = h[:K]
        H = np.real(np.fft.fft(hc))
        self.bins = np.array([int(round(c * N / self.rate)) % N for c in centres_hz], dtype=np.int64)
        self.centres = np.array([((b + N // 2) % N - N // 2) * self.rate / N for b in self.bins])
        M = N // D
        self._q = np.concatenate([np.arange(0, M // 2), np.arange(-M // 2, 0)])
        self._H = (H[self._q % N] / D).astype(np.float32)          # same low-pass for every channel
        self._set_bins(self.bins)
        self._valid = slice(K // D, (K + self.L) // D)
        self.reset()

    def _set_bins(self, bins: np.ndarray) -> None:
        N = self.N
        self.bins = np.asarray(bins, dtype=np.int64) % N
        self.centres = np.array([((b + N // 2) % N - N // 2) * self.rate / N for b in self.bins])
        self._idx = (self.bins[:, None] + self._q[None, :]) % N     # (C, M)
        self._hp = None

    def _hp_rows(self, nb: int) -> np.ndarray:
        """(nb, C, M) channel spectra weights for the next ``nb`` blocks: the low-pass times
        each block's mixing phase ``exp(-j 2 pi bin s_m / N)`` (``s_m = m L - K``, the
        block's absolute start), applied before the inverse FFT (a per-block constant
        commutes with it). The phase repeats every ``P = N / gcd(L, N)`` blocks, so a table
        of ``P + nb`` blocks serves any run of ``nb`` by slicing (no per-call exponentials)."""
        N, L = self.N, self.L
        P = N // math.gcd(L, N)
        m0 = self._block % P
        if self._hp is None or len(self._hp) < m0 + nb:
            m = np.arange(P + max(nb, 32), dtype=np.int64)
            ph = np.exp(-2j * np.pi * ((self.bins[None, :] * (m[:, None] * L - self.K)) % N) / N)
            self._hp = (ph[:, :, None] * self._H[None, None, :]).astype(np.complex64)
        return self._hp[m0:m0 + nb]

    def shift(self, delta_bins: int) -> None:
        """Move every channel by ``delta_bins`` FFT bins (``rate / N`` Hz each) from the next
        block on (e.g. to follow a drifting carrier); outputs stay indexed and mixed exactly
        by the formula of the class docstring with the new ``centres``."""
        if delta_bins:
            self._set_bins(self.bins + int(delta_bins))

    @property
    def n_channels(self) -> int:
        return len(self.bins)

    def reset(self) -> None:
        # pending input (not yet a whole block) in self._store[:self._n], K zeros before input
        # index 0; the FFT work rows persist across calls (fresh ~0.5 MB arrays per chunk
        # cost page faults)
        if not hasattr(self, "_store"):
            self._store = np.zeros(self.N + self.L, dtype=np.complex64)
            self._work = np.zeros((0, self.N), dtype=np.complex64)
        self._store[:self.K] = 0
        self._n = self.K
        self._block = 0          # next block index m: covers input [m L - K, m L - K + N)
        self.n_in = 0

    def _spectra(self, x: np.ndarray, nb: int) -> np.ndarray:
        """FFTs of the next ``nb`` blocks of the stream ``store[:p] + x`` (block j starts at
        j L), in place in the work array: the blocks that begin in the pending store are
        assembled from both parts, the others copied straight from ``x`` (an overlapping
        strided view; the copy into the work rows is faster than pocketfft reading the view
        itself), then one in-place transform (:data:`_C2C`: no allocation, no wrapper copy)."""
        N, L, p = self.N, self.L, self._n
        if len(self._work) < nb:
            self._work = np.zeros((nb, N), dtype=np.complex64)
        X = self._work[:nb]
        j_in = min(nb, -(-p // L))              # blocks starting inside the store
        for j in range(j_in):
            h = min(p - j * L, N)                 # store samples in block j
            X[j, :h] = self._store[j * L:j * L + h]
            if h < N:
                X[j, h:] = x[:N - h]
        body = None
        if nb > j_in:
            o = j_in * L - p                      # block j_in starts at x[o]
            body = np.ndarray((nb - j_in, N), dtype=np.complex64, buffer=x, offset=o * x.itemsize,
                              strides=(L * x.itemsize, x.itemsize))
        if body is not None:
            np.copyto(X[j_in:], body)
        if _C2C is None:
            return sfft.fft(X, axis=1, overwrite_x=True)          # in place (contiguous complex64)
        return _C2C(X, axes=[1], forward=True, inorm=0, out=X)

    batch = 4       # FFT rows per call: a multiple of this (pocketfft transforms 4 rows at once)

    def process(self, x: np.ndarray, final: bool = False) -> np.ndarray:
        """Channel outputs of the blocks completed by ``x`` (in whole batches of ``batch``
        blocks unless ``final``; the rest stays pending)."""
        x = np.ascontiguousarray(x, dtype=np.complex64)
        self.n_in += len(x)
        p = self._n
        n = p + len(x)
        N, L = self.N, self.L
        nb = (n - N) // L + 1 if n >= N else 0
        if nb > self.batch and not final:
            nb -= nb % self.batch                 # whole batches of rows (the FFT's vector width)
        if nb <= 0 or (nb < self.batch and not final):
            if n > len(self._store):
                st = np.zeros(n, dtype=np.complex64)
                st[:p] = self._store[:p]
                self._store = st
            self._store[p:n] = x
            self._n = n
            return np.zeros((self.n_channels, 0), dtype=np.complex64)
        X = self._spectra(x, nb)
        Y = X[:, self._idx]                                                # (nb, C, M)
        Y *= self._hp_rows(nb)
        if _C2C is None:
            Y = sfft.ifft(Y, axis=2, overwrite_x=True)
        else:
            _C2C(Y, axes=[2], forward=False, inorm=2, out=Y)              # = ifft, in place
        z = Y[:, :, self._valid]                                           # (nb, C, L/D)
        out = np.ascontiguousarray(z.transpose(1, 0, 2)).reshape(self.n_channels, -1)
        self._block += nb
        # keep the stream from nb L on: [nb L, n)
        c = nb * L
        rem = n - c
        if len(self._store) < rem:
            st = np.zeros(rem + L, dtype=np.complex64)
            st[:p] = self._store[:p]
            self._store = st
        if c >= p:
            self._store[:rem] = x[c - p:]
        else:
            keep = self._store[c:p].copy()
            self._store[:p - c] = keep
            self._store[p - c:rem] = x
        self._n = rem
        return out

    def flush(self) -> np.ndarray:
        """Pad zeros so every input sample's channel outputs (index < ceil(n_in / D)) come out."""
        want = -(-self.n_in // self.D)
        have = self._block * (self.L // self.D)
        if want <= have:
            return np.zeros((self.n_channels, 0), dtype=np.complex64)
        n_in = self.n_in
        pad = np.zeros(self.N + self.L, dtype=np.complex64)
        y = self.process(pad, final=True)
        self.n_in = n_in
        return y[:, :want - have]


# --------------------------------------------------------------------------- packet decoding
@dataclass
class LineSet:
    """Channel signals of one tag around one packet: ``data[(tone, k)]`` complex arrays at
    ``fc`` (samples/s), all starting at channel index ``start`` and mixed by ``centres[(tone, k)]``
    Hz referenced to that start (i.e. ``data[l][m] ~ r(start + m) exp(-j 2 pi centre m / fc)``).
    ``carrier_hz``: the carrier offset measured over this span (Hz, NaN when unknown)."""

    data: Dict[Tuple[int, int], np.ndarray]
    centres: Dict[Tuple[int, int], float]
    fc: float
    start: int
    carrier_hz: float = float("nan")
    reference: str = "none"
    reference_snr_db: float = float("nan")
    pass_hz: float = float("inf")      # channel passband half-width (Hz): lines must lie within it


@dataclass
class PacketResult:
    """One decoded (or failed) packet.

    ``sample``: input-rate index of the first preamble bit's start; ``chan_start``: the same
    in channel samples (float); ``bits``: hard decisions (whole packet); ``values``/``crc_ok``
    from the :class:`PacketFormat`; ``clock_error``: estimated eps; ``amplitude``: estimated
    tag modulation amplitude ``a`` (full-scale units); ``snr_db``: per-bit SNR of the combined
    fundamental lines (~ Eb/N0 of the fundamentals); ``header_errors``: wrong header bits;
    ``collided``: an overlapping packet on the same pair or a second signal inside this one;
    ``interference``: the collision metric; ``tag_key``: which configured pair; ``carrier_hz``:
    carrier offset measured over the packet (Hz; NaN without a carrier reference);
    ``reference``: the lines' phase reference -- "carrier" (the carrier channel smoothed over
    ``carrier_smooth_s``), "weak" (the same, from a carrier below ``ref_snr_db`` over that
    window), "none" (too weak to be a phase reference, or no carrier channel: noncoherent
    per-bit energies when there is a carrier channel); ``reference_snr_db``: the reference's SNR (dB) over
    ``carrier_smooth_s``.
    """

    tag_key: int
    sample: int
    chan_start: float
    bits: np.ndarray
    values: Dict[str, int]
    crc_ok: Optional[bool]
    clock_error: float
    amplitude: float
    snr_db: float
    header_errors: int
    collided: bool = False
    interference: float = 0.0
    coherent: bool = False
    detection_sigma: float = 0.0
    inverted: bool = False
    carrier_hz: float = float("nan")
    reference: str = "none"
    reference_snr_db: float = float("nan")


def _interp_points(edges: np.ndarray, n1: int):
    """(i, i + 1, 1 - f, f) of :func:`_bit_sums`' linear interpolation at ``edges`` in a
    cumulative sum of length ``n1`` (shared by every signal cut at the same edges)."""
    e = np.asarray(edges, dtype=np.float64) + 0.5
    np.maximum(e, 0.0, out=e)
    np.minimum(e, n1 - 1.000001, out=e)      # (ufuncs: np.clip's wrapper costs more here)
    i = e.astype(np.int64)                   # e >= 0: truncation is the floor
    f = e - i
    return i, i + 1, 1 - f, f


def _bit_sums(cs: np.ndarray, edges: np.ndarray, ip=None) -> np.ndarray:
    """Sums of a signal between fractional ``edges`` (sample units) from its cumulative sum
    ``cs`` (cs[i] = sum of samples < i, length n+1), by linear interpolation; edge ``e`` is a
    time in sample units (sample j sits at time j, covering [j - 1/2, j + 1/2))."""
    i, i1, g, f = _interp_points(edges, len(cs)) if ip is None else ip
    v = cs[i] * g
    v += cs[i1] * f
    return v[..., 1:] - v[..., :-1]


def _sliding(v: np.ndarray, w: int, exclude_self: bool = False) -> np.ndarray:
    """Sum of ``v`` over a window of +-w elements (clipped at the ends)."""
    cs = np.concatenate([[0], np.cumsum(v)])
    n = len(v)
    i = np.arange(n)
    lo, hi = np.maximum(i - w, 0), np.minimum(i + w + 1, n)
    s = cs[hi] - cs[lo]
    return s - v if exclude_self else s


def _window_sum(v: np.ndarray, w: int) -> np.ndarray:
    """``s[i] = v[i] + ... + v[i + w - 1]`` along axis 0 (``len(v) - w + 1`` rows) by doubling:
    partial sums over 1, 2, 4, ... rows, the ones of ``w``'s binary digits added (about
    log2(w) + popcount(w) array additions instead of w - 1)."""
    n = len(v) - w + 1
    out, pos, part, width = None, 0, v, 1
    while True:
        if w & width:
            seg = part[pos:pos + n]
            if out is None:
                out = seg.copy()
            else:
                out += seg
            pos += width
        if 2 * width > w:
            return out
        part = part[:-width] + part[width:]    # sums over 2 width rows
        width *= 2


def _parabola(y: np.ndarray, j: int) -> float:
    """Vertex offset (in grid steps, within +-1) of the parabola through y[j-1..j+1]."""
    if j <= 0 or j >= len(y) - 1:
        return 0.0
    y0, y1, y2 = float(y[j - 1]), float(y[j]), float(y[j + 1])
    den = y0 - 2 * y1 + y2
    return min(1.0, max(-1.0, 0.5 * (y0 - y2) / den)) if den < 0 else 0.0


class _Demod:
    """Per-line correlators of one packet segment.

    For clock error ``eps`` and first-bit start ``tau`` (channel samples into the segment)
    bit ``i`` spans ``[tau + i T, tau + (i+1) T)``, ``T = nb / (1 + eps)``; line ``(tone, k)``
    sits at ``nu = k F_tone (1 + eps)`` Hz. :meth:`sums` returns per-(sub)bit sums of the line
    derotated by ``nu`` and re-referenced to its bit's start ``t_i``, so that for a bit on
    that tone ``y ~ g_k exp(j k phi_i) T / sub`` with ``g_k`` the line's complex amplitude
    (carrier phase, channel and ``exp(j k x0)``) and ``phi_i`` the subcarrier phase at the
    bit's start relative to the packet start (0 mod 2 pi when cycles per bit are integers).
    """

    def __init__(self, ls: LineSet, cfg: FskConfig, lines: Sequence[Tuple[int, int]]):
        self.ls, self.cfg, self.lines = ls, cfg, list(lines)
        self.fc = ls.fc
        self.nb = ls.fc / cfg.bit_rate
        self.n = len(next(iter(ls.data.values())))
        self.m = np.arange(self.n, dtype=np.float64)
        self._cache: Dict[Tuple[float, Tuple[int, int]], np.ndarray] = {}

    def nu(self, line, eps) -> float:
        tone, k = line
        return k * self.cfg.tones[tone] * (1 + eps)

    def _cumsum(self, eps: float, l) -> np.ndarray:
        key = (float(eps), l)
        cs = self._cache.get(key)
        if cs is None:
            d = self.nu(l, eps) - self.ls.centres[l]
            w = self.ls.data[l] * phasor(self.n, -2 * np.pi * d / self.fc, block=128)
            cs = np.empty(self.n + 1, dtype=np.complex128)
            cs[0] = 0
            np.cumsum(w, out=cs[1:])
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[key] = cs
        return cs

    def sums(self, eps: float, taus, nbits: int, sub: int = 1, lines=None) -> Dict[Tuple[int, int], np.ndarray]:
        """y[line]: (n_tau, nbits * sub) complex sums (see the class docstring)."""
        taus = np.atleast_1d(np.asarray(taus, dtype=np.float64))
        T = self.nb / (1 + eps)
        e = taus[:, None] + np.arange(nbits * sub + 1)[None, :] * (T / sub)
        kb = (np.arange(nbits * sub) // sub) * T     # bit start of each sub-interval, minus tau
        out = {}
        ip = _interp_points(e, self.n + 1)           # the same edges for every line
        for l in (self.lines if lines is None else lines):
            s = _bit_sums(self._cumsum(eps, l), e, ip)
            w = 2j * np.pi * (self.nu(l, eps) / self.fc)
            # exp(w (tau + kb)) factored: n_tau + n exponentials instead of n_tau n
            s *= np.exp(w * taus)[:, None]
            s *= np.exp(w * kb)[None, :]
            out[l] = s
        return out


def _available_lines(cfg: FskConfig, centres: Dict[Tuple[int, int], float]) -> List[Tuple[int, int]]:
    return [l for l in centres if abs(l[1]) in cfg.harmonics or abs(l[1]) == 1]


def _subcarrier_phase(cfg: FskConfig, bits: np.ndarray) -> np.ndarray:
    """Subcarrier phase (rad) at each bit's start relative to the first bit's start."""
    cyc = np.asarray(cfg.cycles_per_bit())
    c = cyc[np.asarray(bits, dtype=np.int64)]
    return 2 * np.pi * np.concatenate([[0.0], np.cumsum(c - np.floor(c))[:-1]])


def _coherent_metric(y, bits: np.ndarray, phi: np.ndarray, tones_coherent: bool = True) -> np.ndarray:
    """Sum over line orders k of |sum over bits of the active tone's y e^{-j k phi}|^2.

    ``y[(tone, k)]``: (n_tau, nbits); +k and -k add in power. ``tones_coherent``: the two
    tones of one order share the subcarrier phase (phase-continuous FSK) and add coherently
    -- the metric then has fine structure in timing at 1 / (F1 - F0) (sharp, but it must be
    searched on a grid finer than that); otherwise each tone adds in power (smooth in
    timing, ~ one bit wide)."""
    b = np.asarray(bits, dtype=np.int64)
    tot = 0.0
    for k in sorted({k for (_, k) in y}):
        A = 0.0
        for tone in (0, 1):
            v = y.get((tone, k))
            if v is None:
                continue
            w = np.where(b == tone, np.exp(-1j * k * phi), 0)
            if tones_coherent:
                A = A + v @ w
            else:
                tot = tot + np.abs(v @ w) ** 2
        if tones_coherent:
            tot = tot + np.abs(A) ** 2
    return np.atleast_1d(tot)


def estimate_clock_offset(dm: _Demod, eps: float, tau: float, bits: np.ndarray, span: float,
                          step: Optional[float] = None, sub: Optional[int] = None,
                          tones_coherent: bool = False) -> float:
    """Refine ``eps`` within ``+-span`` given known (or decided) ``bits`` starting at ``tau``.

    Each line's (sub)bit sums at ``eps`` are gated by the bits' tones and correlated with
    the residual tone ``exp(j 2 pi k F_tone d (m - tau) / fc)`` a clock offset ``d`` leaves,
    each gated line coherently over all the bits of its tone (the keying is known, so the
    keying sidelobes of a plain line spectrum stay small); the tones add in power unless
    ``tones_coherent`` (needs the timing to a fraction of 1 / (F1 - F0)). Returns the eps."""
    cfg = dm.cfg
    nbits = len(bits)
    fmax = max(cfg.tones)
    if sub is None:   # sub-bit sums short enough that the largest offset loses < ~4 %
        sub = int(min(16, max(1, math.ceil(fmax * span / cfg.bit_rate / 0.15))))
    if step is None:
        step = 0.5 * cfg.bit_rate / (fmax * nbits)
    grid = np.arange(-span, span + step / 2, step)
    y = dm.sums(eps, [tau], nbits, sub)
    T = dm.nb / (1 + eps)
    mq = (np.arange(nbits * sub) + 0.5) * (T / sub)          # sub-interval centres - tau
    b = np.repeat(np.asarray(bits, dtype=np.int64), ix(sub))
    phi = np.repeat(_subcarrier_phase(cfg, bits), ix(sub))
    tot = np.zeros(len(grid))
    if not tones_coherent:
        # each gated line's spectrum by one zero-padded FFT over the (uniform) sub-bit
        # sequence, its power interpolated onto the common eps grid
        nq = nbits * sub
        L = 1 << int(math.ceil(math.log2(8 * nq)))
        ls = list(y)
        tn = np.array([tone for tone, _ in ls])
        kk = np.array([k for _, k in ls], dtype=np.float64)
        xs = np.stack([y[l][0] for l in ls]) * np.exp(-1j * kk[:, None] * phi[None, :])
        xs[b[None, :] != tn[:, None]] = 0
        P = sfft.fft(xs, L, axis=1)
        P = P.real ** 2 + P.imag ** 2
        kf = np.array([k * cfg.tones[tone] for tone, k in ls])
        pos = (kf[:, None] * (T / sub) / dm.fc * grid[None, :] * L) % L
        j0 = pos.astype(np.int64)                 # pos >= 0
        f = pos - j0
        rows = np.arange(len(ls))[:, None]
        terms = P[rows, j0 % L] * (1 - f) + P[rows, (j0 + 1) % L] * f
        for i in range(len(ls)):                  # the lines added in order (as before)
            tot += terms[i]
    for k in (sorted({k for (_, k) in y}) if tones_coherent else ()):
        A = np.zeros(len(grid), dtype=np.complex128)
        for tone in (0, 1):
            v = y.get((tone, k))
            if v is None:
                continue
            sel = b == tone
            vv = v[0, sel] * np.exp(-1j * k * phi[sel])
            E = np.exp(-2j * np.pi * (k * cfg.tones[tone] / dm.fc) * np.outer(grid, mq[sel]))
            A += E @ vv
        tot += np.abs(A) ** 2
    j = int(np.argmax(tot))
    e = float(eps + (grid[j] + _parabola(tot, j) * step))
    return min(cfg.clock_tolerance, max(-cfg.clock_tolerance, e))


def estimate_timing(dm: _Demod, eps: float, tau0: float, bits: np.ndarray, span: float,
                    step: float, tones_coherent: bool = False) -> Tuple[float, float]:
    """(tau, metric) maximizing :func:`_coherent_metric` of ``bits`` over ``tau0 +- span``
    (channel samples, grid ``step``), with parabolic interpolation."""
    taus = tau0 + np.arange(-span, span + step / 2, step)
    y = dm.sums(eps, taus, len(bits))
    met = _coherent_metric(y, bits, _subcarrier_phase(dm.cfg, bits), tones_coherent)
    j = int(np.argmax(met))
    return float(taus[j] + _parabola(met, j) * step), float(met[j])


def demodulate_bits(y, cfg: FskConfig, nbits: int, known: np.ndarray, coherent: bool,
                    window_bits: int = 12, iterations: int = 3):
    """Hard bits and per-tone metrics from per-bit line sums ``y[(tone, k)]`` (1-D, nbits).

    ``known``: the header's tone sequence (decisions fixed there). Noncoherent: the energies
    of each tone's lines add. Coherent: each line order's amplitude ``g_k`` is estimated from
    the decided active-tone sums over +-``window_bits`` bits (the bit itself excluded), and
    each tone's metric is ``Re sum_k conj(g_k) y_(tone,k) e^{-j k phi}`` (maximal-ratio
    combining of every line, both sidebands coherently); decisions are iterated.
    Returns (bits, M (2, nbits)).
    """
    ks = sorted({k for (_, k) in y})
    nh = len(known)
    E = np.zeros((2, nbits))
    for (t, k), v in y.items():
        E[t] += np.abs(v) ** 2
    bits = (E[1] > E[0]).astype(np.uint8)
    bits[:nh] = known
    M = E
    if not coherent:
        return bits, M
    for it in range(iterations):
        phi = _subcarrier_phase(cfg, bits)
        rot = {k: np.exp(-1j * k * phi) for k in ks}
        M = np.zeros((2, nbits))
        for k in ks:
            act = np.zeros(nbits, dtype=np.complex128)
            for t in (0, 1):
                v = y.get((t, k))
                if v is not None:
                    act = np.where(bits == t, v * rot[k], act)
            g = _sliding(act, window_bits, exclude_self=True)
            for t in (0, 1):
                v = y.get((t, k))
                if v is not None:
                    M[t] += np.real(np.conj(g) * v * rot[k])
        new = (M[1] > M[0]).astype(np.uint8)
        new[:nh] = known
        if np.array_equal(new, bits):
            break
        bits = new
    return bits, M


def decode_packet(ls: LineSet, cfg: FskConfig, fmt: PacketFormat, t0: float, tag_key: int = 0,
                  sample_of=None, invert: bool = False, eps0: float = 0.0,
                  eps_span: Optional[float] = None, abort_header_errors: Optional[int] = None) -> PacketResult:
    """Decode one packet whose header starts near channel offset ``t0`` (samples into ``ls``)
    with clock error near ``eps0`` (within ``+-eps_span``, default the whole tolerance).

    Steps: clock error from the header (:func:`estimate_clock_offset`), timing from the
    header's coherent metric, first decisions; then clock error and timing again over the
    whole packet with the decided bits, final decisions, CRC. Clock, timing and the first
    decisions use the fundamental lines; the final decisions every configured line. ``sample_of(chan_index_float)
    -> int`` maps an absolute channel index to the input-rate index (default: identity).
    ``invert`` swaps the meaning of F0/F1. ``abort_header_errors``: stop after the header
    stage when the first (per-bit energy) decisions of the header have more wrong bits than
    this -- not a packet (a partial match or noise); the result then carries those header
    errors, the first decisions, ``crc_ok`` False and no statistics.
    """
    header = np.asarray(fmt.header, dtype=np.uint8)
    nh = len(header)
    nbits = fmt.n_bits
    lines = _available_lines(cfg, ls.centres)
    fund = [l for l in lines if abs(l[1]) == 1]
    # the fundamentals (81 % of the square wave's power) estimate clock and timing; every
    # line (harmonics too, when configured) enters the final decisions only
    dm_all = _Demod(ls, cfg, lines)
    dm = dm_all if len(fund) == len(lines) else _Demod(ls, cfg, fund)
    hdr = header if not invert else 1 - header
    tol = cfg.clock_tolerance
    span = tol if eps_span is None else min(eps_span, tol)
    coherent = cfg.coherent()
    nb = dm.nb
    fine = dm.fc / abs(cfg.f1_hz - cfg.f0_hz)          # timing fine-structure period, channel samples
    # 1. header: clock, timing (tones in power: smooth), clock again
    eps = estimate_clock_offset(dm, eps0, t0, hdr, span) if span > 0 else eps0
    tau, _ = estimate_timing(dm, eps, t0, hdr, 0.6 * nb, nb / 32)
    if span > 0:
        eps = estimate_clock_offset(dm, eps, tau, hdr, min(span, 4 * cfg.bit_rate / (max(cfg.tones) * nh)))
    # 2. whole packet: decide; clock and timing again with the decisions (timing: tones
    #    coherent on a grid finer than their fine structure); decide again
    y = {l: v[0] for l, v in dm.sums(eps, [tau], nbits).items()}
    if abort_header_errors is not None and nbits > nh:
        E = np.zeros((2, nh))
        for (tn, k), v in y.items():
            E[tn] += np.abs(v[:nh]) ** 2
        herr = int(np.sum((E[1] > E[0]).astype(np.uint8) != hdr))
        if herr > abort_header_errors:
            raw = (E[1] > E[0]).astype(np.uint8)
            first = np.concatenate([raw, np.zeros(nbits - nh, dtype=np.uint8)])
            hard = first if not invert else 1 - first
            chan_start = ls.start + tau
            smp = sample_of(chan_start) if sample_of is not None else int(round(chan_start))
            return PacketResult(tag_key, smp, chan_start, hard, {}, False if fmt.crc_bits else None, eps, 0.0,
                                float("-inf"), herr, coherent=coherent, inverted=invert, carrier_hz=ls.carrier_hz)
    bits, M = demodulate_bits(y, cfg, nbits, hdr, coherent)
    if nbits > nh:
        if span > 0:
            eps = estimate_clock_offset(dm, eps, tau, bits, min(span, 2 * cfg.bit_rate / (max(cfg.tones) * nbits)),
                                        sub=2)
        tau, _ = estimate_timing(dm, eps, tau, bits, 0.1 * nb, nb / 64)
    if coherent:
        tau, _ = estimate_timing(dm, eps, tau, bits, 1.2 * fine, fine / 10, tones_coherent=True)
    if dm_all is not dm:   # harmonics whose line at this eps lies inside their channel
        keep = [l for l in lines if abs(l[1]) == 1 or
                abs(dm_all.nu(l, eps) - ls.centres[l]) + 2 * cfg.bit_rate + 300.0 <= ls.pass_hz]
        dm_all = dm if len(keep) == len(fund) else _Demod(ls, cfg, keep)
    if nbits > nh or dm_all is not dm:
        y = {l: v[0] for l, v in dm_all.sums(eps, [tau], nbits).items()}
        bits, M = demodulate_bits(y, cfg, nbits, hdr, coherent)
    hard = bits if not invert else 1 - bits
    raw = (M[1] > M[0]).astype(np.uint8)
    herr = int(np.sum(raw[:nh] != hdr))
    values, crc_ok = fmt.decode(hard)
    amp, snr, interference = _packet_stats(y, bits, dm.nb / (1 + eps))
    chan_start = ls.start + tau
    smp = sample_of(chan_start) if sample_of is not None else int(round(chan_start))
    return PacketResult(tag_key, smp, chan_start, hard, values, crc_ok, eps, amp, snr, herr,
                        interference=interference, coherent=coherent, inverted=invert, carrier_hz=ls.carrier_hz)


def _packet_stats(y, bits: np.ndarray, nb_bit: float) -> Tuple[float, float, float]:
    """(amplitude, snr_db, interference) from the per-bit sums of the fundamental lines.

    Noise per line and bit from the inactive tone (median of |y|^2 / ln 2, robust to a
    minority of interfered bits); signal from the active tone minus that noise; amplitude
    ``a`` from the fundamental line amplitude ``(2 / pi) a`` per sample. ``interference``:
    the largest 16-bit-window ratio of excess inactive-tone energy to active-tone energy
    (a second signal on the same pair)."""
    E_act, E_oth = [], []
    for (t, k), v in y.items():
        if abs(k) != 1:
            continue
        p = np.abs(v) ** 2
        E_act.append(np.where(bits == t, p, np.nan))
        E_oth.append(np.where(bits != t, p, np.nan))
    if not E_act:
        return 0.0, float("-inf"), 0.0
    E_act, E_oth = np.array(E_act), np.array(E_oth)
    n_lines = E_act.shape[0]
    with np.errstate(all="ignore"):
        fin = E_oth[np.isfinite(E_oth)]       # (the median of the non-NaN values: np.nanmedian's, cheaper)
        noise_line = float(np.median(fin)) / math.log(2) if len(fin) else 0.0
    sig_bits = np.nansum(E_act, axis=0) - n_lines * noise_line / 2   # each bit: half the lines active
    s_mean = float(np.mean(sig_bits))
    snr = 10 * math.log10(max(s_mean, 1e-30) / max(noise_line, 1e-30))
    per_tone = max(n_lines // 2, 1)
    g = math.sqrt(max(s_mean, 0.0) / per_tone) / nb_bit
    amp = g / (2 / math.pi)
    E0 = np.nansum(np.where(np.isnan(E_act), 0, E_act), axis=0)
    Eo = np.nansum(np.where(np.isnan(E_oth), 0, E_oth), axis=0) - n_lines * noise_line / 2
    num = _sliding(np.maximum(Eo, 0), 8)
    den = _sliding(E0, 8) + 1e-30
    return amp, snr, float(np.max(num / den))


def reference_snr_db(c: np.ndarray, n: int, f_res: float = 0.0) -> float:
    """SNR (dB) of an ``n``-sample boxcar average of the carrier channel ``c`` (a tone in
    band-limited noise): ``c`` is derotated by ``f_res`` (cycles/sample, its residual
    frequency) and cut into consecutive ``n``-sample windows whose sums ``B`` are a
    constant-modulus carrier plus independent complex Gaussian noise; the moment (M2M4)
    estimator ``S = sqrt(2 M2^2 - M4)``, ``N = M2 - S`` (``Mk = mean |B|^k``) needs no phase,
    so a residual frequency error or a phase step (the bank re-centring inside the span)
    does not read as noise. -inf when no carrier shows, NaN for under 3 windows."""
    c = np.asarray(c)
    k = len(c) // n
    if k < 3:
        return float("nan")
    d = c[:k * n] * np.exp(-2j * np.pi * f_res * np.arange(k * n))
    p = np.abs(d.reshape(k, n).sum(axis=1)) ** 2
    m2, m4 = float(np.mean(p)), float(np.mean(p * p))
    s2 = 2 * m2 * m2 - m4
    if s2 <= 0:
        return float("-inf")
    sig = math.sqrt(s2)
    noise = m2 - sig
    return 10 * math.log10(sig / noise) if noise > 0 else float("inf")


# --------------------------------------------------------------------------- streaming receiver
class _RowBuffer:
    """Channel history of one tag: rows (one per channel) of complex64 samples with
    amortized appends (a chunk's outputs are written after the data in a preallocated
    array, which is compacted or grown only when full) instead of a concatenation of the
    whole history per chunk. ``rows()`` returns the current views (row ``i`` = channel
    ``i``'s samples since the buffer's first kept index)."""

    def __init__(self, n_rows: int):
        self._a = np.zeros((n_rows, 1 << 15), dtype=np.complex64)
        self._s = 0          # first kept column
        self._n = 0          # kept columns

    def __len__(self) -> int:
        return self._n

    def append(self, y: np.ndarray) -> None:
        m = y.shape[1]
        if self._s + self._n + m > self._a.shape[1]:
            cap = self._a.shape[1]
            if self._n + m > cap // 2:           # grow (keeps compactions rare)
                cap = max(2 * cap, 2 * (self._n + m))
            a = np.zeros((self._a.shape[0], cap), dtype=np.complex64) if cap != self._a.shape[1] else self._a
            a[:, :self._n] = self._a[:, self._s:self._s + self._n]
            self._a, self._s = a, 0
        self._a[:, self._s + self._n:self._s + self._n + m] = y
        self._n += m

    def drop(self, k: int) -> None:
        """Forget the first ``k`` columns."""
        k = min(int(k), self._n)
        self._s += k
        self._n -= k

    def rows(self) -> np.ndarray:
        return self._a[:, self._s:self._s + self._n]


@dataclass
class _TagState:
    key: int
    cfg: FskConfig
    fmt: PacketFormat
    lines: List[Tuple[int, int]]
    chan_idx: Dict[Tuple[int, int], int]
    buf: Dict[Tuple[int, int], np.ndarray] = field(default_factory=dict)   # views into hist's rows
    buf0: int = 0
    hist: Optional[_RowBuffer] = None
    rows: Optional[np.ndarray] = None       # channel index of each hist row
    det_next: int = 0
    pending: List[Tuple[int, float, float, bool]] = field(default_factory=list)  # (chan index, sigma, eps_h, inverted)
    done: List[Tuple[int, int]] = field(default_factory=list)             # decoded spans
    verified: set = field(default_factory=set)                            # starts with a good header
    rejected: set = field(default_factory=set)                            # starts whose header check failed
    noise_hist: List[float] = field(default_factory=list)
    tmpl_fft: Dict[int, np.ndarray] = field(default_factory=dict)                 # detector templates by FFT size
    zs: list = field(default_factory=list)       # detector statistic segments (start, step, z), channel samples


class FskReceiver:
    """Streaming multi-tag FSK receiver on complex baseband.

    ``tags``: sequence of (FskConfig, PacketFormat), one per subcarrier pair (FDMA); the
    position in the sequence is the ``tag_key`` of the results. ``rate``: input samples/s.
    ``process(x)`` consumes the next samples (index continues from the previous call) and
    returns the :class:`PacketResult` s completed so far, each decoded exactly once with its
    absolute input index; ``flush()`` at end of stream. ``try_inverted`` decodes F0/F1
    swapped as well (real-data polarity).

    ``carrier_hz``: where the carrier sits (Hz from the input's DC, e.g. the acquired CFO;
    0 for monostatic). Then the filter bank also extracts a channel at the carrier, whose
    smoothed phasor (1 ms centred boxcar) is the phase reference of every tag line: the tag
    lines ride on the carrier, so the carrier's drift and phase noise cancel and no
    full-rate NCO is needed; the bank follows the carrier's drift (all channels move
    together by whole FFT bins, which the reference cancels exactly). ``carrier_hz = None``:
    no reference (the input's carrier is already at DC and stable, or absent).
    Lines are used when they fit within ``0.45 rate`` of the carrier.
    """

    max_header_errors = 3       # a candidate with more wrong header bits is not a packet
    header_abort_slack = 3      # decoding stops after the header stage beyond max + this many errors
    interference_limit = 0.35   # second-signal energy / packet energy that flags a collision
    collision_peak = 0.6        # a second header this strong (relative) inside a packet marks a collision
    relative_peak = 0.0         # candidates below this fraction of a stronger peak within a packet are dropped
    self_margin = 0.15          # a peak inside a packet is its own bits' partial match unless it exceeds that by this
    self_sqrt = 2.2             # ... or by this times sqrt(its detection sigma) (see _self_limit)

    # harmonic lines (FskConfig.harmonics) get the fundamentals' channel width: a 3rd harmonic
    # moves by 3 F eps with the clock error, and a bank wide enough for +-3 F tol would halve
    # its decimation for every channel (~+50 % CPU); a harmonic enters a packet's decisions
    # only when its line at the packet's estimated clock error lies inside its channel
    harmonic_full_width = False
    carrier_smooth_s = 1e-3     # carrier reference: centred boxcar length, seconds
    ref_snr_db = 15.0           # carrier-reference SNR (dB over carrier_smooth_s) below which it is "weak"
    noncoherent_snr_db = 5.0    # ... and below this no reference at all (noncoherent decoding)
    lag_cfo_snr_db = 30.0       # below this reference SNR the carrier offset comes from a ~0.5 ms lag
    detect_block_bits = 384     # detection runs on batches of at least this many bit periods

    def __init__(self, rate: float, tags: Sequence[Tuple[FskConfig, PacketFormat]], try_inverted: bool = False,
                 carrier_hz: Optional[float] = None):
        self.rate = float(rate)
        self.try_inverted = try_inverted
        self.carrier_hz = None if carrier_hz is None else float(carrier_hz)
        c0 = self.carrier_hz or 0.0
        centres, hw = [], 0.0
        specs = []
        for key, (cfg, fmt) in enumerate(tags):
            lines = []
            for tone, f in enumerate(cfg.tones):
                for h in sorted(set((1,) + tuple(cfg.harmonics))):
                    if h % 2 == 0:
                        continue
                    for s in (1, -1):
                        c = s * h * f
                        w = line_half_width(cfg, h, f)
                        if abs(c0 + c) + w <= 0.45 * self.rate or h == 1:
                            lines.append((tone, s * h))
                            if h == 1 or self.harmonic_full_width:
                                hw = max(hw, w)
            specs.append((key, cfg, fmt, lines))
        self._specs = specs
        flat = []
        for key, cfg, fmt, lines in specs:
            for (tone, k) in lines:
                flat.append((key, tone, k, c0 + k * cfg.tones[tone]))
        cen = [c for *_, c in flat] + ([c0] if self.carrier_hz is not None else [])
        self.chan = Channelizer(self.rate, cen, hw)
        self.carrier_chan = len(flat) if self.carrier_hz is not None else None
        self.fc = self.chan.out_rate
        self.D = self.chan.D
        # drop harmonic lines that overlap another line's channel (other tags or own tones)
        cen = self.chan.centres
        keep = []
        for i, (key, tone, k, c) in enumerate(flat):
            if abs(k) == 1:
                keep.append(True)
                continue
            cfg = specs[key][1]
            w = line_half_width(cfg, k, cfg.tones[tone])
            clash = False
            for j, (key2, tone2, k2, c2) in enumerate(flat):
                if j == i:
                    continue
                cfg2 = specs[key2][1]
                w2 = line_half_width(cfg2, k2, cfg2.tones[tone2])
                if abs(cen[i] - cen[j]) < w + w2:
                    clash = True
            keep.append(not clash)
        self.decodes = 0
        self.tags: List[_TagState] = []
        for key, cfg, fmt, lines in specs:
            idx = {}
            for i, (key2, tone, k, c) in enumerate(flat):
                if key2 == key and keep[i]:
                    idx[(tone, k)] = i
            if self.carrier_chan is not None:
                idx[CARRIER] = self.carrier_chan
            self.tags.append(_TagState(key, cfg, fmt, [l for l in idx if l != CARRIER], idx))
        for t in self.tags:
            self._reset_buf(t)
        self.n_out = 0  # channel samples produced so far
        self._bin_hist: List[Tuple[int, int]] = []   # (first channel index, carrier bin) after each move
        if self.carrier_chan is not None:
            self._bin_hist.append((0, int(self.chan.bins[self.carrier_chan])))
        self._ramps: Dict[tuple, np.ndarray] = {}

    # -- helpers
    @staticmethod
    def _reset_buf(t: _TagState) -> None:
        keys = list(t.chan_idx)
        t.rows = np.array([t.chan_idx[l] for l in keys], dtype=np.int64)
        t.hist = _RowBuffer(len(keys))
        FskReceiver._views(t)

    @staticmethod
    def _views(t: _TagState) -> None:
        r = t.hist.rows()
        t.buf = {l: r[i] for i, l in enumerate(t.chan_idx)}

    def sample_of(self, chan_index: float) -> int:
        return int(round(chan_index * self.D))

    def _carrier_ref(self, t: _TagState, a: int, b: int) -> Tuple[np.ndarray, float, str, float]:
        """Unit carrier phasor for channel indices [a, b), the carrier offset (Hz) there, the
        reference kind and its SNR (dB, over ``carrier_smooth_s``; :func:`reference_snr_db`).

        The reference is the carrier channel smoothed by a centred boxcar of
        ``carrier_smooth_s``. Its noise is white from one window to the next, so the
        decoder's coherent sums over a packet average much of it out (a smoother reference
        with a slightly wrong frequency decodes worse: its error is systematic over the
        packet). Below ``lag_cfo_snr_db`` the carrier offset is measured at a ~0.5 ms lag
        (the channel noise's correlation over a few samples biases a lag-1 estimate toward
        0). Kinds: "carrier" (SNR >= ``ref_snr_db``); "weak" (below, same reference); "none"
        (SNR < ``noncoherent_snr_db``: no phase reference -- the phasor only removes the
        residual frequency measured over the span, which keeps the clock estimate unbiased --
        and the decoder falls back to noncoherent per-bit energies, which decode more packets
        there; measured with benchmarks/fsk_ber.py --carrier)."""
        w = max(1, int(round(self.carrier_smooth_s * self.fc / 2)))
        lo, hi = max(a - w, t.buf0), min(b + w, t.buf0 + len(t.buf[CARRIER]))
        c = t.buf[CARRIER][lo - t.buf0:hi - t.buf0].astype(np.complex128)
        res = float(np.angle(np.vdot(c[:-1], c[1:]))) * self.fc / (2 * np.pi) if len(c) > 1 else 0.0
        snr = reference_snr_db(c, 2 * w + 1, res / self.fc)
        kind = "carrier"
        if not snr >= self.lag_cfo_snr_db:
            lag = max(1, min(len(c) // 4, int(round(5e-4 * self.fc))))
            res = float(np.angle(np.vdot(c[:-lag], c[lag:]))) * self.fc / (2 * np.pi * lag)
            snr = reference_snr_db(c, 2 * w + 1, res / self.fc)
            if not snr >= self.ref_snr_db:
                kind = "weak" if snr >= self.noncoherent_snr_db else "none"
        chz = self._mean_bin_hz(lo, hi) + res
        if kind == "none":   # no phase, but the residual frequency (measured over the span) is removed
            u = np.exp(2j * np.pi * (res / self.fc) * np.arange(b - a))
            return u.astype(np.complex64), chz, kind, float(snr)
        cs = np.concatenate([[0], np.cumsum(c)])
        i = np.arange(a, b) - lo
        s = cs[np.minimum(i + w + 1, len(c))] - cs[np.maximum(i - w, 0)]
        u = s / np.maximum(np.abs(s), 1e-30)
        return u.astype(np.complex64), chz, kind, float(snr)

    def _mean_bin_hz(self, lo: int, hi: int) -> float:
        """Mean (over channel indices [lo, hi)) of the carrier channel's centre, Hz: the bank
        may have moved by whole bins inside the span (the residual phase rotation of the
        carrier channel is measured relative to the centre in effect at each sample)."""
        N = self.chan.N
        hz = lambda b: ((b + N // 2) % N - N // 2) * self.rate / N   # noqa: E731
        if hi <= lo:
            return hz(self._bin_hist[-1][1])
        tot = 0.0
        for i, (s0, b) in enumerate(self._bin_hist):
            s1 = self._bin_hist[i + 1][0] if i + 1 < len(self._bin_hist) else hi
            n = min(s1, hi) - max(s0, lo)
            if n > 0:
                tot += n * hz(b)
        first = self._bin_hist[0]
        if lo < first[0]:      # before the recorded history (pruned): the oldest bin kept
            tot += (min(first[0], hi) - lo) * hz(first[1])
        return tot / (hi - lo)

    def _lineset(self, t: _TagState, a: int, b: int) -> LineSet:
        """Channel data [a, b) (absolute channel indices) re-referenced to start a; with a
        carrier reference, each line times the conjugate carrier phasor (its mixing then
        counts bins from the carrier's bin)."""
        data, centres = {}, {}
        N = self.chan.N
        cref, bc, chz, kind, rsnr = None, 0, float("nan"), "none", float("nan")
        if self.carrier_chan is not None:
            cref, chz, kind, rsnr = self._carrier_ref(t, a, b)
            bc = int(self.chan.bins[self.carrier_chan])
        for l in t.lines:
            ci = t.chan_idx[l]
            seg = t.buf[l][a - t.buf0:b - t.buf0]
            bl = (int(self.chan.bins[ci]) - bc) % N
            # mixing phase referenced to channel index 0 -> re-reference to a
            ph = 2 * np.pi * ((bl * self.D * a) % N) / N
            d = seg * np.complex64(np.exp(1j * ph))
            if cref is not None:
                d = d * np.conj(cref[:len(d)])
            data[l] = d.astype(np.complex64, copy=False)
            centres[l] = ((bl + N // 2) % N - N // 2) * self.rate / N
        return LineSet(data, centres, self.fc, a, chz, kind, rsnr, self.chan.half_width)

    def _decode_at(self, t: _TagState, c0: int, P: int, margin: int, end: int,
                   header_only: bool = False, invert_first: bool = False, eps0: float = 0.0) -> Optional[PacketResult]:
        a = max(t.buf0, c0 - margin)
        b = min(end, c0 + P + margin)
        if b - a < P // 2 and not header_only:
            return None
        ls = self._lineset(t, a, b)
        fmt = t.fmt
        if header_only:
            fmt = PacketFormat(fmt.preamble, fmt.sync, (), "none")
        self.decodes += 1
        span = self._hyp_step(t)
        abort = self.max_header_errors + self.header_abort_slack
        cfg = t.cfg
        if self.carrier_chan is not None and ls.reference == "none" and cfg.detector != "noncoherent":
            cfg = replace(cfg, detector="noncoherent")    # no phase reference: per-bit energies
        res = decode_packet(ls, cfg, fmt, c0 - a, t.key, self.sample_of, invert=invert_first, eps0=eps0,
                            eps_span=span, abort_header_errors=abort)
        if self.try_inverted and not res.crc_ok:
            res2 = decode_packet(ls, cfg, fmt, c0 - a, t.key, self.sample_of, invert=not invert_first,
                                 eps0=eps0, eps_span=span, abort_header_errors=abort)
            if res2.crc_ok or res2.header_errors < res.header_errors:
                res = res2
        res.reference, res.reference_snr_db = ls.reference, ls.reference_snr_db
        return res

    @staticmethod
    def _hyps(cfg: FskConfig, nh: int) -> np.ndarray:
        """Clock-error hypotheses of the detector: header slips <= ~0.3 bit between neighbours."""
        tol = cfg.clock_tolerance
        nhyp = max(1, int(math.ceil(2 * tol * nh / 0.3)) + 1)
        return np.linspace(-tol, tol, nhyp) if nhyp > 1 else np.array([0.0])

    detect_subhyps = 2          # detector eps grid: this many sub-hypotheses per :meth:`_hyps` step

    @classmethod
    def _det_hyps(cls, cfg: FskConfig, nh: int) -> np.ndarray:
        """The detector's clock-error grid: :meth:`_hyps` refined ``detect_subhyps`` times,
        so the largest line's residual offset over one bit is <= F_max step / (2 n) / bit_rate
        cycles (~0.16 cycle for fsk-v1)."""
        h = cls._hyps(cfg, nh)
        n = cls.detect_subhyps
        if len(h) < 2 or n <= 1:
            return h
        st = float(h[1] - h[0]) / n
        return np.arange(-(len(h) - 1) * n // 2, (len(h) - 1) * n // 2 + 1) * st

    def _det_ramp(self, key: tuple, off: np.ndarray, r: int, g: int) -> np.ndarray:
        """exp(-j 2 pi off r m / fc) for block m < g (rows) and each offset (columns),
        complex64, cached under ``key`` (tag, line, r): a line's offsets are fixed, since the
        bank moves all channels and the carrier together."""
        c = self._ramps.get(key)
        if c is None or len(c) < g:
            n = max(g, 4096)
            c = np.exp(-2j * np.pi * np.outer(np.arange(n) * r, off) / self.fc).astype(np.complex64)
            if len(self._ramps) > 32:
                self._ramps.clear()
            self._ramps[key] = c
        return c[:g]

    def _hyp_step(self, t: _TagState) -> float:
        h = self._hyps(t.cfg, len(t.fmt.header))
        return 1.5 * float(h[1] - h[0]) if len(h) > 1 else t.cfg.clock_tolerance   # a neighbour's lobe too

    def _header_ok(self, t: _TagState, c0: int, H: int, margin: int, end: int, eps0: float = 0.0) -> bool:
        """Does a genuine header start at channel index ``c0``? (few header-bit errors)"""
        if c0 - margin < t.buf0:
            return False
        res = self._decode_at(t, c0, H, margin, end, header_only=True, eps0=eps0)
        ok = res is not None and res.header_errors <= self.max_header_errors
        if not ok:
            t.rejected.add(c0)
        return ok

    def _own_pred(self, t: _TagState, res: PacketResult, cand, pos: np.ndarray) -> np.ndarray:
        """Detector statistic (noise sigmas) that packet ``res``'s own bits alone make at
        header starts ``pos`` (channel samples), by running the detector on a model: the
        tone-energy difference is ~ +-1 per bit (``res``'s tone sequence, 0 outside the
        packet), smoothed over a bit (linear between bit centres); it is correlated with every
        clock hypothesis' header template and the best taken (sign-free with
        ``try_inverted``), scaled so the packet's own peak is ``cand``'s sigma."""
        cfg = t.cfg
        h = np.asarray(t.fmt.header, dtype=np.float64) * 2 - 1
        nh = len(h)
        s = (np.asarray(res.bits, dtype=np.int64) ^ int(res.inverted)) * 2.0 - 1.0
        T = self.fc / cfg.bit_rate / (1 + res.clock_error)
        tk = res.chan_start + (np.arange(-1, len(s) + 1) + 0.5) * T
        sk = np.concatenate([[0.0], s, [0.0]])
        nb = self.fc / cfg.bit_rate
        hyps = self._det_hyps(cfg, nh)
        off = (np.arange(nh)[None, :] + 0.5) * nb / (1 + hyps[:, None])      # (n_hyp, nh) channel samples

        def corr(q: np.ndarray) -> np.ndarray:
            v = np.interp(q[:, None, None] + off[None], tk, sk, left=0.0, right=0.0)   # (n_q, n_hyp, nh)
            c = v @ h
            return np.max(np.abs(c) if self.try_inverted else c, axis=1)

        own = float(np.max(corr(res.chan_start + np.linspace(-0.5, 0.5, 11) * nb / 4)))
        # below zero the measured statistic is noise (and the other hypotheses), not the model
        return np.maximum(corr(np.asarray(pos, dtype=np.float64)), 0.0) * (cand[1] / max(own, 1e-9))

    def _self_limit(self, t: _TagState, cand) -> float:
        """Excess (noise sigmas) over the own-bits model that marks a second header inside a
        packet detected at ``cand[1]`` sigmas: at least the threshold, ``self_margin`` of the
        peak, and ``self_sqrt sqrt(peak)`` -- the packet's signal x noise cross terms make the
        statistic inside a packet fluctuate by ~ sqrt(peak) / 2.4 sigmas (per-bit coherent
        energies), and a packet holds hundreds of positions."""
        return max(t.cfg.threshold, self.self_margin * cand[1], self.self_sqrt * math.sqrt(max(cand[1], 0.0)))

    def _self_explained(self, t: _TagState, res: PacketResult, cand, other) -> bool:
        """Is the detector peak ``other`` (start, sigma, eps, inverted) inside the decoded
        packet ``res`` (detected as ``cand``) explained by ``res``'s own bits
        (:meth:`_own_pred`)? It is when what remains is below :meth:`_self_limit` (noise
        sigmas): a real second header adds its own full-strength peak."""
        pred = float(self._own_pred(t, res, cand, np.array([other[0]]))[0])
        return other[1] - pred < self._self_limit(t, cand)

    def _unexplained_peak(self, t: _TagState, res: PacketResult, cand, W: int, P: int) -> bool:
        """Does the stored detector statistic within a packet length after ``res``'s start
        (outside its own peak, ``W < pos - start < P``; earlier packets overlapping it are
        the decoded ones, checked apart, and their bits would not be modelled here) exceed what ``res``'s own bits explain by
        :meth:`_self_limit` or more? (A second header that peak picking hid under a partial
        match of the stronger packet's bits.)"""
        c0 = cand[0]
        ps, zs = [], []
        for st, step, z in t.zs:
            pos = st + step * np.arange(len(z))
            m = (pos - c0 > W) & (pos - c0 < P)
            if m.any():
                ps.append(pos[m])
                zs.append(z[m])
        if not ps:
            return False
        pos, z = np.concatenate(ps), np.concatenate(zs)
        lim = self._self_limit(t, cand)
        m = z >= lim          # the model is >= 0: only these positions can exceed it by lim
        if not m.any():
            return False
        pred = self._own_pred(t, res, cand, pos[m])
        return bool(np.max(z[m] - pred) >= lim)

    def process(self, x: np.ndarray) -> List[PacketResult]:
        y = self.chan.process(x)
        return self._consume(y, final=False)

    def flush(self) -> List[PacketResult]:
        y = self.chan.flush()
        return self._consume(y, final=True)

    def reset(self) -> None:
        self.chan.reset()
        self.n_out = 0
        self._bin_hist = [(0, int(self.chan.bins[self.carrier_chan]))] if self.carrier_chan is not None else []
        for t in self.tags:
            self._reset_buf(t)
            t.buf0 = t.det_next = 0
            t.pending, t.done, t.noise_hist, t.verified, t.rejected, t.zs = [], [], [], set(), set(), []

    def _consume(self, y: np.ndarray, final: bool) -> List[PacketResult]:
        n = y.shape[1]
        self.n_out += n
        out = []
        if self.carrier_chan is not None and n > 1:
            self._follow_carrier(y[self.carrier_chan])
        for t in self.tags:
            t.hist.append(y[t.rows])
            self._views(t)
            out += self._tag_step(t, final)
        out.sort(key=lambda r: r.sample)
        return out

    def _follow_carrier(self, c: np.ndarray) -> None:
        """Move every channel by whole bins when the carrier has drifted > 0.6 bin from its
        channel's centre (only on a coherent, i.e. present, carrier)."""
        c = c.astype(np.complex128)
        p = np.vdot(c[:-1], c[1:])                 # sum c[m+1] conj(c[m])
        e = float(np.vdot(c[:-1], c[:-1]).real)
        if e <= 0 or abs(p) < 0.5 * e:
            return
        res = float(np.angle(p)) * self.fc / (2 * np.pi)
        bin_hz = self.rate / self.chan.N
        if abs(res) > 0.6 * bin_hz:
            self.chan.shift(int(round(res / bin_hz)))
            # from the next block on, i.e. channel index n_out (the outputs so far are consumed)
            self._bin_hist.append((self.n_out, int(self.chan.bins[self.carrier_chan])))
            keep = max(0, min(t.buf0 for t in self.tags) - 1) if self.tags else self.n_out
            while len(self._bin_hist) > 1 and self._bin_hist[1][0] <= keep:
                self._bin_hist.pop(0)

    def _tag_step(self, t: _TagState, final: bool) -> List[PacketResult]:
        cfg, fmt = t.cfg, t.fmt
        nb = self.fc / cfg.bit_rate
        nh = len(fmt.header)
        tol = cfg.clock_tolerance
        H = int(math.ceil(nh * nb * (1 + tol))) + 2
        P = int(math.ceil(fmt.n_bits * nb * (1 + tol))) + 2
        W = int(round(nh * nb / 2))              # NMS half-window
        margin = int(math.ceil(2 * nb))
        end = t.buf0 + len(t.buf[t.lines[0]])
        results = []
        # ---- detection over [det_next, lim)
        lim = end - H - W if not final else end - H
        cap = self._detect_span(t, nb, H, W)
        while lim > t.det_next and (final or lim - t.det_next >= cap):
            hi = min(lim, t.det_next + cap)
            a = max(t.buf0, t.det_next - W)
            self._detect(t, a, min(end, hi + H + W + int(nb)), t.det_next, hi, nb, H)
            t.det_next = hi
        # ---- decode ready candidates (all candidates overlapping one are detected by then)
        keep = []
        for cand in sorted(t.pending):
            c0 = cand[0]
            ready = final or c0 + P + H + W + margin <= end
            if not ready:
                keep.append(cand)
                continue
            if c0 in t.rejected:
                continue  # its header was checked (as a possible collision) and is not one
            res = self._decode_at(t, c0, P, margin, end, invert_first=cand[3], eps0=cand[2])
            if res is None or res.header_errors > self.max_header_errors:
                continue  # not a packet (a partial match or noise)
            res.detection_sigma = cand[1]
            # a second genuine header within this packet's span (or before, overlapping it)
            if res.crc_ok and self._unexplained_peak(t, res, cand, W, P):
                res.collided = True   # a header-like pattern this packet's own bits do not make
            for other in t.pending:
                if other is cand or not (W < abs(other[0] - c0) < P):
                    continue
                if res.crc_ok and self._self_explained(t, res, cand, other):
                    t.rejected.add(other[0])   # a partial match of this packet's own bits
                    continue
                # a second header as strong as this one's, or one that demodulates cleanly
                strong = other[1] >= self.collision_peak * cand[1]
                if strong or other[0] in t.verified or self._header_ok(t, other[0], H, margin, end, other[2]):
                    t.verified.add(other[0])
                    res.collided = True
            for s0, _ in t.done:   # an already decoded packet overlapping this one
                if W < abs(s0 - c0) < P and (s0 in t.verified or self._header_ok(t, s0, H, margin, end)):
                    t.verified.add(s0)
                    res.collided = True
            res.collided = res.collided or res.interference > self.interference_limit
            t.done.append((c0, c0 + P))
            results.append(res)
        t.done = [d for d in t.done if d[1] + P > end - 4 * P]
        t.verified = {s for s in t.verified if s > end - 8 * P}
        t.rejected = {s for s in t.rejected if s > end - 8 * P}
        t.zs = [z for z in t.zs if z[0] + z[1] * len(z[2]) > end - 8 * P]
        t.pending = keep
        # ---- trim
        lo = t.det_next - W - H - margin
        if t.pending:
            lo = min(lo, min(p[0] for p in t.pending) - margin)
        lo = max(lo - P, t.buf0)  # keep one packet of history for collision checks
        if lo > t.buf0:
            t.hist.drop(lo - t.buf0)
            self._views(t)
            t.buf0 = lo
        return results

    @staticmethod
    def _det_r(nb: float) -> int:
        """Detector grid step (channel samples): ~1/6 bit."""
        return max(1, int(nb // 6))

    def _detect_span(self, t: _TagState, nb: float, H: int, W: int) -> int:
        """Header starts (channel samples) per detection call: at least ``detect_block_bits``
        bit periods, grown to fill the correlation FFT's power-of-two length exactly (so
        every call has the same FFT size and cached templates)."""
        r = self._det_r(nb)
        pmax = int(math.ceil(len(t.fmt.header) * nb * (1 + t.cfg.clock_tolerance) / r)) + 2
        extra = 2 * W + H + int(nb) + 2 * r
        nfft = 1 << int(math.ceil(math.log2((self.detect_block_bits * nb + extra) / r + pmax)))
        return max(int(self.detect_block_bits * nb), (nfft - pmax) * r - extra)

    def _detect(self, t: _TagState, a: int, b: int, lo: int, hi: int, nb: float, H: int) -> None:
        """Find header-correlation peaks with start in [lo, hi) using data [a, b).

        Each fundamental line is first summed over ``r`` channel samples (a boxcar whose
        bandwidth ~ fc / r still passes the clock-error range), its energy taken, the
        tone-energy difference smoothed over one bit and correlated with the header pattern
        on that grid of ``r`` samples (cheap; the correlation peak is a bit wide).
        """
        cfg, fmt = t.cfg, t.fmt
        header = np.asarray(fmt.header, dtype=np.float64) * 2 - 1
        nh = len(header)
        hyps = self._det_hyps(cfg, nh)
        # r-sample blocks: each block's DFT at every hypothesis' line offset (one matrix
        # product), then the blocks of one bit added *coherently* (phase ramp of the offset
        # across blocks): a bit-long matched filter per hypothesis, whose energy is the
        # per-bit noncoherent tone energy (no sub-bit energy combining loss); the fine eps
        # grid keeps the residual offset over one bit <= ~0.16 cycle
        r = self._det_r(nb)
        g = (b - a) // r
        cc = float(self.chan.centres[self.carrier_chan]) if self.carrier_chan is not None else 0.0
        L = max(1, int(round(nb / r)))
        j = np.arange(g)
        grid = j * r
        diff = np.zeros((g + 1, len(hyps)), dtype=np.float32)
        n_r = np.arange(r, dtype=np.float64)
        for l in t.lines:
            if abs(l[1]) != 1:
                continue
            off = cc + l[1] * cfg.tones[l[0]] * (1 + hyps) - float(self.chan.centres[t.chan_idx[l]])
            E = np.exp(-2j * np.pi * np.outer(n_r, off) / self.fc).astype(np.complex64)
            V = t.buf[l][a - t.buf0:a - t.buf0 + g * r].reshape(g, r) @ E           # (g, n_hyp)
            V *= self._det_ramp((t.key, l, r), off, r, g)
            S = _window_sum(V, L)                  # window [i, i + L) blocks -> centred on i + L // 2
            p = S.real ** 2
            p += S.imag ** 2
            if l[0] == 1:
                diff[L // 2:L // 2 + len(p)] += p
            else:
                diff[L // 2:L // 2 + len(p)] -= p
        Dh = np.ascontiguousarray(diff[:g].T) / np.float32(L)
        d = Dh[len(hyps) // 2]

        best = np.full(g, -np.inf)
        best_h = np.zeros(g)
        best_inv = np.zeros(g, dtype=bool)
        pos = np.round((np.arange(nh)[None, :] + 0.5) * nb / (1 + hyps[:, None]) / r).astype(np.int64)
        m = g - int(pos.max()) - 1
        if m > 0:
            # correlation with every hypothesis' sparse template at once, by FFT
            nfft = 1 << int(math.ceil(math.log2(g + pos.max() + 1)))
            TF = t.tmpl_fft.get(nfft)
            if TF is None:
                tmpl = np.zeros((len(hyps), nfft))
                for h in range(len(hyps)):
                    np.add.at(tmpl[h], pos[h], header)
                TF = t.tmpl_fft[nfft] = np.conj(sfft.rfft(tmpl, axis=1)).astype(np.complex64)
            c = sfft.irfft(sfft.rfft(Dh, nfft, axis=1) * TF, nfft, axis=1)[:, :m]
            if self.try_inverted:  # inverted polarity: the pattern appears with the opposite sign
                c = np.concatenate([c, -c])
            k = np.argmax(c, axis=0)
            best[:m] = c[k, np.arange(m)]
            best_h[:m] = hyps[k % len(hyps)]
            best_inv[:m] = k >= len(hyps)
        # robust noise sigma of the correlation from d's spread (median over recent calls)
        d = d.astype(np.float64)
        mad = float(np.median(np.abs(d - np.median(d)))) / 0.6745
        t.noise_hist.append(mad * math.sqrt(nh))
        t.noise_hist = t.noise_hist[-16:]
        sig = float(np.median(t.noise_hist)) + 1e-30
        zsc = best / sig
        W = int(round(nh * nb / 2 / r))
        i0, i1 = -(-(lo - a) // r), -(-(hi - a) // r)
        i0 = max(i0, 0)
        if i1 > i0:   # kept for the collision check of the packets decoded later
            t.zs.append((int(a + i0 * r), r, zsc[i0:i1].copy()))
        cand = np.flatnonzero(zsc[i0:max(i1, i0)] > cfg.threshold) + i0
        if len(cand):   # local maxima over +-W only (vectorized; the loop below sees few)
            zp = np.concatenate([np.full(W, -np.inf), zsc, np.full(W, -np.inf)])
            win = np.lib.stride_tricks.sliding_window_view(zp, 2 * W + 1)
            cand = cand[zsc[cand] >= win[cand].max(axis=1)]
        taken = []
        Pg = int(math.ceil(fmt.n_bits * nb / r))
        for i in cand[np.argsort(-zsc[cand])]:
            s0, e2 = max(0, i - W), min(g, i + W + 1)
            if zsc[i] < np.max(zsc[s0:e2]):
                continue
            if any(abs(i - j) <= W for j in taken):
                continue
            # partial matches of a strong packet's own bits sit well below its header peak;
            # a colliding packet's header is comparable (or caught by the interference metric)
            s0, e2 = max(0, i - Pg), min(g, i + Pg + 1)
            if self.relative_peak > 0 and zsc[i] < self.relative_peak * np.max(zsc[s0:e2]):
                continue
            taken.append(i)
            t.pending.append((int(a + grid[i]), float(zsc[i]), float(best_h[i]), bool(best_inv[i])))
