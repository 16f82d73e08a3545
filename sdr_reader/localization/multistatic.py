"""Multistatic 2D/3D localization with collinear receivers (seed sections 4.4.2-4.4.3).

Setup: a carrier emitter Tx and receivers Rx1, Rx2, Rx3 on one line (Rx1-Rx2 < lambda/2 apart,
the EllDoA pair); for 3D a fourth receiver Rx4 off that line (e.g. above Rx1). Positions in
metres in any frame; phases in the "+" convention (grow with distance), already corrected
for per-receiver hardware offsets (:mod:`tone_calibration`). A phase common to all receivers
of one read (the tag's own phase, the emitter's phase) is unknown and may change from read
to read: every method uses only what survives it.

Local frame: origin Rx1, ``u`` the unit vector Rx1 -> Rx2 (the array axis), ``n`` the front
normal (default: horizontal, ``z x u``), ``w = u x n``. A tag's axial coordinate is
``s = (p - Rx1) . u`` and ``q`` its distance from the axis; collinear receivers constrain
only (s, q) — in 2D the tag is at ``Rx1 + s u + q n``; in 3D it lies on the half circle of
radius q about the axis, and Rx4 fixes the angle ``psi`` on it (``p = Rx1 + s u + q (cos psi n
+ sin psi w)``).

Path differences: ``D_i = d_i - d_1 = lambda (dphi_i1 / 2 pi + n_i)`` with ``dphi_i1`` the
circular mean over reads of ``phi_i - phi_1`` and integer ``n_i``; candidates outside the
search window (``q_window``, and optional box) are discarded; if several remain the one
nearest the window's centre is kept and the estimate is flagged ``ambiguous``.

The three 2D methods of seed section 4.4.2:

* ``conic``   — conic-section (ellipse) intersection: ellipses of each Tx-Rx pair from the
  phases (eq. 4.5, K per pair) with the unknown common phase scanned; the point where the
  three ellipse families concur (Rx1-Rx2 intersection lying on an Rx3 ellipse) is refined
  by root finding on the common phase.
* ``double_doa`` — two DoAs (EllDoA on Rx1-Rx2, far-field hyperbola asymptote on Rx2-Rx3),
  lines through the pairs' midpoints, intersected.
* ``equating`` — equating the phase equations pairwise (eq. 4.9 for i = 1, 2, 3) removes
  d_CT; with the foci collinear the two resulting hyperbolas intersect in closed form
  (a 2 x 2 linear system in (s, d_1)).

Ground-aware refinement (:mod:`ground`): the floor (z = 0) is a known plane, so its image
paths are known functions of the tag position; :func:`locate_ground` fits position + the
floor's complex Gamma on the phase differences and RSSI amplitude ratios from the
closed-form starts (with a free Gamma and three receivers the problem is exactly
determined and flagged unreliable); :func:`locate_ground_shared` estimates one Gamma for
the floor from all positions of a session and refits each with it (the method that meets
the 2D/3D targets on ground-bounce scenes; it needs amplitudes).
"""

import math
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from . import doa

TWO_PI = 2.0 * math.pi
METHODS_2D = ("equating", "conic", "double_doa")


@dataclass
class Estimate:
    """A multistatic position estimate. ``xyz`` metres (input frame), ``cov`` 3x3 (m^2, from
    the read scatter propagated through the solver), ``s``, ``q``, ``psi`` local frame."""

    xyz: np.ndarray
    method: str
    s: float
    q: float
    psi: float = 0.0
    cov: Optional[np.ndarray] = None
    ambiguous: bool = False
    reliable: bool = True
    n_candidates: int = 1
    runtime_s: float = 0.0
    notes: str = ""
    gamma: Optional[complex] = None   # fitted floor reflection coefficient (ground methods)


