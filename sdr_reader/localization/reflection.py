"""Reflection-aware monostatic localization (seed ch. 3): LoS and K-path grid models,
known-wall group-sparse solve, and joint wall + tag search.

Conventions
-----------
* 2D, metres. Reader (antenna) positions ``reader`` (N, 2); carrier frequencies ``freqs``
  (M,) Hz; measurement order i = n M + m (seed eq. 3.16: frequency fastest).
* Measurements (eq. 3.28): ``y = amplitude * exp(-j phi)`` with ``phi`` the "+"-convention
  phase (grows with distance, Impinj) and amplitude from RSSI in linear units (1 when RSSI
  is absent). The model's columns carry ``exp(-j 2 pi (path length) / lambda)``.
* A wall is an infinite line (:class:`Wall`); the image of a point P is its mirror V and
  ``d_r = |T - V|`` (eq. 3.7 for a wall x = x_w).
* Paths (round trip reader -> point -> reader), with the path loss of eq. 3.1-3.9 (u = 2):
  order 0 (LoS, eq. 3.4):  ``(lambda / 4 pi d0)^2 exp(-j 4 pi d0 / lambda)``;
  order 1 (eq. 3.6):       ``(lambda / 4 pi)^2 / (d0 d_r) exp(-j 2 pi (d0 + d_r) / lambda)``;
  order 2 (eq. 3.9):       ``(lambda / 4 pi d_r)^2 exp(-j 4 pi d_r / lambda)``.
  Each is scaled by the constant ``(4 pi d_ref / lambda0)^2`` so entries are O(1) (the
  scale is absorbed by the unknown complex reflectivities).
* ``orders``: the reflection orders in the model besides LoS, e.g. (1,) is the seed's
  "K = 2, 1st order", (2,) "K = 2, 2nd order", (1, 2) is K = 3, () is LoS only (K = 1).
"""

import math
import time
from dataclasses import dataclass, field, replace
from typing import List, Optional, Sequence, Tuple

import numpy as np
from scipy.optimize import minimize

from . import sparsa

C_LIGHT = 299_792_458.0
TWO_PI = 2.0 * math.pi
D_REF = 1.0


@dataclass(frozen=True)
class Wall:
    """Infinite wall line through ``point`` (x0, y0) with direction ``angle_rad`` from +x
    (counter-clockwise). ``normal`` = (sin a, -cos a); :meth:`shifted` moves it along it."""

    point: Tuple[float, float]
    angle_rad: float

    @property
    def normal(self) -> np.ndarray:
        return np.array([math.sin(self.angle_rad), -math.cos(self.angle_rad)])

    def image(self, p: np.ndarray) -> np.ndarray:
        """Mirror images of points (..., 2)."""
        p = np.asarray(p, dtype=float)
        n = self.normal
        d = (p - np.asarray(self.point)) @ n
        return p - 2.0 * d[..., None] * n

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, dtype=float) - np.asarray(self.point)) @ self.normal

    def shifted(self, t: float, dangle: float = 0.0) -> "Wall":
        """The wall moved by ``t`` metres along its normal and rotated by ``dangle`` rad about
        the moved point."""
        p = np.asarray(self.point) + t * self.normal
        return Wall((float(p[0]), float(p[1])), self.angle_rad + dangle)

    def distance_to(self, other: "Wall", at: np.ndarray) -> float:
        """|signed distance| between the two walls, measured at point ``at`` (metres)."""
        return float(abs(self.signed_distance(at) - other.signed_distance(at)))


# ------------------------------------------------------------------ measurement model
def measurements(phase_plus, amplitude=None) -> np.ndarray:
    """y = amplitude * exp(-j phi) (eq. 3.28); ``phase_plus`` (N, M) or (N,), rad."""
    ph = np.asarray(phase_plus, dtype=float)
    amp = np.ones_like(ph) if amplitude is None else np.asarray(amplitude, dtype=float)
    return (amp * np.exp(-1j * ph)).ravel()


