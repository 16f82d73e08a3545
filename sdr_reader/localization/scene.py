"""Scene simulator of the common localization bench (``shared/docs/localization.md``).

Phase model ("+" convention, rad, [0, 2 pi)):

    phi_k = (-arg(H_k) + theta_ant + theta_tag + n_k) mod 2 pi

with H the complex round-trip channel at the read's carrier: monostatic H = h(r_k, t)^2,
bistatic H = h(tx, t) h(t, rx), and the one-way channel by the image method

    h(a, t) = e^{-j k d0} / d0 + sum_walls Gamma_w e^{-j k d_w} / d_w
              (+ second-order images Gamma_u Gamma_w e^{-j k d_uw} / d_uw)
              + sum_scatterers g_s e^{-j k (|a - s| + |s - t|)} / (|a - s| |s - t|)

(k = 2 pi f / c, d0 = |a - t|, d_w = |a - image_w(t)|). Line of sight alone gives exactly
phi = 4 pi d0 / lambda + theta. Noise n ~ N(0, sigma^2); optional uniform outliers, a
theta/theta+pi ambiguity, 12-bit quantization, channel hopping with an unknown offset per
channel. Everything is seeded (``numpy.random.default_rng(seed)``).

The channel functions (:func:`one_way_channel`, :func:`monostatic_channel`,
:func:`bistatic_channel`, :func:`mirror`, :class:`Wall`) are the shared image-method model
for the other localization modules (multistatic, wall estimation).
"""

import math
from dataclasses import dataclass, field
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from .reads import C_LIGHT, TWO_PI, Reads

DEFAULT_FREQ_HZ = 866.9e6
ETSI_HOP_HZ = (865.7e6, 866.3e6, 866.9e6, 867.5e6)


# --------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class Wall:
    """An infinite reflecting plane through ``point`` with unit ``normal`` (metres) and
    reflection coefficient ``gamma`` (complex or real, e.g. -0.3 ... -0.7; -1 for metal foil)."""

    point: Tuple[float, float, float]
    normal: Tuple[float, float, float]
    gamma: complex = -0.5

    def unit_normal(self) -> np.ndarray:
        n = np.asarray(self.normal, dtype=np.float64)
        return n / np.linalg.norm(n)


def mirror(points: np.ndarray, wall: Wall) -> np.ndarray:
    """Mirror image(s) of ``points`` (..., 3) in the wall plane."""
    p = np.asarray(points, dtype=np.float64)
    n = wall.unit_normal()
    s = (p - np.asarray(wall.point, dtype=np.float64)) @ n
    return p - 2.0 * s[..., None] * n


def _dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(np.sum((np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)) ** 2, axis=-1))


def one_way_channel(a: np.ndarray, t: np.ndarray, freq_hz, walls: Sequence[Wall] = (), order: int = 1,
                    scatterers: Optional[np.ndarray] = None, scatterer_gains: Optional[np.ndarray] = None,
                    path_loss: bool = True) -> np.ndarray:
    """Complex one-way channel between antenna points ``a`` (n, 3) and tag point(s) ``t``
    ((3,) or (n, 3)) at ``freq_hz`` (scalar or (n,)), by the image method.

    ``order``: 1 = direct + one image per wall; 2 adds the images across pairs of distinct
    walls (gamma_u gamma_w). ``scatterers`` (s, 3) with complex ``scatterer_gains`` (s,) add
    single-bounce point scatterers. ``path_loss=False`` drops the 1/d amplitude factors.
    Convention: e^{-j k d} per path (phase falls with distance).
    """
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    t = np.asarray(t, dtype=np.float64)
    k = TWO_PI * np.asarray(freq_hz, dtype=np.float64) / C_LIGHT

    def term(d):
        return np.exp(-1j * k * d) / (d if path_loss else 1.0)

    h = term(_dist(a, t))
    for w in walls:
        h = h + w.gamma * term(_dist(a, mirror(t, w)))
    if order >= 2:
        for i, u in enumerate(walls):
            for j, w in enumerate(walls):
                if i != j:
                    h = h + u.gamma * w.gamma * term(_dist(a, mirror(mirror(t, u), w)))
    if scatterers is not None and len(scatterers):
        s = np.asarray(scatterers, dtype=np.float64)
        g = np.asarray(scatterer_gains, dtype=np.complex128)
        for si, gi in zip(s, g):
            d1 = _dist(a, si)
            d2 = _dist(si, t)
            h = h + gi * (np.exp(-1j * k * (d1 + d2)) / ((d1 * d2) if path_loss else 1.0))
    return h


