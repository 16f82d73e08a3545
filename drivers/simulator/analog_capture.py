"""Simulated captures of frequency-coded (analog, 555-timer) backscatter sensor tags.

Signal model (complex baseband, rate ``rate`` samples/s, time ``t = n / rate`` from sample 0)::

    y = exp(j psi(t)) * (A_c + sum_i b_i exp(j theta_i) s_i(t)) + noise
    s_i(t) = square wave (+-1, 50 % duty) of phase phi_i(t) = 2 pi int F_i(t) dt + jitter_i(t)
    F_i(t) = 1 / (2 ln2 R2 (Cp + Ceff(Csens_i(t))))    (dsp.capacitance)

* ``s_i`` is synthesised band-limited: the complex components ``+-k F`` (odd ``k``) of the
  square wave whose offset from the SDR centre stays below 0.45 ``rate`` (what a receiver's
  anti-alias filter passes); fundamental line amplitude ``2 b / pi``, k-th ``2 b / (pi k)``.
* ``Csens_i(t)`` ramps linearly from ``csens_pf`` to ``csens_end_pf`` over the capture (slow
  sensor change); ``jitter_i`` is Wiener phase noise of the tag's clock (``jitter_hz``
  linewidth), multiplied by ``k`` on the k-th harmonic since it is a phase of ``phi_i``.
* Monostatic: ``psi = 0`` (carrier at DC, amplitude ``A_c``); bistatic: ``psi`` is the
  emitter's offset ``cfo_hz + drift_hz_per_s * t`` (phase-continuous) plus optional Wiener
  phase noise of ``carrier_linewidth_hz``.
* Levels: ``line_dbfs`` is the power of ONE fundamental sideband (|2 b / pi|^2) in dBFS
  (full-scale complex tone = 0 dBFS), ``carrier_dbfs`` the carrier's, ``noise_dbfs`` the
  complex noise power per sample.

Generation runs in blocks with carried phase, so memory is bounded by the block size.
"""

from dataclasses import asdict, dataclass, field
from typing import Any, Dict, Iterator, List, Optional, Sequence

import numpy as np

from dsp.capacitance import frequency_from_sensor

from .channel import wiener_phase_noise


@dataclass
class AnalogTagSim:
    """One simulated 555 tag (units in field names; ``csens_end_pf`` None = constant)."""

    tag_id: str
    csens_pf: float
    csens_end_pf: Optional[float] = None
    r2_ohm: float = 100e3
    cp_pf: float = 47.0
    cs_pf: float = 150.0
    line_dbfs: float = -60.0
    phase_rad: float = 0.0
    jitter_hz: float = 0.0

    def csens_at(self, t_s: np.ndarray, duration_s: float) -> np.ndarray:
        end = self.csens_pf if self.csens_end_pf is None else self.csens_end_pf
        frac = np.clip(t_s / duration_s, 0.0, 1.0) if duration_s > 0 else 0.0
        return self.csens_pf + (end - self.csens_pf) * frac

    def frequency_at(self, t_s: np.ndarray, duration_s: float) -> np.ndarray:
        c = self.csens_at(t_s, duration_s)
        return frequency_from_sensor(c * 1e-12, self.r2_ohm, self.cp_pf * 1e-12, self.cs_pf * 1e-12)


@dataclass
class AnalogScene:
    """A capture: tags, geometry, levels, length. ``cfo_hz``/``drift_hz_per_s`` only bistatic."""

    tags: List[AnalogTagSim]
    rate: float = 1e6
    duration_s: float = 2.0
    geometry: str = "monostatic"
    cfo_hz: float = 0.0
    drift_hz_per_s: float = 0.0
    carrier_dbfs: float = -6.0
    carrier_linewidth_hz: float = 0.0
    noise_dbfs: float = -40.0
    carrier: bool = True
    seed: int = 1
    window_s: float = 0.5

    @property
    def n_samples(self) -> int:
        return int(round(self.duration_s * self.rate))


def _db_amp(db: float) -> float:
    return float(10.0 ** (db / 20.0))