def _lam(freqs) -> np.ndarray:
    return C_LIGHT / np.atleast_1d(np.asarray(freqs, dtype=float))


def path_columns(reader: np.ndarray, freqs, points: np.ndarray, wall: Optional[Wall],
                 order: int) -> np.ndarray:
    """(N M, P) model matrix A^(order) for grid ``points`` (P, 2) (see module conventions)."""
    T = np.atleast_2d(np.asarray(reader, dtype=float))
    Pp = np.atleast_2d(np.asarray(points, dtype=float))
    lam = _lam(freqs)
    scale = (4 * math.pi * D_REF / lam[0]) ** 2
    d0 = np.linalg.norm(T[:, None, :] - Pp[None, :, :], axis=-1)                    # (N, P)
    if order == 0:
        L, amp = 2 * d0, 1.0 / d0 ** 2
    else:
        if wall is None:
            raise ValueError("path_columns: reflection orders need a wall")
        dr = np.linalg.norm(T[:, None, :] - wall.image(Pp)[None, :, :], axis=-1)
        if order == 1:
            L, amp = d0 + dr, 1.0 / (d0 * dr)
        elif order == 2:
            L, amp = 2 * dr, 1.0 / dr ** 2
        else:
            raise ValueError("path_columns: order must be 0, 1 or 2")
    # (N, M, P): frequency fastest in the row index
    A = (amp[:, None, :] * (lam[None, :, None] / (4 * math.pi)) ** 2 * scale
         * np.exp(-1j * TWO_PI * L[:, None, :] / lam[None, :, None]))
    return A.reshape(T.shape[0] * lam.size, Pp.shape[0])


def model_matrix(reader, freqs, points, wall: Optional[Wall], orders: Sequence[int] = (1,),
                 normalize: bool = True) -> np.ndarray:
    """The stacked matrix A~(w) = [A^(0) A^(k1) ...] (eq. 3.23), shape (N M, P K).

    ``normalize``: scale every column to unit norm. The path loss still shapes each column
    along the track, but near grid points no longer get a smaller l2,1 price than far ones
    (with raw path loss the penalty favours the grid points nearest the reader: this is
    the seed's problem with a column-norm-weighted l2,1 penalty, which localizes better).
    """
    blocks = [path_columns(reader, freqs, points, None, 0)]
    blocks += [path_columns(reader, freqs, points, wall, k) for k in orders]
    A = np.hstack(blocks)
    if normalize:
        A /= np.maximum(np.linalg.norm(A, axis=0), 1e-300)[None, :]
    return A


def round_trip_channel(reader, tag, wavelength: float, wall: Optional[Wall] = None,
                       gamma: float = -0.5) -> np.ndarray:
    """Simulation channel (localization.md): one-way h = e^{-jk d0}/d0 + Gamma e^{-jk d1}/d1
    via the wall image, round trip h^2 (which holds the LoS, first- and second-order terms).
    ``reader`` (N, 2), ``tag`` (2,); returns (N,) complex."""
    T = np.atleast_2d(np.asarray(reader, dtype=float))
    p = np.asarray(tag, dtype=float)
    k = TWO_PI / wavelength
    d0 = np.linalg.norm(T - p, axis=1)
    h = np.exp(-1j * k * d0) / d0
    if wall is not None and gamma != 0.0:
        d1 = np.linalg.norm(T - wall.image(p), axis=1)
        h = h + gamma * np.exp(-1j * k * d1) / d1
    return h * h


def grid_points(xmin: float, xmax: float, ymin: float, ymax: float, step: float) -> np.ndarray:
    """(P, 2) regular grid over [xmin, xmax] x [ymin, ymax] (metres), y varying fastest."""
    xs = np.arange(xmin, xmax + step / 2, step)
    ys = np.arange(ymin, ymax + step / 2, step)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel()])


