"""Simulated multistatic scenes (seed ch. 4): one carrier emitter, 3-4 synchronized receivers.

Frame: metres; x along the receiver line (Rx1 -> Rx2), y forward (the half-space the antennas
face), z up, the ground is the plane z = 0 (antennas at the seed's heights 0.9/1.2/1.5 m).

Channel (localization.md "common test bench"): one-way link
``h(a, b) = g(a->b) exp(-j k d0) / d0 + Gamma_g g(a->b') exp(-j k d1) / d1`` with d1 the
path via the ground image b' (z -> -z), ``Gamma_g`` the floor's reflection coefficient
(default -0.5) and g the directional antennas' amplitude pattern (boresight +y, cos^1.74,
about 70 deg beamwidth): the ground bounce leaves the antenna well below boresight, so it is
weaker for higher antennas, as the seed observed. Bistatic:
``h_i = h(Tx, tag) h(tag, Rx_i)``. A receiver chain multiplies its baseband by
``exp(j psi_i)`` (hardware offset, unknown, uniform); the reader reports the "+" phase
``phi_i = (-arg(h_i exp(j psi_i)) + c_n + n_i) mod 2 pi`` where ``c_n`` is a common phase of
read n (tag phase, carrier emitter phase; random per read, it cancels in differences) and
``n_i ~ N(0, sigma^2)`` independent per read and receiver; amplitudes ``|h_i|`` carry
log-normal RSSI noise (``rssi_sigma_db``, default 0.5 dB).

Before interrogation a tone 1 m in front of the Rx1-Rx2 midpoint (at antenna height) is
recorded on every receiver through the same ground channel plus complex noise; the scene
returns those samples so that estimators calibrate exactly as on hardware (the ground bounce
of the tone is a realistic calibration error).
"""

from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import numpy as np

C_LIGHT = 299_792_458.0
TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class MultistaticSetup:
    """Antenna positions (metres, frame above) and carrier. ``rx_ids``: names per receiver."""

    tx_xyz: np.ndarray
    rx_xyz: np.ndarray
    freq_hz: float = 868e6
    name: str = "multistatic"
    rx_ids: Tuple[str, ...] = ()

    @property
    def wavelength(self) -> float:
        return C_LIGHT / self.freq_hz

    @property
    def ids(self) -> Tuple[str, ...]:
        return self.rx_ids or tuple(f"rx{i + 1}" for i in range(len(self.rx_xyz)))


def seed_setup(height_m: float = 1.2, n_rx: int = 3, freq_hz: float = 868e6,
               rx_spacing_m: float = 0.15, rx3_offset_m: float = 0.6,
               tx_offset_m: float = -0.5, rx4_dz_m: float = 0.15) -> MultistaticSetup:
    """The seed's layout: Tx, Rx1, Rx2, Rx3 on one horizontal line at ``height_m``.

    Rx1 at x = 0, Rx2 at ``rx_spacing_m`` (< lambda/2, the EllDoA pair), Rx3 at
    ``rx3_offset_m`` (the range baseline), Tx at ``tx_offset_m``; with ``n_rx`` = 4 a fourth
    receiver ``rx4_dz_m`` above Rx1 (< lambda/2 so its phase difference is unambiguous).
    """
    if n_rx not in (2, 3, 4):
        raise ValueError("seed_setup: n_rx must be 2, 3 or 4")
    h = float(height_m)
    rx = [[0.0, 0.0, h], [rx_spacing_m, 0.0, h], [rx3_offset_m, 0.0, h], [0.0, 0.0, h + rx4_dz_m]][:n_rx]
    return MultistaticSetup(tx_xyz=np.array([tx_offset_m, 0.0, h]), rx_xyz=np.array(rx, dtype=float),
                            freq_hz=freq_hz, name=f"multistatic_h{h:.1f}_{n_rx}rx")


def antenna_gain(ray: np.ndarray, boresight=(0.0, 1.0, 0.0), pattern_exp: float = 1.74) -> np.ndarray:
    """Amplitude pattern ``max(cos(off-boresight angle), 0) ** pattern_exp`` of a directional
    antenna for rays (..., 3) leaving it (1.74: about 70 deg half-power beamwidth, a patch
    like the seed's 7 dBic MTI MT-242032); 0 exponent = isotropic."""
    r = np.asarray(ray, dtype=float)
    c = (r @ np.asarray(boresight, dtype=float)) / np.maximum(np.linalg.norm(r, axis=-1), 1e-12)
    return np.maximum(c, 0.0) ** pattern_exp


def link_channel(ant, tag, wavelength: float, ground_gamma: float = -0.5,
                 pattern_exp: float = 1.74, boresight=(0.0, 1.0, 0.0)) -> np.ndarray:
    """One-way complex channel between antenna points ``ant`` and tag points ``tag``
    (broadcast (..., 3) arrays): the direct ray plus the ground-plane (z = 0) image ray with
    reflection coefficient ``ground_gamma``, each weighted by the antenna's amplitude
    pattern in the ray's direction (the tag is isotropic)."""
    a = np.asarray(ant, dtype=float)
    b = np.asarray(tag, dtype=float)
    k = TWO_PI / wavelength
    bi = b * np.array([1.0, 1.0, -1.0])
    d0 = np.linalg.norm(a - b, axis=-1)
    d1 = np.linalg.norm(a - bi, axis=-1)
    g0 = antenna_gain(b - a, boresight, pattern_exp)
    g1 = antenna_gain(bi - a, boresight, pattern_exp)
    return g0 * np.exp(-1j * k * d0) / d0 + ground_gamma * g1 * np.exp(-1j * k * d1) / d1


