"""Ground-aware maximum-likelihood refinement for multistatic localization.

The floor is a known plane (``z = ground_z`` in the receivers' frame, metres) and the antenna
positions are known, so the ground-image path from the tag to every receiver is a known
function of the tag position ``p``; only the floor's complex reflection coefficient
``Gamma`` is unknown. One-way receive link (reciprocal, tag isotropic)::

    h_i(p, Gamma) = g(p - rx_i) exp(-j k d0_i) / d0_i + Gamma g(p' - rx_i) exp(-j k d1_i) / d1_i

with ``p'`` the tag's image in the floor, ``d0``/``d1`` the direct and image path lengths and
``g`` the receive antennas' amplitude pattern (``pattern_exp``: ``cos^e`` of the angle off
``boresight``, a datasheet property of the antennas, 0 for isotropic). The emitter-to-tag
link and the tag's phase are common to all receivers of a read and cancel in ratios to Rx1,
so the data of one tag position are, over N simultaneous reads:

* ``dphi_i`` = circular mean of ``phi_i - phi_1`` ("+" phases, rad, calibrated), modelled as
  ``-arg(h_i / h_1)`` plus the tone-calibration error (below);
* ``dlog_i`` = mean of ``ln(A_i / A_1)`` (amplitudes, optional), modelled as ``ln|h_i / h_1|``.

Tone-calibration error: the calibration tone (at a known position ``tone_xyz``) reaches the
receivers over the same floor, so the offsets it yields are off by
``arg(ht_i / ht_1) + k (dt_i - dt_1)`` (``ht`` = tone link with the same Gamma, ``dt`` its
direct distances); the model includes that term when ``tone_xyz`` is given, which makes the
calibration error a known function of Gamma instead of a bias.

The estimate minimises the weighted squared residuals (phase residuals wrapped to
[-pi, pi), weights from the read scatter) over (position, Gamma) with
``scipy.optimize.least_squares``, from several starts (the closed-form estimates of
:mod:`multistatic` and a few Gamma values); ``|Gamma| <= gamma_max``. Positions: 2D
``(s, q)`` in the array frame of :class:`multistatic.Geometry` (tag at the receivers'
plane), 3D ``(x, y, z)`` in the input frame.
"""

import math
import time
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np
from scipy.optimize import least_squares

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class GroundModel:
    """Known floor and antennas. ``ground_z`` (m): floor height; ``pattern_exp``: receive
    antenna amplitude pattern exponent (0 isotropic, 1.74 a 70-deg patch);
    ``boresight``: the direction the antennas face; ``gamma_max``: bound on |Gamma|."""

    ground_z: float = 0.0
    pattern_exp: float = 1.74
    boresight: Tuple[float, float, float] = (0.0, 1.0, 0.0)
    gamma_max: float = 1.0


def _gain(ray: np.ndarray, boresight: np.ndarray, e: float) -> np.ndarray:
    if e == 0:
        return np.ones(ray.shape[:-1])
    c = (ray @ boresight) / np.maximum(np.linalg.norm(ray, axis=-1), 1e-12)
    return np.maximum(c, 0.0) ** e


def link_terms(rx: np.ndarray, p: np.ndarray, wavelength: float, model: GroundModel) -> Tuple[np.ndarray, np.ndarray]:
    """(direct, image) complex terms (..., M) of the one-way link from points ``p`` (..., 3)
    to receivers ``rx`` (M, 3): ``g exp(-j k d) / d`` for the direct ray and for the ray via
    the floor image (without Gamma)."""
    p = np.asarray(p, dtype=float)[..., None, :]
    b = np.asarray(model.boresight, dtype=float)
    k = TWO_PI / wavelength
    img = p.copy()
    img[..., 2] = 2.0 * model.ground_z - img[..., 2]
    r0 = p - rx
    r1 = img - rx
    d0 = np.linalg.norm(r0, axis=-1)
    d1 = np.linalg.norm(r1, axis=-1)
    a = _gain(r0, b, model.pattern_exp) * np.exp(-1j * k * d0) / d0
    c = _gain(r1, b, model.pattern_exp) * np.exp(-1j * k * d1) / d1
    return a, c


def link(rx, p, wavelength: float, gamma: complex, model: GroundModel) -> np.ndarray:
    """One-way complex link h_i(p, Gamma), shape (..., M)."""
    a, c = link_terms(np.asarray(rx, dtype=float), p, wavelength, model)
    return a + gamma * c


@dataclass
class Observations:
    """Per-position data relative to Rx1: ``dphi`` (M,) rad ("+" convention, dphi[0] = 0),
    ``sig_phi`` (M,) standard errors (rad); ``dlog`` (M,) mean log amplitude ratios or None,
    ``sig_log`` (M,) their standard errors."""

    dphi: np.ndarray
    sig_phi: np.ndarray
    dlog: Optional[np.ndarray] = None
    sig_log: Optional[np.ndarray] = None