# ------------------------------------------------------------------ solves
@dataclass
class ReflectionFit:
    """Result of a grid solve (+ optional continuous refinement).

    ``xy``: tag estimate (m); ``grid_xy``: the grid peak; ``wall``: the wall used/estimated;
    ``objective``: the SpaRSA objective (eq. 3.25) at the grid solution; ``residual``:
    relative LS residual ||y - B b|| / ||y|| of the refined K-path fit; ``path_power``:
    fraction of the fitted power in each path (LoS first)."""

    xy: np.ndarray
    grid_xy: np.ndarray
    wall: Optional[Wall]
    orders: Tuple[int, ...]
    objective: float
    residual: float
    path_power: np.ndarray
    n_iter: int = 0
    runtime_s: float = 0.0
    n_solves: int = 1
    history: List[Tuple[float, float]] = field(default_factory=list)


def _tau(y, reader, freqs, grid, tau_frac):
    A0 = model_matrix(reader, freqs, grid, None, ())
    return tau_frac * sparsa.tau_max(A0, y, 1)


def grid_solve(y, reader, freqs, grid, wall: Optional[Wall], orders: Sequence[int], tau: float,
               x0=None, max_iter: int = 150):
    """SpaRSA on the K-path model: returns (GroupSolution, peak index)."""
    orders = tuple(orders)
    A = model_matrix(reader, freqs, grid, wall, orders)
    sol = sparsa.sparsa_group(A, y, tau, K=1 + len(orders), x0=x0, max_iter=max_iter, tol=1e-6)
    return sol, int(np.argmax(sol.group_norms))


def concentrated_residual(xy, y, reader, freqs, wall: Optional[Wall], orders) -> Tuple[float, np.ndarray]:
    """min_b ||y - B(xy) b||^2 / ||y||^2 with B the K path columns at one point; (res, b)."""
    B = model_matrix(reader, freqs, np.asarray(xy, dtype=float)[None, :], wall, orders)
    b, *_ = np.linalg.lstsq(B, y, rcond=None)
    r = y - B @ b
    return float(np.vdot(r, r).real / np.vdot(y, y).real), b


def refine_point(xy0, y, reader, freqs, wall: Optional[Wall], orders, radius: float = 0.06):
    """Continuous refinement of the tag position (Nelder-Mead on the concentrated residual,
    kept within ``radius`` of the grid peak)."""
    xy0 = np.asarray(xy0, dtype=float)

    def f(v):
        if np.linalg.norm(v - xy0) > radius:
            return 10.0 + np.linalg.norm(v - xy0)
        return concentrated_residual(v, y, reader, freqs, wall, orders)[0]

    res = minimize(f, xy0, method="Nelder-Mead",
                   options={"xatol": 1e-4, "fatol": 1e-10, "initial_simplex":
                            np.array([xy0, xy0 + [0.01, 0], xy0 + [0, 0.01]])})
    return res.x, float(res.fun)


def peak_candidates(norms: np.ndarray, grid: np.ndarray, n: int = 5, sep: float = 0.1) -> List[int]:
    """Indices of the ``n`` largest group norms at least ``sep`` metres apart."""
    out: List[int] = []
    for i in np.argsort(norms)[::-1][: max(50 * n, 200)]:
        if norms[i] <= 0:
            break
        if all(np.linalg.norm(grid[i] - grid[j]) > sep for j in out):
            out.append(int(i))
            if len(out) == n:
                break
    return out or [int(np.argmax(norms))]