def bistatic_channel(setup: MultistaticSetup, tags: np.ndarray, ground_gamma: float = -0.5,
                     pattern_exp: float = 1.74) -> np.ndarray:
    """(P, M) end-to-end channels h_CT h_TR,i for tags (P, 3)."""
    t = np.atleast_2d(np.asarray(tags, dtype=float))
    h_ct = link_channel(setup.tx_xyz[None, :], t, setup.wavelength, ground_gamma, pattern_exp)
    h_tr = link_channel(setup.rx_xyz[None, :, :], t[:, None, :], setup.wavelength, ground_gamma, pattern_exp)
    return h_ct[:, None] * h_tr


@dataclass
class MultistaticScene:
    """A simulated run: ``phases[p, n, i]`` ("+" rad in [0, 2 pi)) of read n of tag
    position p at receiver i, raw (hardware offsets included); ``amplitudes`` likewise;
    ``tone`` (M, n_tone) calibration samples with the tone at ``tone_xyz``; truth in
    ``tags`` (P, 3), ``rx_offsets`` (M,) the true psi_i."""

    setup: MultistaticSetup
    tags: np.ndarray
    phases: np.ndarray
    amplitudes: np.ndarray
    tone: np.ndarray
    tone_xyz: np.ndarray
    rx_offsets: np.ndarray
    noise_deg: float
    ground_gamma: float
    notes: str = ""


def random_tags(rng: np.random.Generator, setup: MultistaticSetup, n: int,
                range_m: Tuple[float, float] = (0.6, 1.7), angle_deg: Tuple[float, float] = (-40.0, 40.0),
                dz_m: Tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Tag positions at a uniform range from the Rx1-Rx2 midpoint and uniform DoA; height
    offset uniform in ``dz_m`` relative to the antennas (0 for the 2D scenes)."""
    mid = 0.5 * (setup.rx_xyz[0] + setup.rx_xyz[1])
    r = rng.uniform(*range_m, size=n)
    th = np.deg2rad(rng.uniform(*angle_deg, size=n))
    dz = rng.uniform(*dz_m, size=n)
    horiz = np.sqrt(np.maximum(r ** 2 - dz ** 2, 1e-6))
    return np.column_stack([mid[0] + horiz * np.sin(th), mid[1] + horiz * np.cos(th), mid[2] + dz])


def simulate_scene(setup: MultistaticSetup, n_positions: int = 50, n_reads: int = 20,
                   noise_deg: float = 10.0, ground_gamma: float = -0.5, seed: int = 0,
                   pattern_exp: float = 1.74,
                   range_m: Tuple[float, float] = (0.6, 1.7),
                   angle_deg: Tuple[float, float] = (-40.0, 40.0),
                   dz_m: Tuple[float, float] = (0.0, 0.0),
                   tone_samples: int = 4096, tone_snr_db: float = 20.0, rssi_sigma_db: float = 0.5,
                   tags: Optional[np.ndarray] = None) -> MultistaticScene:
    """Seeded scene: random tag positions, reads with noise, a tone calibration record."""
    rng = np.random.default_rng(seed)
    M = len(setup.rx_xyz)
    if tags is None:
        tags = random_tags(rng, setup, n_positions, range_m, angle_deg, dz_m)
    tags = np.atleast_2d(np.asarray(tags, dtype=float))
    P = tags.shape[0]
    psi = rng.uniform(0, TWO_PI, size=M)
    h = bistatic_channel(setup, tags, ground_gamma, pattern_exp) * np.exp(1j * psi)[None, :]      # (P, M)
    common = rng.uniform(0, TWO_PI, size=(P, n_reads, 1))
    noise = np.deg2rad(noise_deg) * rng.standard_normal((P, n_reads, M))
    phases = np.mod(-np.angle(h)[:, None, :] + common + noise, TWO_PI)
    amps = np.abs(h)[:, None, :] * 10 ** (rssi_sigma_db * rng.standard_normal(phases.shape) / 20)
    # tone calibration: 1 m in front of the Rx1-Rx2 midpoint, at antenna height
    mid = 0.5 * (setup.rx_xyz[0] + setup.rx_xyz[1])
    tone_xyz = mid + np.array([0.0, 1.0, 0.0])
    g = link_channel(setup.rx_xyz, tone_xyz[None, :], setup.wavelength, ground_gamma, pattern_exp) * np.exp(1j * psi)
    n = np.arange(tone_samples)
    tone = g[:, None] * np.exp(1j * TWO_PI * 0.01 * n)[None, :]
    sig = np.sqrt(np.mean(np.abs(g) ** 2) / 10 ** (tone_snr_db / 10) / 2)
    tone = tone + sig * (rng.standard_normal(tone.shape) + 1j * rng.standard_normal(tone.shape))
    return MultistaticScene(setup=setup, tags=tags, phases=phases, amplitudes=amps, tone=tone,
                            tone_xyz=tone_xyz, rx_offsets=psi, noise_deg=noise_deg,
                            ground_gamma=ground_gamma,
                            notes=f"{n_reads} reads/pos, noise {noise_deg:g} deg, ground {ground_gamma:g}")