class Geometry:
    """Receiver/emitter layout and its local frame.

    ``tx_xyz``: (3,) emitter; ``rx_xyz``: (M, 3), M = 3 (2D) or 4 (3D), Rx1..Rx3 collinear
    (tolerance ``tol_m``); ``front``: direction the antennas face (default ``z x u``).
    """

    def __init__(self, tx_xyz, rx_xyz, wavelength: float, front=None, tol_m: float = 5e-3):
        rx = np.atleast_2d(np.asarray(rx_xyz, dtype=float))
        if rx.shape[1] == 2:
            rx = np.column_stack([rx, np.zeros(len(rx))])
        tx = doa.as_xyz(tx_xyz)
        if rx.shape[0] < 3:
            raise ValueError("Geometry: need at least three receivers")
        self.rx, self.tx, self.wavelength = rx, tx, float(wavelength)
        u = rx[1] - rx[0]
        if np.linalg.norm(u) <= 0:
            raise ValueError("Geometry: Rx1 and Rx2 coincide")
        u = u / np.linalg.norm(u)
        if front is None:
            f = np.cross([0.0, 0.0, 1.0], u)
            if np.linalg.norm(f) < 1e-9:
                f = np.array([0.0, 1.0, 0.0])
        else:
            f = doa.as_xyz(front)
        f = f - np.dot(f, u) * u
        if np.linalg.norm(f) < 1e-9:
            raise ValueError("Geometry: front direction parallel to the receiver line")
        self.u, self.n = u, f / np.linalg.norm(f)
        self.w = np.cross(self.u, self.n)
        loc = self.to_local(rx)
        for i in (2,):
            off = math.hypot(loc[i, 1], loc[i, 2])
            if off > tol_m:
                raise ValueError(f"Geometry: Rx{i + 1} is {off * 100:.1f} cm off the Rx1-Rx2 line")
        tl = self.to_local(tx[None, :])[0]
        self.tx_off_axis = math.hypot(tl[1], tl[2])
        self.s_rx = loc[:, 0]
        self.loc = loc
        self.s_tx = tl[0]
        if abs(self.s_rx[1] - self.s_rx[0]) >= self.wavelength / 2:
            raise ValueError("Geometry: Rx1-Rx2 spacing must be < lambda/2 (EllDoA pair)")

    @property
    def is_3d(self) -> bool:
        return self.rx.shape[0] >= 4

    def to_local(self, p: np.ndarray) -> np.ndarray:
        d = np.atleast_2d(p) - self.rx[0]
        return np.column_stack([d @ self.u, d @ self.n, d @ self.w])

    def to_global(self, s: float, q: float, psi: float = 0.0) -> np.ndarray:
        return self.rx[0] + s * self.u + q * (math.cos(psi) * self.n + math.sin(psi) * self.w)