def _fit(y, reader, freqs, grid, wall, orders, tau, refine, t0, x0=None, n_solves=1, history=(),
         n_peaks: int = 5):
    sol, ip = grid_solve(y, reader, freqs, grid, wall, orders, tau, x0=x0)
    best = None
    for i in (peak_candidates(sol.group_norms, grid, n_peaks) if refine else [ip]):
        gxy = grid[i]
        xy, res = (refine_point(gxy, y, reader, freqs, wall, orders) if refine
                   else (gxy, concentrated_residual(gxy, y, reader, freqs, wall, orders)[0]))
        if best is None or res < best[2]:
            best = (gxy, xy, res)
    gxy, xy, res = best
    _, b = concentrated_residual(xy, y, reader, freqs, wall, orders)
    B = model_matrix(reader, freqs, np.asarray(xy)[None, :], wall, orders)
    pw = np.array([np.linalg.norm(B[:, k] * b[k]) ** 2 for k in range(len(b))])
    return ReflectionFit(np.asarray(xy), gxy, wall, tuple(orders), sol.objective, math.sqrt(res),
                         pw / max(pw.sum(), 1e-300), sol.n_iter, time.perf_counter() - t0,
                         n_solves, list(history))


def solve_los(y, reader, freqs, grid, tau_frac: float = 0.2, refine: bool = True) -> ReflectionFit:
    """LoS only (K = 1): the complex LASSO of eq. 3.21 with an l1 penalty, grid peak,
    then continuous refinement."""
    t0 = time.perf_counter()
    tau = _tau(y, reader, freqs, grid, tau_frac)
    return _fit(y, reader, freqs, grid, None, (), tau, refine, t0)


def solve_known_wall(y, reader, freqs, grid, wall: Wall, orders: Sequence[int] = (1,),
                     tau_frac: float = 0.2, refine: bool = True) -> ReflectionFit:
    """Known wall: group-sparse solve of eq. 3.25 on the K-path model; the few strongest
    group-norm peaks are refined continuously (concentrated K-path least squares) and the
    one with the smallest residual is the estimate."""
    t0 = time.perf_counter()
    tau = _tau(y, reader, freqs, grid, tau_frac)
    return _fit(y, reader, freqs, grid, wall, orders, tau, refine, t0)


def _refit_xy(xy0, y, reader, freqs, wall, orders, radius=0.1):
    """Tag position minimising the concentrated residual for a fixed wall (warm start)."""
    xy0 = np.asarray(xy0, dtype=float)

    def f(v):
        if np.linalg.norm(v - xy0) > radius:
            return 10.0
        return concentrated_residual(v, y, reader, freqs, wall, orders)[0]

    r = minimize(f, xy0, method="Nelder-Mead",
                 options={"xatol": 1e-4, "fatol": 1e-11, "initial_simplex":
                          np.array([xy0, xy0 + [0.005, 0], xy0 + [0, 0.005]])})
    return r.x, float(r.fun)


