"""FSK sensor-tag demodulation: channelizer, packet detection, timing/clock recovery, decoding.

Signal model (complex baseband, carrier already shifted to DC, see :mod:`dsp.carrier`)::

    r(t) = a u s(x(t)) + noise,      s = +-1 square wave (dsp/squarewave.py),
    x(t) = x0 + 2 pi integral f_b(t) dt,  f_b = F0 (bit 0) or F1 (bit 1), times (1 + eps)

``u`` is the carrier/channel phase, ``eps`` the tag's clock error (subcarriers and bit
rate scale together: F (1 + eps), bit period T / (1 + eps)). The tag's lines sit at
``k F (1 + eps)`` for odd signed ``k`` (``k = -1`` is the lower sideband).

Receiver (:class:`FskReceiver`):

1. :class:`Channelizer` -- an overlap-save FFT filter bank extracts one narrow channel per
   used line (tone x k) and decimates by ``D`` in the same step (zero-phase: channel sample
   ``m`` is input sample ``m D``); cost ~ one FFT per hop at the input rate.
2. Detection (per tag) -- bit-smoothed tone-energy difference of the fundamental lines of
   both sidebands, correlated with the preamble+sync pattern at a few clock-error
   hypotheses, scaled by a robust noise estimate; peaks above ``threshold`` (sigmas) with
   non-maximum suppression over a header length are candidates.
3. Decoding (:func:`decode_packet`) -- clock error from the line spectra over the header
   mapped onto a common eps axis, then a joint (eps, timing) refinement on the known header
   bits; per-bit correlators on every line with fractional bit edges (interpolated cumulative
   sums); the two sidebands combined coherently with the packet's carrier phase (estimated
   from the products of the two sidebands, sliding over the packet); harmonics added in a
   GLRT over the subcarrier phase; when every tone has an integer number of cycles per bit
   (``fsk-v1``) the subcarrier phase is also tracked (decision-directed, sliding window),
   which makes the detector coherent. CRC check; collision flags.

Indices: channel indices count from the receiver's first input sample (index 0);
:class:`PacketResult.sample` is an input-rate index in the same count. Frequencies in Hz.
"""

import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import scipy.fft as sfft
from scipy.signal import firwin

from .crc import bits_to_int, crc16_ccitt_false, int_to_bits