def monostatic_channel(a, t, freq_hz, **kw) -> np.ndarray:
    """Round-trip monostatic channel h(a, t)^2 (first- and second-order wall terms included)."""
    h = one_way_channel(a, t, freq_hz, **kw)
    return h * h


def bistatic_channel(tx, rx, t, freq_hz, **kw) -> np.ndarray:
    """Bistatic channel h(tx, t) h(t, rx) (reciprocal one-way channels)."""
    return one_way_channel(tx, t, freq_hz, **kw) * one_way_channel(rx, t, freq_hz, **kw)


def channel_phase_plus(h: np.ndarray) -> np.ndarray:
    """"+"-convention phase of a channel: (-arg h) mod 2 pi (grows with path length)."""
    return np.mod(-np.angle(h), TWO_PI)


# --------------------------------------------------------------------------- impairments
def impair_phase(phi: np.ndarray, rng: np.random.Generator, sigma_rad: float = 0.1,
                 outlier_frac: float = 0.0, pi_ambiguity_frac: float = 0.0,
                 quantize_bits: Optional[int] = None) -> np.ndarray:
    """Add N(0, sigma^2) phase noise, replace ``outlier_frac`` of reads with U[0, 2 pi),
    add pi to ``pi_ambiguity_frac`` of reads, then quantize to 2 pi / 2^bits (Impinj: 12)."""
    phi = np.asarray(phi, dtype=np.float64) + rng.normal(0.0, sigma_rad, size=np.shape(phi))
    n = phi.size
    if outlier_frac > 0:
        m = rng.random(n) < outlier_frac
        phi[m] = rng.uniform(0, TWO_PI, int(m.sum()))
    if pi_ambiguity_frac > 0:
        m = rng.random(n) < pi_ambiguity_frac
        phi[m] += math.pi
    phi = np.mod(phi, TWO_PI)
    if quantize_bits:
        q = TWO_PI / (1 << int(quantize_bits))
        phi = np.mod(np.round(phi / q) * q, TWO_PI)
    return phi


# --------------------------------------------------------------------------- paths
def line_path(start, stop, n: int) -> np.ndarray:
    """``n`` evenly spaced points from ``start`` to ``stop`` (metres), shape (n, 3)."""
    s = np.asarray(start, dtype=np.float64)
    e = np.asarray(stop, dtype=np.float64)
    return s + np.linspace(0.0, 1.0, int(n))[:, None] * (e - s)


def sparse_line_path(start, stop, spacing_min: float, spacing_max: float, rng: np.random.Generator) -> np.ndarray:
    """Points along a line with random spacing in [spacing_min, spacing_max] metres (sparse
    mode: spacing > lambda/8 breaks unwrapping)."""
    s = np.asarray(start, dtype=np.float64)
    e = np.asarray(stop, dtype=np.float64)
    length = float(np.linalg.norm(e - s))
    steps = rng.uniform(spacing_min, spacing_max, size=int(length / spacing_min) + 2)
    pos = np.concatenate([[0.0], np.cumsum(steps)])
    pos = pos[pos <= length]
    return s + (pos / length)[:, None] * (e - s)


def raster_path(x_range, y_range, z: float, rows: int, n_per_row: int) -> np.ndarray:
    """A 2D lawn-mower path at height ``z``: ``rows`` lines along x spread over ``y_range``,
    alternating direction (a moving antenna covering an area), shape (rows * n_per_row, 3)."""
    ys = np.linspace(y_range[0], y_range[1], int(rows))
    out = []
    for i, y in enumerate(ys):
        a, b = (x_range[0], x_range[1]) if i % 2 == 0 else (x_range[1], x_range[0])
        out.append(line_path([a, y, z], [b, y, z], n_per_row))
    return np.concatenate(out)