def joint_wall_tags(ys: Sequence[np.ndarray], readers: Sequence[np.ndarray], freqs,
                    grids: Sequence[np.ndarray], wall_ref: Wall, offsets: Sequence[float],
                    orders: Sequence[int] = (1, 2), angles: Sequence[float] = (0.0,),
                    n_random: int = 15, tau_frac: float = 0.2, seed: int = 0,
                    polish: bool = True, criterion: str = "residual") -> List[ReflectionFit]:
    """Joint wall + tag estimation (eq. 3.27) for one or more tags sharing one wall.

    Outer search over the wall, inner SpaRSA per tag. Candidate walls are
    ``wall_ref.shifted(t, da)`` for ``t`` in ``offsets`` (metres along the wall normal) and
    ``da`` in ``angles`` (rad): the coarse grid; then ``n_random`` random perturbations
    around the best (Gaussian, radius starting at the grid step, halved after every 4
    failures) are kept when they score better. A wall's score (``criterion``):
    ``"objective"`` — the SpaRSA objective of eq. 3.27 summed over tags; ``"residual"``
    (default) — the summed squared relative residual of each tag's continuous K-path fit at
    its best SpaRSA peaks, which separates walls far better. With ``polish``, the offset is
    then refined by a bounded 1-D minimisation (within one grid step) whose every evaluation
    re-fits each tag's position for that wall (alternating optimisation). tau is fixed per
    tag (from its LoS matrix) so objectives compare across walls. Returns one fit per tag,
    all with the same ``wall``.
    """
    from scipy.optimize import minimize_scalar

    if criterion not in ("residual", "objective"):
        raise ValueError("joint_wall_tag: criterion must be 'residual' or 'objective'")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    orders = tuple(orders)
    taus = [_tau(y, r, freqs, g, tau_frac) for y, r, g in zip(ys, readers, grids)]
    offsets = np.asarray(offsets, dtype=float)
    angles = np.asarray(angles, dtype=float)
    history: List[Tuple[float, float]] = []

    def score(t, da):
        w = wall_ref.shifted(t, da)
        fits = [_fit(y, r, freqs, g, w, orders, tau, criterion == "residual", t0)
                for y, r, g, tau in zip(ys, readers, grids, taus)]
        val = float(sum(f.residual ** 2 if criterion == "residual" else f.objective for f in fits))
        history.append((float(t), val))
        return val, fits

    best = None  # (score, t, da, fits)
    for da in angles:
        for t in offsets:
            v, fits = score(float(t), float(da))
            if best is None or v < best[0]:
                best = (v, float(t), float(da), fits)
    step_t = float(np.median(np.diff(np.sort(offsets)))) if offsets.size > 1 else 0.1
    step_a = float(np.median(np.diff(np.sort(angles)))) if angles.size > 1 else 0.0
    rt, ra, fails = step_t, step_a, 0
    for _ in range(n_random):
        t = best[1] + rt * rng.standard_normal()
        da = best[2] + ra * rng.standard_normal() if ra > 0 else best[2]
        v, fits = score(float(t), float(da))
        if v < best[0]:
            best = (v, float(t), float(da), fits)
            fails = 0
        else:
            fails += 1
            if fails % 4 == 0:
                rt, ra = rt / 2, ra / 2
    fits = best[3]
    wall = wall_ref.shifted(best[1], best[2])
    if polish:
        xys = [f.xy.copy() for f in fits]

        def total(t):
            w = wall_ref.shifted(float(t), best[2])
            return sum(_refit_xy(xy, y, r, freqs, w, orders)[1] for xy, y, r in zip(xys, ys, readers))

        r = minimize_scalar(total, bounds=(best[1] - step_t, best[1] + step_t), method="bounded",
                            options={"xatol": 2e-3})
        base = sum(f.residual ** 2 for f in fits)
        if r.fun <= base:
            wall = wall_ref.shifted(float(r.x), best[2])
            new = []
            for f, xy, y, rd in zip(fits, xys, ys, readers):
                p, res = _refit_xy(xy, y, rd, freqs, wall, orders)
                _, b = concentrated_residual(p, y, rd, freqs, wall, orders)
                B = model_matrix(rd, freqs, p[None, :], wall, orders)
                pw = np.array([np.linalg.norm(B[:, k] * b[k]) ** 2 for k in range(len(b))])
                new.append(replace(f, xy=np.asarray(p), wall=wall, residual=math.sqrt(res),
                                   path_power=pw / max(pw.sum(), 1e-300)))
            fits = new
    dt = time.perf_counter() - t0
    for f in fits:
        f.wall = wall
        f.n_solves = len(history)
        f.history = list(history)
        f.runtime_s = dt
    return fits


def joint_wall_tag(y, reader, freqs, grid, wall_ref: Wall, offsets: Sequence[float],
                   orders: Sequence[int] = (1, 2), angles: Sequence[float] = (0.0,),
                   n_random: int = 15, tau_frac: float = 0.2, seed: int = 0,
                   polish: bool = True, criterion: str = "residual") -> ReflectionFit:
    """:func:`joint_wall_tags` for a single tag."""
    return joint_wall_tags([y], [reader], freqs, [grid], wall_ref, offsets, orders, angles,
                           n_random, tau_frac, seed, polish, criterion)[0]