# ------------------------------------------------------------------ inputs
def phase_differences(phases: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(dphi, sigma): circular-mean phase difference of every receiver to Rx1 (rad, in
    [-pi, pi), dphi[0] = 0) over simultaneous reads ``phases`` (N, M), and the standard
    error of each mean (rad, from the circular spread, >= 1e-4)."""
    ph = np.atleast_2d(np.asarray(phases, dtype=float))
    z = np.exp(1j * (ph - ph[:, :1]))
    m = z.mean(axis=0)
    R = np.clip(np.abs(m), 1e-12, 1.0)
    circ_std = np.sqrt(-2.0 * np.log(R))
    se = np.maximum(circ_std / math.sqrt(ph.shape[0]), 1e-4)
    se[0] = 0.0
    return np.angle(m), se


def _candidates(dphi: float, baseline: float, lam: float) -> np.ndarray:
    """All path differences lambda (dphi/2pi + n) with |D| <= baseline (metres)."""
    base = lam * dphi / TWO_PI
    nmax = int(math.ceil(baseline / lam)) + 1
    D = base + lam * np.arange(-nmax, nmax + 1)
    return D[np.abs(D) <= baseline + 1e-12]


def _pick(cands: List[Tuple[float, float, dict]], q_window) -> Tuple[Optional[Tuple[float, float, dict]], int]:
    """Keep candidates (s, q, info) with q in the window; the one nearest its centre."""
    ok = [c for c in cands if q_window[0] <= c[1] <= q_window[1] and math.isfinite(c[1])]
    if not ok:
        return None, 0
    mid = 0.5 * (q_window[0] + q_window[1])
    ok.sort(key=lambda c: abs(c[1] - mid))
    return ok[0], len(ok)


# ------------------------------------------------------------------ method 3: equating
def hyperbolas_intersection(s1: float, s2: float, s3: float, D2: float, D3: float) -> Tuple[float, float]:
    """Closed-form (s, q) with d2 - d1 = D2, d3 - d1 = D3 for receivers on the axis at s_i.

    From d_i^2 - d_1^2 = s_i^2 - s_1^2 - 2 s (s_i - s_1) = 2 d_1 D_i + D_i^2:
    ``2 (s_i - s_1) s + 2 D_i d_1 = s_i^2 - s_1^2 - D_i^2`` (i = 2, 3). NaN q if no solution.
    """
    A = np.array([[2 * (s2 - s1), 2 * D2], [2 * (s3 - s1), 2 * D3]])
    b = np.array([s2 ** 2 - s1 ** 2 - D2 ** 2, s3 ** 2 - s1 ** 2 - D3 ** 2])
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    if abs(det) < 1e-15:
        return float("nan"), float("nan")
    s = (b[0] * A[1, 1] - A[0, 1] * b[1]) / det
    d1 = (A[0, 0] * b[1] - b[0] * A[1, 0]) / det
    q2 = d1 ** 2 - (s - s1) ** 2
    if d1 <= 0 or d1 + D2 <= 0 or d1 + D3 <= 0 or q2 <= 0:
        return float(s), float("nan")
    return float(s), math.sqrt(q2)


def _solve_equating(geom: Geometry, dphi: np.ndarray, q_window) -> Tuple[Optional[tuple], int]:
    s1, s2, s3 = geom.s_rx[:3]
    lam = geom.wavelength
    cands = []
    for D2 in _candidates(dphi[1], abs(s2 - s1), lam):
        for D3 in _candidates(dphi[2], abs(s3 - s1), lam):
            s, q = hyperbolas_intersection(s1, s2, s3, D2, D3)
            cands.append((s, q, {"D2": D2, "D3": D3}))
    return _pick(cands, q_window)


# ------------------------------------------------------------------ method 2: double DoA
def _solve_double_doa(geom: Geometry, dphi: np.ndarray, q_window) -> Tuple[Optional[tuple], int]:
    s1, s2, s3 = geom.s_rx[:3]
    lam = geom.wavelength
    sgn12 = 1.0 if s2 > s1 else -1.0
    # EllDoA on Rx1 (A) - Rx2 (B): phi_A - phi_B = -dphi[1]; theta towards B
    th12 = doa.elldoa_closed_form(-dphi[1] % TWO_PI, 0.0, abs(s2 - s1), lam)
    dir12 = np.array([sgn12 * math.sin(th12), math.cos(th12)])
    m12 = np.array([0.5 * (s1 + s2), 0.0])
    m23 = np.array([0.5 * (s2 + s3), 0.0])
    b23 = abs(s3 - s2)
    sgn23 = 1.0 if s3 > s2 else -1.0
    cands = []
    # Rx2 (A) - Rx3 (B): d_A - d_B = D2 - D3 = lambda ((dphi2 - dphi3)/2pi + n)
    for Dab in _candidates(doa.wrap_pi(dphi[1] - dphi[2]), b23, lam):
        th = math.asin(max(-1.0, min(1.0, Dab / b23)))
        dir23 = np.array([sgn23 * math.sin(th), math.cos(th)])
        M = np.column_stack([dir12, -dir23])
        if abs(np.linalg.det(M)) < 1e-12:
            continue
        t = np.linalg.solve(M, m23 - m12)
        if t[0] <= 0 or t[1] <= 0:
            continue
        p = m12 + t[0] * dir12
        cands.append((float(p[0]), float(p[1]), {"theta12": th12, "theta23": th}))
    return _pick(cands, q_window)


# ------------------------------------------------------------------ method 1: conic
def _conic_point(geom: Geometry, phi: np.ndarray, c: float, k_max: int):
    """Rx1/Rx2 ellipse intersections for common shift c and their Rx3 residual (metres)."""
    lam = geom.wavelength
    s1, s2, s3 = geom.s_rx[:3]
    L1 = doa.ellipse_axes(phi[0], lam, k_max) + c
    L2 = doa.ellipse_axes(phi[1], lam, k_max) + c
    pts = doa.ellipse_pair_intersections(geom.s_tx, s1, s2, L1, L2)
    if not pts.size:
        return pts, np.zeros(0)
    L3 = lam * (np.mod(phi[2], TWO_PI) / TWO_PI) + c
    tot = np.hypot(pts[:, 0] - geom.s_tx, pts[:, 1]) + np.hypot(pts[:, 0] - s3, pts[:, 1])
    res = (tot - L3 + lam / 2) % lam - lam / 2
    return pts, res


def _solve_conic(geom: Geometry, dphi: np.ndarray, q_window, k_max: int = 15,
                 n_shift: int = 48) -> Tuple[Optional[tuple], int]:
    if geom.tx_off_axis > 5e-3:
        raise ValueError("conic method: the emitter must lie on the receiver line")
    lam = geom.wavelength
    phi = np.mod(dphi, TWO_PI)  # per-receiver phases relative to Rx1 (common phase absorbed in c)
    shifts = lam * np.arange(n_shift) / n_shift
    best = []  # (|res|, c, s, q)
    for c in shifts:
        pts, res = _conic_point(geom, phi, c, k_max)
        if not pts.size:
            continue
        ok = (pts[:, 1] >= q_window[0]) & (pts[:, 1] <= q_window[1])
        for j in np.flatnonzero(ok):
            best.append((abs(res[j]), c, pts[j, 0], pts[j, 1], res[j]))
    if not best:
        return None, 0
    best.sort(key=lambda b: b[0])
    # refine the best few grid hits: follow the intersection point as c moves and find the
    # root of the Rx3 residual (the three ellipses concur there)
    out = []
    step = lam / n_shift
    for _, c0, s0, q0, _r in best[:6]:
        def f(c, s_ref=s0, q_ref=q0):
            pts, res = _conic_point(geom, phi, c, k_max)
            if not pts.size:
                return None
            j = int(np.argmin(np.hypot(pts[:, 0] - s_ref, pts[:, 1] - q_ref)))
            return res[j], pts[j]
        lo, hi = c0 - step, c0 + step
        flo, fhi = f(lo), f(hi)
        if flo is None or fhi is None or flo[0] * fhi[0] > 0 or abs(flo[0] - fhi[0]) > lam / 4:
            continue
        for _ in range(40):  # bisection on the common shift
            mid = 0.5 * (lo + hi)
            fm = f(mid)
            if fm is None:
                break
            if fm[0] * flo[0] <= 0:
                hi, fhi = mid, fm
            else:
                lo, flo = mid, fm
        fm = f(0.5 * (lo + hi))
        if fm is not None and abs(fm[0]) < 1e-4:
            p = fm[1]
            if q_window[0] <= p[1] <= q_window[1]:
                out.append((float(p[0]), float(p[1]), {"shift": 0.5 * (lo + hi)}))
    # distinct concurrency points (1 cm apart) are genuine ambiguities
    uniq = []
    for c in out:
        if all(math.hypot(c[0] - u[0], c[1] - u[1]) > 0.01 for u in uniq):
            uniq.append(c)
    return _pick(uniq, q_window)


# ------------------------------------------------------------------ 3D: the fourth receiver
def _solve_psi(geom: Geometry, s: float, q: float, dphi4: float, z_window=None) -> Tuple[Optional[float], int]:
    """Angle psi on the half circle (radius q about the axis at s) that matches the Rx4
    path difference D4 = d4 - d1: closed form from
    ``d4^2 = (s - s4)^2 + q^2 + a4^2 + c4^2 - 2 q (a4 cos psi + c4 sin psi)``."""
    lam = geom.wavelength
    s1 = geom.s_rx[0]
    s4, a4, c4 = geom.loc[3]
    R4 = math.hypot(a4, c4)
    if R4 < 1e-6:
        raise ValueError("Geometry: Rx4 must be off the receiver line")
    ph4 = math.atan2(c4, a4)
    d1 = math.hypot(s - s1, q)
    base = float(np.linalg.norm(geom.rx[3] - geom.rx[0]))
    out = []
    for D4 in _candidates(dphi4, base, lam):
        d4 = d1 + D4
        if d4 <= 0:
            continue
        K = ((s - s4) ** 2 + q ** 2 + a4 ** 2 + c4 ** 2 - d4 ** 2) / (2 * q * R4)
        if abs(K) > 1.0 + 0.05:
            continue
        acos = math.acos(max(-1.0, min(1.0, K)))
        for psi in (ph4 + acos, ph4 - acos):
            psi = (psi + math.pi) % TWO_PI - math.pi
            if math.cos(psi) <= 0:      # behind the antennas
                continue
            if z_window is not None:
                z = geom.to_global(s, q, psi)[2]
                if not (z_window[0] <= z <= z_window[1]):
                    continue
            out.append(psi)
    if not out:
        return None, 0
    out.sort(key=abs)
    return out[0], len(out)


# ------------------------------------------------------------------ public API
_SOLVERS = {"equating": _solve_equating, "double_doa": _solve_double_doa, "conic": _solve_conic}


def _solve_sq(geom, dphi, method, q_window):
    try:
        solver = _SOLVERS[method]
    except KeyError:
        raise ValueError(f"unknown multistatic method {method!r} (use {', '.join(METHODS_2D)})")
    return solver(geom, dphi, q_window)


def _position(geom, dphi, method, q_window, z_window):
    """(xyz, s, q, psi, n_candidates) or None."""
    best, nc = _solve_sq(geom, dphi, method, q_window)
    if best is None:
        return None
    s, q, _info = best
    psi = 0.0
    if geom.is_3d:
        psi, n4 = _solve_psi(geom, s, q, dphi[3], z_window)
        if psi is None:
            return None
        nc = max(nc, n4)
    return geom.to_global(s, q, psi), s, q, psi, nc



def _checked_phases(phases, geom: "Geometry", who: str) -> np.ndarray:
    """``phases`` as a finite (N, M) float array with one column per receiver of ``geom``."""
    ph = np.atleast_2d(np.asarray(phases, dtype=float))
    if ph.shape[1] != geom.rx.shape[0]:
        raise ValueError(f"{who}: phases have {ph.shape[1]} receivers, geometry {geom.rx.shape[0]}")
    if not np.all(np.isfinite(ph)):
        raise ValueError(f"{who}: phases contain NaN/Inf")
    return ph

def locate(phases: np.ndarray, geom: Geometry, method: str = "equating",
           q_window: Tuple[float, float] = (0.3, 3.0), z_window=None,
           with_cov: bool = True) -> Estimate:
    """Locate one tag from simultaneous calibrated "+" phases ``phases`` (N reads, M rx).

    2D with three receivers (tag in the plane of the receiver line and the front normal),
    3D with four. ``q_window``: allowed distance from the receiver axis (m), which resolves
    the integer ambiguities; ``z_window``: optional (zmin, zmax) for 3D. Returns an
    :class:`Estimate` (``reliable`` False and NaN position when no candidate is valid).
    """
    t0 = time.perf_counter()
    ph = _checked_phases(phases, geom, "locate")
    dphi, se = phase_differences(ph)
    sol = _position(geom, dphi, method, q_window, z_window)
    if sol is None:
        nan = np.full(3, np.nan)
        return Estimate(nan, method, float("nan"), float("nan"), reliable=False, n_candidates=0,
                        runtime_s=time.perf_counter() - t0, notes="no solution inside the search window")
    xyz, s, q, psi, nc = sol
    cov = _covariance(geom, dphi, se, method, q_window, z_window, xyz) if with_cov else None
    reliable = nc == 1 and cov is not None and np.all(np.isfinite(cov))
    notes = "" if nc == 1 else f"{nc} candidates in the window"
    return Estimate(xyz, method, s, q, psi, cov, ambiguous=nc > 1, reliable=reliable,
                    n_candidates=nc, runtime_s=time.perf_counter() - t0, notes=notes)


def _covariance(geom, dphi, se, method, q_window, z_window, xyz) -> Optional[np.ndarray]:
    """Linearised covariance: numerical Jacobian of the position w.r.t. the phase
    differences (the same branch kept), times their standard errors."""
    M = len(dphi)
    J = np.zeros((3, M - 1))
    for i in range(1, M):
        h = max(1e-3, 0.1 * se[i])
        d = dphi.copy()
        d[i] += h
        sol = _position(geom, d, method, q_window, z_window)
        if sol is None or np.linalg.norm(sol[0] - xyz) > 0.2:
            return None
        J[:, i - 1] = (sol[0] - xyz) / h
    S = np.diag(se[1:] ** 2)
    return J @ S @ J.T


def doa_pair(phases: np.ndarray, delta_x: float, wavelength: float, method: str = "elldoa",
             x_tx: Optional[float] = None, amplitudes: Optional[np.ndarray] = None) -> float:
    """DoA (rad, signed towards Rx2) of the Rx1-Rx2 pair from simultaneous phases (N, 2).

    ``method``: ``elldoa`` (Theorem 4.1 on the circular-mean difference), ``elldoa_ellipses``
    (ellipse intersections averaged, eq. 4.27; ``x_tx`` = emitter's axial coordinate with
    Rx1 at 0, Rx2 at +delta_x) or ``music``.
    """
    ph = np.atleast_2d(np.asarray(phases, dtype=float))
    if method == "elldoa":
        return doa.elldoa_from_reads(ph[:, 0], ph[:, 1], delta_x, wavelength)
    if method == "elldoa_ellipses":
        d = doa.phase_difference(ph[:, 1], ph[:, 0])
        th, _ = doa.elldoa_ellipses(0.0, d, -0.5 if x_tx is None else x_tx, 0.0, delta_x, wavelength)
        return th
    if method == "music":
        amp = (None, None) if amplitudes is None else (amplitudes[:, 0], amplitudes[:, 1])
        return doa.music_doa(doa.snapshots_from_phases(ph[:, 0], ph[:, 1], *amp), delta_x, wavelength)
    raise ValueError(f"unknown DoA method {method!r} (use elldoa, elldoa_ellipses, music)")


# ------------------------------------------------------------------ ground-aware ML (ground.py)
GROUND_METHODS = ("ground", "ground_shared")


def _ground_param_map(geom: Geometry):
    """(to_xyz, lower, upper) helpers for the ground fit: 2D (s, q), 3D (s, q, psi)."""
    if geom.is_3d:
        return (lambda v: geom.to_global(v[0], v[1], v[2])), 3
    return (lambda v: geom.to_global(v[0], v[1], 0.0)), 2


def _ground_bounds(geom: Geometry, q_window) -> Tuple[np.ndarray, np.ndarray]:
    s_lo, s_hi = float(np.min(geom.s_rx)) - 3.0, float(np.max(geom.s_rx)) + 3.0
    if geom.is_3d:
        return (np.array([s_lo, q_window[0], -0.5 * math.pi]),
                np.array([s_hi, q_window[1], 0.5 * math.pi]))
    return np.array([s_lo, q_window[0]]), np.array([s_hi, q_window[1]])


def _closed_form_starts(geom: Geometry, ph: np.ndarray, q_window, z_window) -> List[np.ndarray]:
    """Position parameters of the three closed-form estimates (those with a solution)."""
    starts = []
    for m in METHODS_2D:
        if m == "conic" and geom.tx_off_axis > 5e-3:
            continue
        e = locate(ph, geom, m, q_window=q_window, z_window=z_window, with_cov=False)
        if np.all(np.isfinite(e.xyz)):
            starts.append(np.array([e.s, e.q, e.psi]) if geom.is_3d else np.array([e.s, e.q]))
    return starts


def _ground_estimate(geom: Geometry, problem, starts, q_window, z_window, method: str, t0: float,
                     gamma_note: str = "") -> Estimate:
    from . import ground as gr
    lo, hi = _ground_bounds(geom, q_window)
    f = gr.fit(problem, starts, lo, hi)
    if f is None or (z_window is not None and not (z_window[0] <= f.xyz[2] <= z_window[1])):
        nan = np.full(3, np.nan)
        return Estimate(nan, method, float("nan"), float("nan"), reliable=False, n_candidates=0,
                        runtime_s=time.perf_counter() - t0, notes="ground fit: no solution inside the window")
    pos, g = problem.split(f.params)
    npos = len(pos)
    cov = None
    try:
        cp = np.linalg.pinv(f.jac.T @ f.jac)[:npos, :npos]
        to_xyz = problem.to_xyz
        Jx = np.zeros((3, npos))
        for j in range(npos):
            d = np.zeros(npos)
            d[j] = 1e-6
            Jx[:, j] = (to_xyz(pos + d) - to_xyz(pos - d)) / 2e-6
        cov = Jx @ cp @ Jx.T
    except np.linalg.LinAlgError:
        cov = None
    chi2 = 2.0 * f.cost
    note = f"Gamma {g.real:+.2f}{g.imag:+.2f}j{gamma_note}; chi2 {chi2:.1f} ({f.n_dof} dof)"
    if f.n_distinct > 1:
        note += f"; {f.n_distinct} distinct minima"
    unphysical = abs(g) > problem.model.gamma_max * 1.0001
    if unphysical:
        note += "; |Gamma| beyond the bound (unphysical fit)"
    if f.n_dof <= 0:
        note += "; exactly determined (free Gamma with 3 receivers): not checkable, prefer ground_shared"
    reliable = bool(f.n_distinct == 1 and not unphysical and f.n_dof > 0
                    and cov is not None and np.all(np.isfinite(cov)))
    return Estimate(f.xyz, method, float(pos[0]), float(pos[1]), float(pos[2]) if geom.is_3d else 0.0,
                    cov, ambiguous=f.n_distinct > 1, reliable=reliable, n_candidates=f.n_distinct,
                    runtime_s=time.perf_counter() - t0, notes=note, gamma=g)


def locate_ground(phases: np.ndarray, geom: Geometry, amplitudes: Optional[np.ndarray] = None,
                  tone_xyz=None, model=None, gamma: Optional[complex] = None,
                  q_window: Tuple[float, float] = (0.3, 3.0), z_window=None,
                  extra_starts: Sequence[np.ndarray] = ()) -> Estimate:
    """Ground-aware ML position of one tag (see :mod:`ground`): the floor plane is known,
    its reflection coefficient Gamma is fitted (or given as ``gamma``, e.g. the shared value
    from :func:`locate_ground_shared`) together with the position, on the calibrated "+"
    phases (N, M) and, if given, the amplitudes (N, M, linear; they carry most of the
    information about Gamma: with phases only and a free Gamma the 2D problem is
    underdetermined). ``tone_xyz``: the calibration tone's position (its floor bounce is
    then modelled instead of biasing the offsets). Starts: the three closed-form estimates
    plus ``extra_starts`` (position parameters: 2D (s, q), 3D (s, q, psi))."""
    from . import ground as gr
    t0 = time.perf_counter()
    ph = _checked_phases(phases, geom, "locate_ground")
    model = gr.GroundModel() if model is None else model
    obs = gr.observations(ph, amplitudes)
    to_xyz, _ = _ground_param_map(geom)
    problem = gr.GroundProblem(geom.rx, geom.wavelength, obs, model, to_xyz, tone_xyz, gamma)
    starts = _closed_form_starts(geom, ph, q_window, z_window) + [np.asarray(s, float) for s in extra_starts]
    method = "ground" if gamma is None else "ground_shared"
    return _ground_estimate(geom, problem, starts, q_window, z_window, method, t0)


def locate_ground_shared(phases: Sequence[np.ndarray], geom: Geometry,
                         amplitudes: Optional[Sequence[np.ndarray]] = None, tone_xyz=None, model=None,
                         q_window: Tuple[float, float] = (0.3, 3.0), z_window=None,
                         n_rounds: int = 2, free: Optional[Sequence[Estimate]] = None
                         ) -> Tuple[List[Estimate], complex]:
    """Several tag positions seen over one floor: fit each with a free Gamma
    (:func:`locate_ground`), take the robust common Gamma (:func:`ground.shared_gamma`, the
    geometric median over positions), refit every position with that Gamma fixed
    (starting from its free fit and the closed forms) and repeat ``n_rounds`` times with the
    Gamma re-estimated from free fits started at the refined positions. Uses only the
    measurements of these positions. ``free``: the free-Gamma estimates if already computed
    (their runtime is then not counted). Returns (estimates, Gamma). Runtime per estimate
    is the shared stage's time divided by the number of positions."""
    from . import ground as gr
    t0 = time.perf_counter()
    P = len(phases)
    amps = [None] * P if amplitudes is None else list(amplitudes)
    if free is None:
        free = [locate_ground(phases[p], geom, amps[p], tone_xyz, model, None, q_window, z_window)
                for p in range(P)]
    G = gr.shared_gamma([e.gamma for e in free if e.gamma is not None])
    est = free
    for r in range(max(1, n_rounds)):
        new = []
        for p in range(P):
            prev = est[p]
            extra = []
            if np.all(np.isfinite(prev.xyz)):
                extra.append(np.array([prev.s, prev.q, prev.psi]) if geom.is_3d else np.array([prev.s, prev.q]))
            new.append(locate_ground(phases[p], geom, amps[p], tone_xyz, model, G, q_window, z_window,
                                     extra_starts=extra))
        est = new
        if r + 1 < n_rounds:
            gam = []
            for p in range(P):
                e = est[p]
                if not np.all(np.isfinite(e.xyz)):
                    continue
                obs = gr.observations(np.atleast_2d(phases[p]), amps[p])
                to_xyz, _ = _ground_param_map(geom)
                prob = gr.GroundProblem(geom.rx, geom.wavelength, obs,
                                        gr.GroundModel() if model is None else model, to_xyz, tone_xyz)
                lo, hi = _ground_bounds(geom, q_window)
                st = np.array([e.s, e.q, e.psi]) if geom.is_3d else np.array([e.s, e.q])
                f = gr.fit(prob, [st], lo, hi, extra_gamma_starts=(G,))
                if f is not None:
                    gam.append(f.gamma)
            G = gr.shared_gamma(gam)
    share = (time.perf_counter() - t0) / max(P, 1)
    for e in est:
        e.runtime_s = share
        e.notes += f"; shared over {P} positions"
    return est, G