def random_scatterers(rng: np.random.Generator, n: int, lo, hi, gain: float):
    """``n`` point scatterers uniform in the box [lo, hi] (3-vectors, m) with complex gains of
    magnitude ``gain`` x U[0.3, 1] and uniform phase (rich multipath: 5-20 of them)."""
    pos = rng.uniform(lo, hi, size=(int(n), 3))
    g = gain * rng.uniform(0.3, 1.0, int(n)) * np.exp(1j * rng.uniform(0, TWO_PI, int(n)))
    return pos, g


# --------------------------------------------------------------------------- scenes
@dataclass
class Scene:
    """A simulated scene: reads of every tag, truth and the search box per tag.

    ``boxes[epc]`` = (xmin, xmax, ymin, ymax, zmin, zmax) metres (zmin == zmax: 2D problem);
    ``offsets``: the true unknown offsets (rad) by antenna, channel and tag; ``sigma_m``:
    the RDPF distance sigma suited to the environment (seed: ~0.1 lambda LoS, up to lambda
    in rich multipath); ``per_channel``: offsets differ per channel (hopping).
    """

    name: str
    reads: Reads
    truth: Dict[str, np.ndarray]
    boxes: Dict[str, Tuple[float, ...]]
    offsets: Dict[str, Dict[str, float]] = field(default_factory=dict)
    walls: Tuple[Wall, ...] = ()
    sigma_m: float = 0.035
    per_channel: bool = False
    meta: Dict[str, object] = field(default_factory=dict)


def _epc(i: int) -> str:
    return "E2000000000000000000%04X" % i


def simulate_monostatic(path_xyz: np.ndarray, antenna_ids: Sequence[str], tag_xyz, epc: str,
                        rng: np.random.Generator, freq_hz=DEFAULT_FREQ_HZ, theta_ant: Optional[Dict[str, float]] = None,
                        theta_tag: float = 0.0, channel_offsets: Optional[Dict[float, float]] = None,
                        time_s: Optional[np.ndarray] = None, walls: Sequence[Wall] = (), order: int = 1,
                        scatterers=None, scatterer_gains=None, sigma_rad: float = 0.1, outlier_frac: float = 0.0,
                        pi_ambiguity_frac: float = 0.0, quantize_bits: Optional[int] = None,
                        rician_k_db: Optional[float] = None) -> Reads:
    """Reads of one tag at ``tag_xyz`` from monostatic antennas at ``path_xyz`` (n, 3).

    ``antenna_ids``: id per read; ``freq_hz``: scalar or per read; ``theta_ant``: offset per
    antenna id; ``channel_offsets``: offset per carrier (hopping); ``rician_k_db``: add a
    diffuse complex Gaussian component of power |h|^2 / K to each read's channel (Rician
    fading, independent per read). Returns "+" phases.
    """
    path_xyz = np.asarray(path_xyz, dtype=np.float64)
    n = len(path_xyz)
    freq = np.broadcast_to(np.asarray(freq_hz, dtype=np.float64), (n,)).copy()
    ant = np.asarray(antenna_ids, dtype=object)
    h = monostatic_channel(path_xyz, tag_xyz, freq, walls=walls, order=order,
                           scatterers=scatterers, scatterer_gains=scatterer_gains)
    if rician_k_db is not None:
        s = np.abs(h) * math.sqrt(0.5 / 10 ** (rician_k_db / 10.0))
        h = h + s * (rng.normal(size=n) + 1j * rng.normal(size=n))
    phi = channel_phase_plus(h) + theta_tag
    if theta_ant:
        phi = phi + np.array([theta_ant.get(a, 0.0) for a in ant])
    if channel_offsets:
        phi = phi + np.array([channel_offsets.get(float(f), 0.0) for f in freq])
    phi = impair_phase(phi, rng, sigma_rad, outlier_frac, pi_ambiguity_frac, quantize_bits)
    chans = {f: i for i, f in enumerate(sorted(set(freq.tolist())))}
    return Reads(np.full(n, epc, dtype=object), phi, freq, ant, path_xyz,
                 time_s, np.array([chans[f] for f in freq.tolist()]), None)