def generate(scene: AnalogScene, block: int = 1 << 18) -> Iterator[np.ndarray]:
    """Yield complex64 blocks of the capture in order (phase-continuous across blocks)."""
    if scene.geometry not in ("monostatic", "bistatic"):
        raise ValueError("geometry must be 'monostatic' or 'bistatic'")
    rng = np.random.default_rng(scene.seed)
    rate, n_total, dur = float(scene.rate), scene.n_samples, scene.duration_s
    bistatic = scene.geometry == "bistatic"
    cfo = scene.cfo_hz if bistatic else 0.0
    drift = scene.drift_hz_per_s if bistatic else 0.0
    a_c = _db_amp(scene.carrier_dbfs) if scene.carrier else 0.0
    sigma = _db_amp(scene.noise_dbfs)
    phi0 = [float(rng.uniform(0, 2 * np.pi)) for _ in scene.tags]
    jit0 = [0.0 for _ in scene.tags]
    cph0 = float(rng.uniform(0, 2 * np.pi)) if bistatic else 0.0
    cpn0 = 0.0
    for start in range(0, n_total, block):
        n = min(block, n_total - start)
        t = (start + np.arange(n, dtype=np.float64)) / rate
        acc = np.full(n, a_c, dtype=np.complex128)
        for i, tag in enumerate(scene.tags):
            f = tag.frequency_at(t, dur)
            ph = phi0[i] + 2 * np.pi * np.cumsum(f) / rate
            phi0[i] = float(ph[-1])
            if tag.jitter_hz > 0:
                j = wiener_phase_noise(n, rate, tag.jitter_hz, rng, jit0[i])
                jit0[i] = float(j[-1])
                ph = ph + j
            b = _db_amp(tag.line_dbfs) * np.pi / 2 * np.exp(1j * tag.phase_rad)
            fmax = float(np.max(f))
            kmax = int(0.45 * rate / max(fmax, 1.0)) + 2
            for k in range(1, kmax + 1, 2):
                amp = b * 2.0 / (np.pi * k)           # sin(k phi) = (e^{jk phi} - e^{-jk phi}) / 2j
                for sgn in (1, -1):
                    if abs(cfo + sgn * k * fmax) < 0.45 * rate and abs(cfo + sgn * k * float(np.min(f))) < 0.45 * rate:
                        acc += (sgn * amp / 1j) * np.exp(1j * sgn * k * ph)
        if bistatic or scene.carrier_linewidth_hz > 0:
            psi = cph0 + 2 * np.pi * (cfo * t + 0.5 * drift * t * t)
            if scene.carrier_linewidth_hz > 0:
                pn = wiener_phase_noise(n, rate, scene.carrier_linewidth_hz, rng, cpn0)
                cpn0 = float(pn[-1])
                psi = psi + pn
            acc *= np.exp(1j * psi)
        noise = rng.standard_normal(2 * n).view(np.complex128) * (sigma / np.sqrt(2.0))
        yield (acc + noise).astype(np.complex64)


def truth(scene: AnalogScene) -> Dict[str, Any]:
    """Ground truth: scene parameters and, per tag and estimate window (``window_s``), the mean
    frequency (Hz, without clock jitter) and mean sensor capacitance (pF) over the window."""
    rate, n_total, dur = float(scene.rate), scene.n_samples, scene.duration_s
    w = int(round(scene.window_s * rate))
    tags = []
    for tag in scene.tags:
        wins = []
        for s in range(0, n_total - w + 1, w):
            tt = (s + np.linspace(0, w - 1, 513)) / rate
            wins.append({"sample": s, "time_s": s / rate,
                         "frequency_hz": float(np.mean(tag.frequency_at(tt, dur))),
                         "capacitance_pf": float(np.mean(tag.csens_at(tt, dur)))})
        d = asdict(tag)
        d["windows"] = wins
        tags.append(d)
    scene_d = {k: v for k, v in asdict(scene).items() if k != "tags"}
    return {"kind": "analog", "scene": scene_d, "tags": tags,
            "cfo_hz": scene.cfo_hz if scene.geometry == "bistatic" else 0.0}


def band_plan(n_tags: int, first_center_hz: float = 60000.0, spacing_hz: float = 2500.0) -> List[float]:
    """Band centres for ``n_tags`` adjacent 1.5 kHz + 1 kHz guard bands (2.5 kHz apart)."""
    return [first_center_hz + i * spacing_hz for i in range(n_tags)]


def r2_for_center(center_hz: float, csens_mid_pf: float, cp_pf: float = 47.0, cs_pf: float = 150.0) -> float:
    """The R2 (ohm) that puts a tag with sensor ``csens_mid_pf`` at ``center_hz``."""
    ceff = csens_mid_pf * cs_pf / (csens_mid_pf + cs_pf)
    return 1.0 / (2 * np.log(2.0) * center_hz * (cp_pf + ceff) * 1e-12)


def sensor_span_for_band(width_hz: float, r2_ohm: float, csens_mid_pf: float, cp_pf: float = 47.0,
                         cs_pf: float = 150.0) -> float:
    """Sensor capacitance change (pF, +-) that moves F by +-``width_hz``/2 around the centre (local slope)."""
    d = 1e-3 * csens_mid_pf
    f1, f2 = (frequency_from_sensor(np.array([csens_mid_pf - d, csens_mid_pf + d]) * 1e-12, r2_ohm, cp_pf * 1e-12, cs_pf * 1e-12))
    slope = abs(f2 - f1) / (2 * d)  # Hz per pF
    return float(width_hz / 2 / slope)