CRC_KINDS = ("crc16_ccitt_false", "none")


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
        h = firwin(2 * K + 1, (hw + trans / 2.0) / (self.rate / 2.0), window=("kaiser", beta))
        hc = np.zeros(N)
        hc[:K + 1] = h[K:]
        hc[-K:] = h[:K]
        H = np.real(np.fft.fft(hc))
        self.bins = np.array([int(round(c * N / self.rate)) % N for c in centres_hz], dtype=np.int64)
        self.centres = np.array([((b + N // 2) % N - N // 2) * self.rate / N for b in self.bins])
        M = N // D
        q = np.concatenate([np.arange(0, M // 2), np.arange(-M // 2, 0)])
        self._idx = (self.bins[:, None] + q[None, :]) % N          # (C, M)
        self._H = (H[q % N] / D).astype(np.float32)                # same low-pass for every channel
        self._valid = slice(K // D, (K + self.L) // D)
        self.reset()

    @property
    def n_channels(self) -> int:
        return len(self.bins)

    def reset(self) -> None:
        self._buf = np.zeros(self.K, dtype=np.complex64)  # K zeros before input index 0
        self._block = 0          # next block index m: covers input [m L - K, m L - K + N)
        self.n_in = 0

    def process(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.complex64)
        self.n_in += len(x)
        self._buf = np.concatenate([self._buf, x]) if len(self._buf) else x.copy()
        nb = (len(self._buf) - self.N) // self.L + 1 if len(self._buf) >= self.N else 0
        if nb <= 0:
            return np.zeros((self.n_channels, 0), dtype=np.complex64)
        N, L, D = self.N, self.L, self.D
        view = np.lib.stride_tricks.as_strided(self._buf, shape=(nb, N),
                                               strides=(L * self._buf.itemsize, self._buf.itemsize))
        X = sfft.fft(view, axis=1)
        starts = (self._block + np.arange(nb, dtype=np.int64)) * L - self.K   # absolute start s_m
        Y = X[:, self._idx] * self._H[None, None, :]                       # (nb, C, M)
        z = sfft.ifft(Y, axis=2)[:, :, self._valid]                         # (nb, C, L/D)
        ph = np.exp(-2j * np.pi * ((self.bins[None, :] * starts[:, None]) % N) / N).astype(np.complex64)
        z *= ph[:, :, None]
        out = np.ascontiguousarray(z.transpose(1, 0, 2)).reshape(self.n_channels, -1)
        self._block += nb
        self._buf = self._buf[nb * L:].copy()
        return out

    def flush(self) -> np.ndarray:
        """Pad zeros so every input sample's channel outputs (index < ceil(n_in / D)) come out."""
        want = -(-self.n_in // self.D)
        have = self._block * (self.L // self.D)
        if want <= have:
            return np.zeros((self.n_channels, 0), dtype=np.complex64)
        n_in = self.n_in
        pad = np.zeros(self.N + self.L, dtype=np.complex64)
        y = self.process(pad)
        self.n_in = n_in
        return y[:, :want - have]


# --------------------------------------------------------------------------- packet decoding
@dataclass
class LineSet:
    """Channel signals of one tag around one packet: ``data[(tone, k)]`` complex arrays at
    ``fc`` (samples/s), all starting at channel index ``start`` and mixed by ``centres[(tone, k)]``
    Hz referenced to that start (i.e. ``data[l][m] ~ r(start + m) exp(-j 2 pi centre m / fc)``)."""

    data: Dict[Tuple[int, int], np.ndarray]
    centres: Dict[Tuple[int, int], float]
    fc: float
    start: int


@dataclass
class PacketResult:
    """One decoded (or failed) packet.

    ``sample``: input-rate index of the first preamble bit's start; ``chan_start``: the same
    in channel samples (float); ``bits``: hard decisions (whole packet); ``values``/``crc_ok``
    from the :class:`PacketFormat`; ``clock_error``: estimated eps; ``amplitude``: estimated
    tag modulation amplitude ``a`` (full-scale units); ``snr_db``: per-bit SNR of the combined
    fundamental lines (~ Eb/N0 of the fundamentals); ``header_errors``: wrong header bits;
    ``collided``: an overlapping packet on the same pair or a second signal inside this one;
    ``interference``: the collision metric; ``tag_key``: which configured pair.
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


def _bit_sums(cs: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Sums of a signal between fractional ``edges`` (sample units) from its cumulative sum
    ``cs`` (cs[i] = sum of samples < i, length n+1), by linear interpolation; edge ``e`` is a
    time in sample units (sample j sits at time j)."""
    e = np.clip(np.asarray(edges) + 0.5, 0, len(cs) - 1.000001)  # sample j covers [j - 1/2, j + 1/2)
    i = np.floor(e).astype(np.int64)
    f = (e - i).astype(np.float32)
    v = cs[i] * (1 - f) + cs[i + 1] * f
    return v[..., 1:] - v[..., :-1]


class _Demod:
    """Per-line demodulation and bit integration for one packet segment."""

    def __init__(self, ls: LineSet, cfg: FskConfig, lines: Sequence[Tuple[int, int]]):
        self.ls, self.cfg, self.lines = ls, cfg, list(lines)
        self.fc = ls.fc
        self.nb = ls.fc / cfg.bit_rate
        self.m = np.arange(len(next(iter(ls.data.values()))), dtype=np.float64)
        self.m32 = self.m.astype(np.float32)

    def line_freq(self, line, eps) -> float:
        tone, k = line
        return k * self.cfg.tones[tone] * (1 + eps)

    def cumsums(self, eps: float, lines=None) -> Dict[Tuple[int, int], np.ndarray]:
        out = {}
        for l in (self.lines if lines is None else lines):
            d = self.line_freq(l, eps) - self.ls.centres[l]
            ph = np.exp(np.complex64(-2j * np.pi * d / self.fc) * self.m32)
            cs = np.zeros(len(self.m) + 1, dtype=np.complex64)
            np.cumsum(self.ls.data[l] * ph, out=cs[1:])
            out[l] = cs
        return out

    def edges(self, eps: float, tau, nbits: int) -> np.ndarray:
        tau = np.atleast_1d(np.asarray(tau, dtype=np.float64))
        return tau[:, None] + np.arange(nbits + 1)[None, :] * (self.nb / (1 + eps))

    def correlate(self, eps: float, tau, nbits: int, lines=None) -> Dict[Tuple[int, int], np.ndarray]:
        """y[line] of shape (n_tau, nbits): per-bit correlations including the phase factor
        exp(-j 2 pi nu t_i / fc) so that the square wave's line structure holds."""
        lines = self.lines if lines is None else lines
        cs = self.cumsums(eps, lines)
        e = self.edges(eps, tau, nbits)
        out = {}
        for l in lines:
            s = _bit_sums(cs[l], e)
            nu = self.line_freq(l, eps)
            out[l] = s * np.exp(-2j * np.pi * nu / self.fc * e[:, :-1])
        return out


def _available_lines(cfg: FskConfig, centres: Dict[Tuple[int, int], float]) -> List[Tuple[int, int]]:
    return [l for l in centres if abs(l[1]) in cfg.harmonics or abs(l[1]) == 1]


def _header_metric(dm: _Demod, eps: float, taus: np.ndarray, header: np.ndarray) -> np.ndarray:
    y = dm.correlate(eps, taus, len(header), [l for l in dm.lines if abs(l[1]) == 1])
    met = np.zeros(len(taus))
    for (tone, k), v in y.items():
        sel = header == tone
        met += np.sum(np.abs(v[:, sel]) ** 2, axis=1)
    return met


def estimate_clock(dm: _Demod, t0: float, n_header: int) -> float:
    """Clock error eps from the fundamental lines' spectra over the header (common eps axis)."""
    cfg = dm.cfg
    a = max(0, int(t0))
    b = min(len(dm.m), int(t0 + n_header * dm.nb * (1 + cfg.clock_tolerance)) + 1)
    nfft = 1 << int(math.ceil(math.log2(max(8 * (b - a), 64))))
    grid = np.linspace(-cfg.clock_tolerance, cfg.clock_tolerance, int(2 * cfg.clock_tolerance * 2e5) + 1)
    total = np.zeros(len(grid))
    win = np.hanning(b - a).astype(np.float32)
    for l in dm.lines:
        if abs(l[1]) != 1:
            continue
        spec = np.abs(sfft.fft(dm.ls.data[l][a:b] * win, nfft)) ** 2
        d = l[1] * cfg.tones[l[0]] * (1 + grid) - dm.ls.centres[l]
        pos = (d / dm.fc * nfft) % nfft
        i = np.floor(pos).astype(np.int64)
        f = pos - i
        total += spec[i % nfft] * (1 - f) + spec[(i + 1) % nfft] * f
    j = int(np.argmax(total))
    if 0 < j < len(grid) - 1:
        y0, y1, y2 = np.log(total[j - 1:j + 2] + 1e-30)
        den = y0 - 2 * y1 + y2
        off = 0.5 * (y0 - y2) / den if den < 0 else 0.0
        return float(grid[j] + np.clip(off, -1, 1) * (grid[1] - grid[0]))
    return float(grid[j])


def _refine(dm: _Demod, eps: float, tau0: float, header: np.ndarray) -> Tuple[float, float]:
    """Joint (eps, tau) refinement on the known header bits, coarse-to-fine."""
    nb = dm.nb
    taus = tau0 + np.arange(-1.5, 1.5 + 1e-9, 1.0 / 16) * nb
    best = (-1.0, eps, tau0)
    for e in eps + np.array([-1.5e-3, 0.0, 1.5e-3]):
        met = _header_metric(dm, e, taus, header)
        j = int(np.argmax(met))
        if met[j] > best[0]:
            best = (met[j], e, taus[j])
    _, eps, tau = best
    for step_e, step_t in ((4e-4, 1 / 32), (1e-4, 1 / 128)):
        es = eps + np.arange(-2, 3) * step_e
        ts = tau + np.arange(-4, 5) * step_t * nb
        for e in es:
            met = _header_metric(dm, e, ts, header)
            j = int(np.argmax(met))
            if met[j] > best[0]:
                best = (met[j], e, ts[j])
        _, eps, tau = best
    return float(eps), float(tau)


def _sideband_combine(y, tones_k, u2_w: np.ndarray):
    """z[(tone, k>0)] = j (y_+k conj(u) + conj(y_-k) u) with u = sqrt(u2) per bit."""
    u = np.exp(0.5j * np.angle(u2_w))
    z = {}
    for tone, k in tones_k:
        yp, ym = y.get((tone, k)), y.get((tone, -k))
        if yp is not None and ym is not None:
            z[(tone, k)] = 1j * (yp * np.conj(u) + np.conj(ym) * u)
        elif yp is not None:
            z[(tone, k)] = 1j * yp * np.conj(u) * 2 ** 0.5
        elif ym is not None:
            z[(tone, k)] = 1j * np.conj(ym) * u * 2 ** 0.5
    return z


def _sliding(v: np.ndarray, w: int, exclude_self: bool = False) -> np.ndarray:
    """Sum of ``v`` over a window of +-w elements (clipped at the ends)."""
    cs = np.concatenate([[0], np.cumsum(v)])
    n = len(v)
    i = np.arange(n)
    lo, hi = np.clip(i - w, 0, n), np.clip(i + w + 1, 0, n)
    s = cs[hi] - cs[lo]
    return s - v if exclude_self else s


def demodulate_bits(y, cfg: FskConfig, nbits: int, known: np.ndarray, coherent: bool,
                    window_bits: int = 8, iterations: int = 2):
    """Hard bits and per-tone metrics from per-bit line correlations ``y[(tone, k)]`` (1-D).

    ``known``: header bits (decisions fixed there). Returns (bits, M (2, nbits), u2 (nbits,)).
    """
    ks = sorted({abs(k) for (_, k) in y})
    tones_k = [(t, k) for t in (0, 1) for k in ks]
    nh = len(known)
    # initial decisions: noncoherent fundamental energies
    E = np.zeros((2, nbits))
    for (t, k), v in y.items():
        if abs(k) == 1:
            E[t] += np.abs(v) ** 2
    bits = (E[1] > E[0]).astype(np.uint8)
    bits[:nh] = known
    M = E
    grid = np.exp(-1j * np.linspace(0, 2 * np.pi, 32, endpoint=False))
    cyc = cfg.cycles_per_bit()
    rot = np.array([2 * np.pi * (c - math.floor(c)) for c in cyc])
    for _ in range(iterations + 1):
        # carrier phase from sideband products of the decided tone
        prod = np.zeros(nbits, dtype=np.complex128)
        for k in ks:
            for t in (0, 1):
                yp, ym = y.get((t, k)), y.get((t, -k))
                if yp is not None and ym is not None:
                    prod += np.where(bits == t, yp * ym, 0) * (k * k)
        u2 = _sliding(prod, max(window_bits * 2, 16))
        z = _sideband_combine(y, tones_k, u2)
        if coherent:
            # subcarrier phase at each bit start, from the decisions (0 for integer cycles per bit)
            xacc = np.concatenate([[0.0], np.cumsum(rot[bits])[:-1]])
            der = np.exp(-1j * xacc)
            M = np.zeros((2, nbits))
            ref = {}
            for t in (0, 1):
                z1 = z.get((t, 1))
                if z1 is None:
                    continue
                zz = z1 * der
                ref[t] = _sliding(np.where(bits == t, zz, 0), window_bits, exclude_self=True)
            for t in (0, 1):
                if t not in ref:
                    continue
                r = ref[t]
                rn = np.exp(-1j * np.angle(r))
                acc = np.zeros(nbits)
                for k in ks:
                    zk = z.get((t, k))
                    if zk is not None:
                        acc += np.real(zk * (der ** k) * rn ** k) / k
                M[t] = acc
        else:
            M = np.zeros((2, nbits))
            for t in (0, 1):
                acc = np.zeros((nbits, len(grid)), dtype=np.complex128)
                for k in ks:
                    zk = z.get((t, k))
                    if zk is not None:
                        acc += (zk[:, None] * grid[None, :] ** k) / k
                M[t] = np.max(np.real(acc), axis=1)
        new = (M[1] > M[0]).astype(np.uint8)
        new[:nh] = known
        if np.array_equal(new, bits) and _ > 0:
            break
        bits = new
    return bits, M, u2


def decode_packet(ls: LineSet, cfg: FskConfig, fmt: PacketFormat, t0: float, tag_key: int = 0,
                  sample_of=None, invert: bool = False) -> PacketResult:
    """Decode one packet whose header starts near channel offset ``t0`` (samples into ``ls``).

    ``sample_of(chan_index_float) -> int`` maps an absolute channel index to the input-rate
    sample index (default: the channel index itself). ``invert`` swaps the meaning of F0/F1.
    """
    header = np.asarray(fmt.header, dtype=np.uint8)
    nbits = fmt.n_bits
    lines = _available_lines(cfg, ls.centres)
    dm = _Demod(ls, cfg, lines)
    hdr = header if not invert else 1 - header
    eps = estimate_clock(dm, t0, len(header))
    # refine on the header region only (cheaper): a demodulator over that slice
    h_end = int(min(len(dm.m), t0 + (len(header) + 3) * dm.nb * (1 + cfg.clock_tolerance)))
    ls_h = LineSet({l: v[:h_end] for l, v in ls.data.items()}, ls.centres, ls.fc, ls.start)
    eps, tau = _refine(_Demod(ls_h, cfg, lines), eps, t0, hdr)
    y2 = dm.correlate(eps, [tau], nbits)
    y = {l: v[0] for l, v in y2.items()}
    coherent = cfg.coherent()
    bits, M, u2 = demodulate_bits(y, cfg, nbits, hdr, coherent)
    hard = bits if not invert else 1 - bits
    # header errors (from the metrics, not forced decisions)
    raw = (M[1] > M[0]).astype(np.uint8)
    herr = int(np.sum(raw[:len(header)] != hdr))
    values, crc_ok = fmt.decode(hard)
    # amplitude / SNR from the fundamental lines
    E_act, E_oth = [], []
    for (t, k), v in y.items():
        if abs(k) != 1:
            continue
        p = np.abs(v) ** 2
        E_act.append(np.where(bits == t, p, np.nan))
        E_oth.append(np.where(bits != t, p, np.nan))
    E_act = np.array(E_act)
    E_oth = np.array(E_oth)
    n_lines = E_act.shape[0]
    noise_line = float(np.nanmedian(E_oth)) / math.log(2) if n_lines else float("nan")  # exp. median -> mean
    sig_bits = np.nansum(E_act, axis=0) - n_lines * noise_line       # per bit, all fundamental lines
    s_mean = float(np.mean(sig_bits))
    snr = 10 * math.log10(max(s_mean, 1e-30) / max(noise_line, 1e-30))
    nb_bit = dm.nb / (1 + eps)
    per_tone = max(n_lines // 2, 1)
    g = math.sqrt(max(s_mean, 0.0) / per_tone) / nb_bit                   # per-line amplitude
    amp = g / (2 / math.pi)
    # collision metric: second-signal energy in the inactive tone, robust over 16-bit windows
    E0 = np.nansum(np.where(np.isnan(E_act), 0, E_act), axis=0)
    Eo = np.nansum(np.where(np.isnan(E_oth), 0, E_oth), axis=0) - n_lines * noise_line
    w = 16
    num = _sliding(np.maximum(Eo, 0), w // 2)
    den = _sliding(E0, w // 2) + 1e-30
    interference = float(np.max(num / den))
    chan_start = ls.start + tau
    smp = sample_of(chan_start) if sample_of is not None else int(round(chan_start))
    return PacketResult(tag_key, smp, chan_start, hard, values, crc_ok, eps, amp, snr, herr,
                        interference=interference, coherent=coherent, inverted=invert)


# --------------------------------------------------------------------------- streaming receiver
@dataclass
class _TagState:
    key: int
    cfg: FskConfig
    fmt: PacketFormat
    lines: List[Tuple[int, int]]
    chan_idx: Dict[Tuple[int, int], int]
    buf: Dict[Tuple[int, int], np.ndarray] = field(default_factory=dict)
    buf0: int = 0
    det_next: int = 0
    pending: List[Tuple[int, float, float, bool]] = field(default_factory=list)  # (chan index, sigma, eps_h, inverted)
    done: List[Tuple[int, int]] = field(default_factory=list)             # decoded spans
    verified: set = field(default_factory=set)                            # starts with a good header
    noise_hist: List[float] = field(default_factory=list)


class FskReceiver:
    """Streaming multi-tag FSK receiver on carrier-free complex baseband (carrier at DC).

    ``tags``: sequence of (FskConfig, PacketFormat), one per subcarrier pair (FDMA); the
    position in the sequence is the ``tag_key`` of the results. ``rate``: input samples/s.
    ``process(x)`` consumes the next samples (index continues from the previous call) and
    returns the :class:`PacketResult` s completed so far, each decoded exactly once with its
    absolute input index; ``flush()`` at end of stream. Lines are used when they fit within
    ``0.45 rate`` of DC; ``invert`` decodes F0/F1 swapped as well (real-data polarity).
    """

    max_header_errors = 3       # a candidate with more wrong header bits is not a packet
    interference_limit = 0.35   # second-signal energy / packet energy that flags a collision
    collision_peak = 0.6        # a second header this strong (relative) inside a packet marks a collision
    relative_peak = 0.5         # candidates below this fraction of a stronger peak within a packet are dropped

    def __init__(self, rate: float, tags: Sequence[Tuple[FskConfig, PacketFormat]], try_inverted: bool = False):
        self.rate = float(rate)
        self.try_inverted = try_inverted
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
                        if abs(c) + w <= 0.45 * self.rate or h == 1:
                            lines.append((tone, s * h))
                            hw = max(hw, w)
            specs.append((key, cfg, fmt, lines))
        self._specs = specs
        flat = []
        for key, cfg, fmt, lines in specs:
            for (tone, k) in lines:
                flat.append((key, tone, k, k * cfg.tones[tone]))
        self.chan = Channelizer(self.rate, [c for *_, c in flat], hw)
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
            self.tags.append(_TagState(key, cfg, fmt, list(idx), idx))
        for t in self.tags:
            t.buf = {l: np.zeros(0, dtype=np.complex64) for l in t.lines}
        self.n_out = 0  # channel samples produced so far

    # -- helpers
    def sample_of(self, chan_index: float) -> int:
        return int(round(chan_index * self.D))

    def _lineset(self, t: _TagState, a: int, b: int) -> LineSet:
        """Channel data [a, b) (absolute channel indices) re-referenced to start a."""
        data, centres = {}, {}
        for l in t.lines:
            ci = t.chan_idx[l]
            seg = t.buf[l][a - t.buf0:b - t.buf0]
            # mixing phase referenced to channel index 0 -> re-reference to a
            ph = 2 * np.pi * ((int(self.chan.bins[ci]) * self.D * a) % self.chan.N) / self.chan.N
            data[l] = (seg * np.complex64(np.exp(1j * ph))).astype(np.complex64)
            centres[l] = float(self.chan.centres[ci])
        return LineSet(data, centres, self.fc, a)

    def _decode_at(self, t: _TagState, c0: int, P: int, margin: int, end: int,
                   header_only: bool = False, invert_first: bool = False) -> Optional[PacketResult]:
        a = max(t.buf0, c0 - margin)
        b = min(end, c0 + P + margin)
        if b - a < P // 2 and not header_only:
            return None
        ls = self._lineset(t, a, b)
        fmt = t.fmt
        if header_only:
            fmt = PacketFormat(fmt.preamble, fmt.sync, (), "none")
        self.decodes += 1
        res = decode_packet(ls, t.cfg, fmt, c0 - a, t.key, self.sample_of, invert=invert_first)
        if self.try_inverted and not res.crc_ok:
            res2 = decode_packet(ls, t.cfg, fmt, c0 - a, t.key, self.sample_of, invert=not invert_first)
            if res2.crc_ok or res2.header_errors < res.header_errors:
                res = res2
        return res

    def _header_ok(self, t: _TagState, c0: int, H: int, margin: int, end: int) -> bool:
        """Does a genuine header start at channel index ``c0``? (few header-bit errors)"""
        if c0 - margin < t.buf0:
            return False
        res = self._decode_at(t, c0, H, margin, end, header_only=True)
        return res is not None and res.header_errors <= self.max_header_errors

    def process(self, x: np.ndarray) -> List[PacketResult]:
        y = self.chan.process(x)
        return self._consume(y, final=False)

    def flush(self) -> List[PacketResult]:
        y = self.chan.flush()
        return self._consume(y, final=True)

    def reset(self) -> None:
        self.chan.reset()
        self.n_out = 0
        for t in self.tags:
            t.buf = {l: np.zeros(0, dtype=np.complex64) for l in t.lines}
            t.buf0 = t.det_next = 0
            t.pending, t.done, t.noise_hist, t.verified = [], [], [], set()

    def _consume(self, y: np.ndarray, final: bool) -> List[PacketResult]:
        n = y.shape[1]
        self.n_out += n
        out = []
        for t in self.tags:
            for l in t.lines:
                t.buf[l] = np.concatenate([t.buf[l], y[t.chan_idx[l]]])
            out += self._tag_step(t, final)
        out.sort(key=lambda r: r.sample)
        return out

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
        if lim > t.det_next:
            a = max(t.buf0, t.det_next - W)
            self._detect(t, a, end, t.det_next, lim, nb, H)
            t.det_next = lim
        # ---- decode ready candidates (all candidates overlapping one are detected by then)
        keep = []
        for cand in sorted(t.pending):
            c0 = cand[0]
            ready = final or c0 + P + H + W + margin <= end
            if not ready:
                keep.append(cand)
                continue
            res = self._decode_at(t, c0, P, margin, end, invert_first=cand[3])
            if res is None or res.header_errors > self.max_header_errors:
                continue  # not a packet (a partial match or noise)
            res.detection_sigma = cand[1]
            # a second genuine header within this packet's span (or before, overlapping it)
            for other in t.pending + [(s0, 0.0, 0.0, False) for s0, _ in t.done]:
                if other is cand or not (W < abs(other[0] - c0) < P):
                    continue
                # a second header as strong as this one's, or one that demodulates cleanly
                strong = other[1] >= self.collision_peak * cand[1]
                if strong or other[0] in t.verified or self._header_ok(t, other[0], H, margin, end):
                    t.verified.add(other[0])
                    res.collided = True
            res.collided = res.collided or res.interference > self.interference_limit
            t.done.append((c0, c0 + P))
            results.append(res)
        t.done = [d for d in t.done if d[1] + P > end - 4 * P]
        t.pending = keep
        # ---- trim
        lo = t.det_next - W - H - margin
        if t.pending:
            lo = min(lo, min(p[0] for p in t.pending) - margin)
        lo = max(lo - P, t.buf0)  # keep one packet of history for collision checks
        if lo > t.buf0:
            for l in t.lines:
                t.buf[l] = t.buf[l][lo - t.buf0:]
            t.buf0 = lo
        return results

    def _detect(self, t: _TagState, a: int, b: int, lo: int, hi: int, nb: float, H: int) -> None:
        """Find header-correlation peaks with start in [lo, hi) using data [a, b).

        Each fundamental line is first summed over ``r`` channel samples (a boxcar whose
        bandwidth ~ fc / r still passes the clock-error range), its energy taken, the
        tone-energy difference smoothed over one bit and correlated with the header pattern
        on that grid of ``r`` samples (cheap; the correlation peak is a bit wide).
        """
        cfg, fmt = t.cfg, t.fmt
        # complex boxcar of r samples first: detection bandwidth ~ fc / r instead of fc
        need = 3.3 * (cfg.clock_tolerance * max(cfg.tones) + cfg.bit_rate)
        r = max(1, min(int(self.fc // need), int(nb // 4)))
        g = (b - a) // r
        diff = np.zeros(g)
        for l in t.lines:
            if abs(l[1]) == 1:
                v = t.buf[l][a - t.buf0:a - t.buf0 + g * r]
                v = v.reshape(g, r).sum(axis=1) if r > 1 else v
                p = v.real.astype(np.float64) ** 2 + v.imag.astype(np.float64) ** 2
                diff += p if l[0] == 1 else -p
        L = max(1, int(round(nb / r)))
        cs = np.concatenate([[0.0], np.cumsum(diff)])
        n = b - a
        grid = np.arange(g) * r
        j = np.arange(g)
        d = (cs[np.clip(j - L // 2 + L, 0, g)] - cs[np.clip(j - L // 2, 0, g)]) / L
        header = np.asarray(fmt.header, dtype=np.float64) * 2 - 1
        nh = len(header)
        tol = cfg.clock_tolerance
        nhyp = max(1, int(math.ceil(2 * tol * nh / 0.3)) + 1)
        hyps = np.linspace(-tol, tol, nhyp) if nhyp > 1 else np.array([0.0])

        best = np.full(g, -np.inf)
        best_h = np.zeros(g)
        best_inv = np.zeros(g, dtype=bool)
        pos = np.round((np.arange(nh)[None, :] + 0.5) * nb / (1 + hyps[:, None]) / r).astype(np.int64)
        m = g - int(pos.max()) - 1
        if m > 0:
            # correlation with every hypothesis' sparse template at once, by FFT
            nfft = 1 << int(math.ceil(math.log2(g + pos.max() + 1)))
            tmpl = np.zeros((len(hyps), nfft))
            for h in range(len(hyps)):
                np.add.at(tmpl[h], pos[h], header)
            c = sfft.irfft(sfft.rfft(d, nfft)[None, :] * np.conj(sfft.rfft(tmpl, axis=1)), nfft, axis=1)[:, :m]
            if self.try_inverted:  # inverted polarity: the pattern appears with the opposite sign
                c = np.concatenate([c, -c])
            k = np.argmax(c, axis=0)
            best[:m] = c[k, np.arange(m)]
            best_h[:m] = hyps[k % len(hyps)]
            best_inv[:m] = k >= len(hyps)
        # robust noise sigma of the correlation from d's spread (median over recent calls)
        mad = float(np.median(np.abs(d - np.median(d)))) / 0.6745
        t.noise_hist.append(mad * math.sqrt(nh))
        t.noise_hist = t.noise_hist[-16:]
        sig = float(np.median(t.noise_hist)) + 1e-30
        zsc = best / sig
        W = int(round(nh * nb / 2 / r))
        i0, i1 = -(-(lo - a) // r), -(-(hi - a) // r)
        i0 = max(i0, 0)
        cand = np.flatnonzero(zsc[i0:max(i1, i0)] > cfg.threshold) + i0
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
            if zsc[i] < self.relative_peak * np.max(zsc[s0:e2]):
                continue
            taken.append(i)
            t.pending.append((int(a + grid[i]), float(zsc[i]), float(best_h[i]), bool(best_inv[i])))