def simulate_bistatic(tx_xyz, rx_xyz: np.ndarray, rx_ids: Sequence[str], tag_xyz, epc: str,
                      rng: np.random.Generator, freq_hz=DEFAULT_FREQ_HZ, theta_rx: Optional[Dict[str, float]] = None,
                      theta_tag: float = 0.0, walls: Sequence[Wall] = (), sigma_rad: float = 0.1,
                      quantize_bits: Optional[int] = None) -> Reads:
    """Bistatic reads: carrier from ``tx_xyz`` (3,), received at ``rx_xyz`` (n, 3); phase
    2 pi (d_tx,tag + d_tag,rx) / lambda + theta_rx + theta_tag (+ wall images) + noise, "+"
    convention. ``Reads.xyz`` holds the receive antenna; the transmitter is not stored."""
    rx_xyz = np.atleast_2d(np.asarray(rx_xyz, dtype=np.float64))
    n = len(rx_xyz)
    freq = np.broadcast_to(np.asarray(freq_hz, dtype=np.float64), (n,)).copy()
    ids = np.asarray(rx_ids, dtype=object)
    tx = np.broadcast_to(np.asarray(tx_xyz, dtype=np.float64), (n, 3))
    phi = channel_phase_plus(bistatic_channel(tx, rx_xyz, tag_xyz, freq, walls=walls)) + theta_tag
    if theta_rx:
        phi = phi + np.array([theta_rx.get(a, 0.0) for a in ids])
    phi = impair_phase(phi, rng, sigma_rad, quantize_bits=quantize_bits)
    return Reads(np.full(n, epc, dtype=object), phi, freq, ids, rx_xyz)


def los_line_2d(seed: int = 0, n_tags: int = 20, n_reads: int = 300, sigma_rad: float = 0.1,
                aperture_m: float = 3.0, range_m: Tuple[float, float] = (0.8, 1.2), sparse: bool = False,
                hop: bool = False, outlier_frac: float = 0.0, quantize_bits: Optional[int] = None,
                pi_ambiguity_frac: float = 0.0) -> Scene:
    """The seed's 2D line-of-sight scene: one antenna moving along x (y = z = 0) over
    ``aperture_m`` (about 0.1 m/s), tags at the antenna height, ``range_m`` from the line.

    ``sparse``: read spacing uniform in [6, 14] cm (> lambda/8 ~ 4.3 cm, breaks unwrapping);
    ``hop``: ETSI 4-channel hopping with an unknown offset per channel. The search box is
    1.6 m x 1.2 m around the aperture's middle, z fixed at 0 (2D).
    """
    rng = np.random.default_rng(seed)
    theta_ant = {"1": float(rng.uniform(0, TWO_PI))}
    ch_off = {f: float(rng.uniform(0, TWO_PI)) for f in ETSI_HOP_HZ} if hop else None
    parts, truth, boxes, tag_off = [], {}, {}, {}
    for i in range(n_tags):
        epc = _epc(i)
        tx = float(rng.uniform(0.3 * aperture_m, 0.7 * aperture_m))
        ty = float(rng.uniform(*range_m))
        tag = np.array([tx, ty, 0.0])
        if sparse:
            path = sparse_line_path([0, 0, 0], [aperture_m, 0, 0], 0.06, 0.14, rng)
        else:
            path = line_path([0, 0, 0], [aperture_m, 0, 0], n_reads)
            path[:, 0] += rng.normal(0, 0.002, n_reads)
        m = len(path)
        t = path[:, 0] / 0.1
        freq = np.array(ETSI_HOP_HZ)[rng.integers(0, 4, m)] if hop else DEFAULT_FREQ_HZ
        th = float(rng.uniform(0, TWO_PI))
        tag_off[epc] = th
        parts.append(simulate_monostatic(path, ["1"] * m, tag, epc, rng, freq, theta_ant, th, ch_off, t,
                                         sigma_rad=sigma_rad, outlier_frac=outlier_frac,
                                         quantize_bits=quantize_bits, pi_ambiguity_frac=pi_ambiguity_frac))
        truth[epc] = tag
        boxes[epc] = (0.5 * aperture_m - 0.8, 0.5 * aperture_m + 0.8, 0.3, 1.5, 0.0, 0.0)
    name = "los2d" + ("-sparse" if sparse else "") + ("-hop" if hop else "")
    return Scene(name, Reads.concat(parts), truth, boxes,
                 {"antennas": theta_ant, "channels": {str(k): v for k, v in (ch_off or {}).items()}, "tags": tag_off},
                 sigma_m=0.035, per_channel=hop,
                 meta={"sigma_rad": sigma_rad, "n_reads": n_reads, "aperture_m": aperture_m})