def observations(phases: np.ndarray, amplitudes: Optional[np.ndarray] = None,
                 min_sig_phi: float = math.radians(0.5), min_sig_log: float = 0.01) -> Observations:
    """Reduce simultaneous reads (N, M) ("+" phases rad, amplitudes linear) to
    :class:`Observations`. Standard errors come from the read scatter, floored at
    ``min_sig_*`` per read divided by sqrt(N) (a single read gets the floors)."""
    ph = np.atleast_2d(np.asarray(phases, dtype=float))
    N = ph.shape[0]
    z = np.exp(1j * (ph - ph[:, :1]))
    m = z.mean(axis=0)
    R = np.clip(np.abs(m), 1e-12, 1.0)
    circ = np.sqrt(-2.0 * np.log(R)) if N > 1 else np.zeros(ph.shape[1])
    sig_phi = np.maximum(circ, min_sig_phi) / math.sqrt(N)
    obs = Observations(dphi=np.angle(m), sig_phi=sig_phi)
    if amplitudes is not None:
        A = np.atleast_2d(np.asarray(amplitudes, dtype=float))
        if A.shape != ph.shape:
            raise ValueError("observations: amplitudes must have the phases' shape")
        if not np.all(A > 0):
            raise ValueError("observations: amplitudes must be positive")
        L = np.log(A) - np.log(A[:, :1])
        sd = L.std(axis=0, ddof=1) if N > 1 else np.zeros(ph.shape[1])
        obs.dlog = L.mean(axis=0)
        obs.sig_log = np.maximum(sd, min_sig_log) / math.sqrt(N)
    return obs


class GroundProblem:
    """Residuals of one tag position for the optimiser.

    ``rx`` (M, 3) receivers; ``to_xyz(pos_params) -> (3,)`` maps the position parameters
    to a point; ``tone_xyz`` the calibration tone's position (None: the calibration is
    taken as exact); ``gamma``: a known (shared) reflection coefficient, else the last two
    parameters are (Re Gamma, Im Gamma)."""

    def __init__(self, rx: np.ndarray, wavelength: float, obs: Observations, model: GroundModel,
                 to_xyz, tone_xyz=None, gamma: Optional[complex] = None):
        self.rx, self.lam, self.obs, self.model, self.to_xyz = rx, wavelength, obs, model, to_xyz
        self.gamma = gamma
        self.tone = None
        if tone_xyz is not None:
            t = np.asarray(tone_xyz, dtype=float)
            ta, tc = link_terms(rx, t, wavelength, model)
            dt = np.linalg.norm(t - rx, axis=-1)
            geo = -TWO_PI * (dt - dt[0]) / wavelength   # what the calibration assumed (direct)
            self.tone = (ta, tc, geo)

    def split(self, params) -> Tuple[np.ndarray, complex]:
        """(position params, Gamma) of a parameter vector."""
        if self.gamma is not None:
            return np.asarray(params), complex(self.gamma)
        return np.asarray(params[:-2]), complex(params[-2], params[-1])

    def model_data(self, params) -> Tuple[np.ndarray, np.ndarray]:
        """Predicted (dphi, dlog) relative to Rx1 for a parameter vector."""
        pos, g = self.split(params)
        a, c = link_terms(self.rx, self.to_xyz(pos), self.lam, self.model)
        h = a + g * c
        r = h / h[0]
        dphi = -np.angle(r)
        if self.tone is not None:
            ta, tc, geo = self.tone
            ht = ta + g * tc
            # the tone offset o_i carries the error e_i = arg(ht_i/ht_1) - geo_i and
            # "+" phases are corrected as phi + o_i, so the calibrated difference is
            # -arg(h_i/h_1) + e_i
            dphi = dphi + (np.angle(ht / ht[0]) - geo)
        return dphi, np.log(np.abs(r))

    def residuals(self, params) -> np.ndarray:
        """Normalised residuals: wrapped phase differences, then log amplitude ratios."""
        dphi, dlog = self.model_data(params)
        o = self.obs
        res = [((o.dphi[1:] - dphi[1:] + math.pi) % TWO_PI - math.pi) / o.sig_phi[1:]]
        if o.dlog is not None:
            res.append((o.dlog[1:] - dlog[1:]) / o.sig_log[1:])
        return np.concatenate(res)

    def gamma_linear(self, pos) -> complex:
        """Least-squares Gamma for a fixed position from the measured complex ratios
        ``z_i = A_i/A_1 exp(-j dphi_i)`` (tone error ignored): ``z_i (a_1 + G c_1) = a_i + G c_i``
        is linear in G. Clipped to ``gamma_max``; 0 without amplitudes."""
        o = self.obs
        if o.dlog is None:
            return 0j
        a, c = link_terms(self.rx, self.to_xyz(pos), self.lam, self.model)
        z = np.exp(o.dlog - 1j * o.dphi)
        coef = z[1:] * c[0] - c[1:]
        rhs = a[1:] - z[1:] * a[0]
        den = float(np.vdot(coef, coef).real)
        if den <= 0:
            return 0j
        g = complex(np.vdot(coef, rhs) / den)
        gm = self.model.gamma_max
        return g if abs(g) <= gm else g * (0.999 * gm / abs(g))