def bookshelf(seed: int = 0, n_tags: int = 15, n_reads: int = 300, sigma_rad: float = 0.1,
              n_scatterers: int = 10, scatterer_gain: float = 0.15, wall_gamma: float = -0.5) -> Scene:
    """The seed's bookshelf: 15 tags on a shelf 0.7-1.1 m in front of a robot moving 3 m along
    x, antenna at the tags' height (2D estimate, z fixed), rich multipath: the shelf's back
    panel (y = 1.3 m, reflection ``wall_gamma``) and ``n_scatterers`` random point scatterers.
    """
    rng = np.random.default_rng(seed)
    theta_ant = {"1": float(rng.uniform(0, TWO_PI))}
    wall = Wall((0.0, 1.3, 0.0), (0.0, 1.0, 0.0), wall_gamma)
    sc, g = random_scatterers(rng, n_scatterers, (-0.5, -1.0, -0.8), (3.5, 2.5, 0.8), scatterer_gain)
    parts, truth, boxes, tag_off = [], {}, {}, {}
    for i in range(n_tags):
        epc = _epc(i)
        tag = np.array([0.6 + 1.8 * i / max(1, n_tags - 1) + rng.normal(0, 0.02), rng.uniform(0.7, 1.1), 0.0])
        path = line_path([0, 0, 0], [3.0, 0, 0], n_reads)
        path[:, 0] += rng.normal(0, 0.002, n_reads)
        th = float(rng.uniform(0, TWO_PI))
        tag_off[epc] = th
        parts.append(simulate_monostatic(path, ["1"] * n_reads, tag, epc, rng, DEFAULT_FREQ_HZ, theta_ant, th,
                                         None, path[:, 0] / 0.1, walls=(wall,), scatterers=sc,
                                         scatterer_gains=g, sigma_rad=sigma_rad))
        truth[epc] = tag
        boxes[epc] = (tag[0] - 0.5 - rng.uniform(0, 0.5), tag[0] + 0.5 + rng.uniform(0, 0.5), 0.3, 1.3, 0.0, 0.0)
    return Scene("bookshelf", Reads.concat(parts), truth, boxes,
                 {"antennas": theta_ant, "tags": tag_off}, walls=(wall,), sigma_m=0.06,
                 meta={"n_scatterers": n_scatterers})


LIBRARY_ANTENNA_Z = (1.06, 1.46, 1.86)


def library_3d(seed: int = 0, n_tags: int = 70, n_reads: int = 300, sigma_rad: float = 0.1,
               wall_gamma: float = -0.5, outlier_frac: float = 0.01, read_range_m: float = 2.0,
               n_scatterers: int = 0) -> Scene:
    """The seed's 3D library: a robot drives 4.5 m along x (y = 0) with three antennas at
    z = 1.06 / 1.46 / 1.86 m facing +y, each with its own unknown offset; 70 tags on shelves
    x in [0.5, 3.5], y in [0.6, 1.0], z in [0.3, 2.3]; the shelves' back wall at y = 1.2 m
    reflects (``wall_gamma``). A tag is read by an antenna within ``read_range_m`` and 60
    degrees of boresight; ``n_reads`` reads per tag drawn over all (position, antenna) pairs.
    Search box per tag: 2.5 x 1 x 2.5 m (x centred on the read zone's mean antenna x).
    """
    rng = np.random.default_rng(seed)
    ids = ["1", "2", "3"]
    theta_ant = {a: float(rng.uniform(0, TWO_PI)) for a in ids}
    wall = Wall((0.0, 1.2, 0.0), (0.0, 1.0, 0.0), wall_gamma)
    sc, g = (random_scatterers(rng, n_scatterers, (-0.5, -1.0, 0.0), (5.0, 1.2, 2.5), 0.1)
             if n_scatterers else (None, None))
    robot_x = np.arange(-0.5, 4.0, 0.01)
    pos = np.concatenate([np.stack([robot_x, np.zeros_like(robot_x), np.full_like(robot_x, z)], 1)
                          for z in LIBRARY_ANTENNA_Z])
    ant = np.repeat(ids, len(robot_x))
    tt = np.tile(robot_x / 0.2, 3)
    shelves = np.array([0.35, 0.75, 1.15, 1.55, 1.95, 2.3])
    parts, truth, boxes, tag_off = [], {}, {}, {}
    for i in range(n_tags):
        epc = _epc(i)
        tag = np.array([rng.uniform(0.5, 3.5), rng.uniform(0.6, 1.0), shelves[rng.integers(0, 6)] + rng.normal(0, 0.03)])
        v = tag - pos
        d = np.linalg.norm(v, axis=1)
        vis = np.nonzero((d < read_range_m) & (v[:, 1] / d > math.cos(math.radians(60))))[0]
        pick = np.sort(rng.choice(vis, size=min(n_reads, len(vis)), replace=False))
        th = float(rng.uniform(0, TWO_PI))
        tag_off[epc] = th
        parts.append(simulate_monostatic(pos[pick], ant[pick], tag, epc, rng, DEFAULT_FREQ_HZ, theta_ant, th, None,
                                         tt[pick], walls=(wall,), scatterers=sc, scatterer_gains=g,
                                         sigma_rad=sigma_rad, outlier_frac=outlier_frac))
        truth[epc] = tag
        xc = float(np.mean(pos[pick, 0]))
        boxes[epc] = (xc - 1.25, xc + 1.25, 0.3, 1.3, 0.0, 2.5)
    return Scene("library3d", Reads.concat(parts), truth, boxes,
                 {"antennas": theta_ant, "tags": tag_off}, walls=(wall,), sigma_m=0.06,
                 meta={"antenna_z": LIBRARY_ANTENNA_Z, "wall_y": 1.2})


def scene_by_name(name: str, seed: int = 0, quick: bool = False) -> Scene:
    """Bench scenes by name: los2d, los2d-sparse, los2d-hop, los2d-robust (3 % outliers, 5 %
    theta/theta+pi flips, 12-bit phase), bookshelf, library3d."""
    nt = {"los2d": 20, "los2d-sparse": 20, "los2d-hop": 10, "los2d-robust": 10, "bookshelf": 15, "library3d": 70}
    if name not in nt:
        raise KeyError(name)
    n = max(3, nt[name] // 4) if quick else nt[name]
    if name == "los2d":
        return los_line_2d(seed, n_tags=n)
    if name == "los2d-sparse":
        return los_line_2d(seed, n_tags=n, sparse=True)
    if name == "los2d-hop":
        return los_line_2d(seed, n_tags=n, hop=True, quantize_bits=12)
    if name == "los2d-robust":
        sc = los_line_2d(seed, n_tags=n, outlier_frac=0.03, pi_ambiguity_frac=0.05, quantize_bits=12)
        sc.name = name
        return sc
    if name == "bookshelf":
        return bookshelf(seed, n_tags=n)
    return library_3d(seed, n_tags=n)