@dataclass
class GroundFit:
    """Result: ``xyz`` (m), ``gamma`` (complex), ``cost`` (0.5 sum of squared normalised
    residuals), ``n_dof`` (residuals minus parameters), ``params``, ``jac`` at the
    solution, ``n_starts`` tried and ``n_distinct`` distinct low-cost minima."""

    xyz: np.ndarray
    gamma: complex
    cost: float
    n_dof: int
    params: np.ndarray
    jac: np.ndarray
    n_starts: int
    n_distinct: int


def _dedupe(starts: Sequence[np.ndarray], tol: float) -> List[np.ndarray]:
    out: List[np.ndarray] = []
    for p in starts:
        p = np.asarray(p, dtype=float)
        if np.all(np.isfinite(p)) and all(np.linalg.norm(p - u) > tol for u in out):
            out.append(p)
    return out


def fit(problem: GroundProblem, starts: Sequence[np.ndarray], lower: np.ndarray, upper: np.ndarray,
        extra_gamma_starts: Sequence[complex] = (0.0,), distinct_m: float = 0.03,
        start_tol_m: float = 0.005) -> Optional[GroundFit]:
    """Multi-start bounded least squares over the position parameters (and Gamma when the
    problem's Gamma is free).

    ``starts``: position parameter vectors (duplicates within ``start_tol_m`` dropped); with
    a free Gamma each is combined with its linear Gamma (:meth:`GroundProblem.gamma_linear`)
    and ``extra_gamma_starts``. ``lower``/``upper``: position bounds. Returns the lowest-cost
    fit or None (Gamma is box-bounded to +-gamma_max per component: a fit with
    |Gamma| > gamma_max is returned, the caller flags it); ``n_distinct`` counts minima within chi-square 1 of the best that lie more
    than ``distinct_m`` apart (an ambiguity indicator)."""
    gmax = problem.model.gamma_max
    free = problem.gamma is None
    lo = np.r_[lower, -gmax, -gmax] if free else np.asarray(lower, dtype=float)
    hi = np.r_[upper, gmax, gmax] if free else np.asarray(upper, dtype=float)
    sols = []
    for p0 in _dedupe(starts, start_tol_m):
        p0 = np.clip(p0, lower + 1e-6, upper - 1e-6)
        gs = [problem.gamma_linear(p0)] + [complex(g) for g in extra_gamma_starts] if free else [None]
        for g0 in gs:
            x0 = np.r_[p0, g0.real, g0.imag] if free else p0
            x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
            try:
                r = least_squares(problem.residuals, x0, bounds=(lo, hi), method="trf",
                                  x_scale="jac", max_nfev=100)
            except ValueError:
                continue
            sols.append(r)
    if not sols:
        return None
    sols.sort(key=lambda r: r.cost)
    best = sols[0]
    pos, g = problem.split(best.x)
    xyz = problem.to_xyz(pos)
    distinct = [xyz]
    for r in sols[1:]:
        if r.cost > best.cost + 0.5:
            break
        p = problem.to_xyz(problem.split(r.x)[0])
        if all(np.linalg.norm(p - d) > distinct_m for d in distinct):
            distinct.append(p)
    return GroundFit(xyz=xyz, gamma=g, cost=float(best.cost), n_dof=int(best.fun.size - best.x.size),
                     params=best.x, jac=best.jac, n_starts=len(sols), n_distinct=len(distinct))


def shared_gamma(gammas: Sequence[complex], weights: Optional[Sequence[float]] = None) -> complex:
    """Robust common reflection coefficient from per-position estimates: the geometric
    median of the complex values (Weiszfeld iterations from the coordinate-wise median),
    so positions whose fit went to a wrong minimum do not drag it."""
    z = np.asarray([g for g in gammas if np.isfinite(g)], dtype=complex)
    if z.size == 0:
        return 0j
    w = np.ones(z.size) if weights is None else np.asarray(weights, dtype=float)[:z.size]
    m = complex(np.median(z.real), np.median(z.imag))
    for _ in range(50):
        d = np.maximum(np.abs(z - m), 1e-9)
        m_new = complex(np.sum(w * z / d) / np.sum(w / d))
        if abs(m_new - m) < 1e-7:
            m = m_new
            break
        m = m_new
    return m
