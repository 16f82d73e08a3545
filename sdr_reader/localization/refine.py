"""Local maximum-likelihood refinement, per-tag covariance and quality score.

Model ("+" convention): phi_k = 2 pi d'_k(x) + theta_{g(k)} + n_k  (mod 2 pi), with
d'_k = 2 |a_k - x| / lam_k (distance in half wavelengths) and one unknown offset theta_g per
offset group (antenna chain or antenna x channel), n_k ~ N(0, sigma^2). The refinement solves

    min_{x, theta} sum_k rho( wrap(phi_k - 2 pi d'_k(x) - theta_{g(k)})^2 )

with wrap() to (-pi, pi] and a robust loss rho (soft-L1, scale ``f_scale`` rad: outliers and
theta/theta+pi flips lose their pull), starting from a particle estimate, with the offsets
as nuisance parameters (initialised in closed form: theta_g = arg sum_g e^{j(phi - 2 pi d')}).

Covariance: sigma_hat^2 (J^T J)^-1 from the Jacobian at the solution (Fisher information of
the Gaussian model with the offsets profiled), sigma_hat^2 = sum r^2 / (n - p). The position
block is returned (fixed axes get zero variance). Quality: the mean resultant length
|mean e^{j r_k}| of the residuals (1 = perfect fit, ~0 = the model explains nothing).

:func:`profile_loglik` is the offsets-profiled von Mises log-likelihood
sum_g |sum_{k in g} e^{j (phi_k - 2 pi d'_k(x))}| (the hologram), used for candidate search.
"""

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
from scipy.optimize import least_squares

from dsp.indexing import ix
from .reads import TWO_PI, TagProblem



def _position_cov(J: np.ndarray, r: np.ndarray, n_obs: int, n_params: int, free) -> np.ndarray:
    """3x3 position covariance (m^2) from a least-squares fit: s^2 (J^T J)^-1 restricted to the
    free position axes (the first ``sum(free)`` parameters), s^2 = RSS / (n_obs - n_params).
    NaN when J^T J is singular or ill-conditioned (cond >= 1e12)."""
    cov = np.full((3, 3), np.nan)
    s2 = float(np.sum(r * r)) / max(1, n_obs - n_params)
    try:
        jtj = J.T @ J
        if np.linalg.cond(jtj) < 1e12:
            idx = np.nonzero(free)[0]
            cfull = s2 * np.linalg.inv(jtj)
            cov = np.zeros((3, 3))
            cov[np.ix_(idx, idx)] = cfull[:len(idx), :len(idx)]
    except np.linalg.LinAlgError:
        pass
    return cov

def wrap(x: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - x, TWO_PI)


@dataclass
class RefineResult:
    """``x`` (3,) metres; ``theta`` per group (rad); ``cov`` (3x3, m^2); ``residual_rms`` (rad);
    ``quality`` in [0, 1]; ``loglik``: sum_k cos(r_k) (higher is better); ``success``."""

    x: np.ndarray
    theta: np.ndarray
    cov: np.ndarray
    residual_rms: float
    quality: float
    loglik: float
    success: bool
    n_params: int
    notes: List[str] = field(default_factory=list)


def model_cycles(prob: TagProblem, x: np.ndarray) -> np.ndarray:
    """d' = 2 |a_k - x| / lam_k for every read."""
    return 2.0 * np.linalg.norm(prob.xyz - x, axis=1) / prob.lam


def closed_form_offsets(prob: TagProblem, x: np.ndarray) -> np.ndarray:
    """Best offset per group at position x: theta_g = arg sum_{k in g} e^{j(phi_k - 2 pi d'_k)}."""
    if prob.fixed_offsets:
        return np.zeros(prob.n_groups)
    z = np.exp(1j * (prob.phase - TWO_PI * model_cycles(prob, x)))
    s = np.bincount(ix(prob.group), weights=z.real, minlength=prob.n_groups) + \
        1j * np.bincount(ix(prob.group), weights=z.imag, minlength=prob.n_groups)
    return np.mod(np.angle(s), TWO_PI)


def residuals(prob: TagProblem, x: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """wrap(phi - 2 pi d'(x) - theta_g), rad."""
    th = 0.0 if prob.fixed_offsets else theta[prob.group]
    return wrap(prob.phase - TWO_PI * model_cycles(prob, x) - th)


def profile_loglik(prob: TagProblem, pos: np.ndarray, block: int = 1 << 20) -> np.ndarray:
    """sum_g |sum_{k in g} e^{j(phi_k - 2 pi d'_k(p))}| / n for positions ``pos`` (M, 3)
    (offsets profiled; with known offsets the real part of the single coherent sum)."""
    pos = np.asarray(pos, dtype=np.float64)
    m = len(pos)
    origin = prob.xyz.mean(axis=0)
    a = (prob.xyz - origin).astype(np.float32)
    scale = (TWO_PI * 2.0 / prob.lam).astype(np.float32)
    ph = prob.phase.astype(np.float32)
    out = np.zeros(m)
    groups = np.unique(prob.group)
    nb = max(1, block // max(1, prob.n))
    for s in range(0, m, nb):
        p = (pos[s:s + nb] - origin).astype(np.float32)
        d2 = (np.sum(p * p, 1)[:, None] - 2.0 * p @ a.T + np.sum(a * a, 1)[None, :])
        np.maximum(d2, 0, out=d2)
        arg = ph - np.sqrt(d2) * scale
        cr, sr = np.cos(arg), np.sin(arg)
        if prob.fixed_offsets:
            out[s:s + nb] = cr.sum(axis=1)
            continue
        for g in groups:
            sel = prob.group == g
            out[s:s + nb] += np.hypot(cr[:, sel].sum(axis=1), sr[:, sel].sum(axis=1))
    return out / max(1, prob.n)


def refine_ml(prob: TagProblem, x0: np.ndarray, sigma_rad: float = 0.1, f_scale: Optional[float] = None,
              margin_m: float = 0.05, max_nfev: int = 60) -> RefineResult:
    """Local ML refinement from ``x0`` (see module doc). Free axes are those of ``prob.box``;
    the search is bounded to the box grown by ``margin_m``. ``f_scale``: soft-L1 scale (rad;
    default 3 sigma, at least 0.3)."""
    x0 = np.asarray(x0, dtype=np.float64).copy()
    free = prob.free
    nfree = int(free.sum())
    G = 0 if prob.fixed_offsets else prob.n_groups
    th0 = closed_form_offsets(prob, x0)
    lo, hi = prob.lo - margin_m, prob.hi + margin_m
    x0 = np.clip(x0, lo, hi)
    f_scale = f_scale or max(0.3, 3.0 * sigma_rad)

    def unpack(v):
        x = x0.copy()
        x[free] = v[:nfree]
        th = v[nfree:] if G else np.zeros(prob.n_groups)
        return x, th

    def fun(v):
        x, th = unpack(v)
        r = prob.phase - TWO_PI * model_cycles(prob, x)
        if G:
            r = r - th[prob.group]
        return wrap(r)

    def jac(v):
        x, _ = unpack(v)
        diff = x - prob.xyz
        d = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
        gx = -(TWO_PI * 2.0 / prob.lam / d)[:, None] * diff
        J = np.zeros((prob.n, nfree + G))
        J[:, :nfree] = gx[:, free]
        if G:
            J[np.arange(prob.n), nfree + prob.group] = -1.0
        return J

    v0 = np.concatenate([x0[free], th0[:G] if G else np.zeros(0)])
    # offsets: unbounded in principle; give generous bounds so least_squares accepts them
    lb = np.concatenate([lo[free], np.full(G, -np.inf)])
    ub = np.concatenate([hi[free], np.full(G, np.inf)])
    # keep the start strictly inside the bounds
    v0[:nfree] = np.clip(v0[:nfree], lb[:nfree] + 1e-9, ub[:nfree] - 1e-9)
    try:
        sol = least_squares(fun, v0, jac=jac, bounds=(lb, ub), loss="soft_l1", f_scale=f_scale,
                            max_nfev=max_nfev, x_scale="jac")
        v, ok = sol.x, bool(sol.success or sol.status > 0)
    except (ValueError, np.linalg.LinAlgError):
        v, ok = v0, False
    x, th = unpack(v)
    th = np.mod(th, TWO_PI)
    r = fun(v)
    J = jac(v)
    n_params = nfree + G
    cov = _position_cov(J, r, prob.n, n_params, free)
    q = float(np.abs(np.mean(np.exp(1j * r)))) if len(r) else 0.0
    return RefineResult(x, th, cov, float(np.sqrt(np.mean(r * r))) if len(r) else float("nan"), q,
                        float(np.sum(np.cos(r))), ok, n_params)


def loglik_at(prob: TagProblem, x: np.ndarray) -> float:
    """sum_k cos(r_k) with the offsets profiled in closed form at x."""
    return float(np.sum(np.cos(residuals(prob, x, closed_form_offsets(prob, x)))))


def refine_if_better(prob: TagProblem, x0: np.ndarray, sigma_rad: float = 0.1,
                     max_move_m: Optional[float] = None) -> RefineResult:
    """Refine from x0 and keep the result only when it raises the likelihood and stays
    within ``max_move_m`` (default lam/2) of x0; otherwise report x0 with its statistics."""
    lam = float(np.median(prob.lam))
    max_move_m = max_move_m if max_move_m is not None else 0.5 * lam
    res = refine_ml(prob, x0, sigma_rad)
    l0 = loglik_at(prob, np.asarray(x0, dtype=np.float64))
    if res.loglik >= l0 and np.linalg.norm(res.x - x0) <= max_move_m:
        return res
    keep = evaluate_at(prob, x0)
    keep.notes.append("refinement rejected (did not improve the likelihood within %.2f m)" % max_move_m)
    return keep


def evaluate_at(prob: TagProblem, x: np.ndarray) -> RefineResult:
    """Statistics (offsets, covariance, quality) at a fixed position, without moving it."""
    x = np.asarray(x, dtype=np.float64)
    th = closed_form_offsets(prob, x)
    r = residuals(prob, x, th)
    free = prob.free
    G = 0 if prob.fixed_offsets else prob.n_groups
    diff = x - prob.xyz
    d = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
    gx = -(TWO_PI * 2.0 / prob.lam / d)[:, None] * diff
    J = np.zeros((prob.n, int(free.sum()) + G))
    J[:, :int(free.sum())] = gx[:, free]
    if G:
        J[np.arange(prob.n), int(free.sum()) + prob.group] = -1.0
    s2 = float(np.sum(r * r)) / max(1, prob.n - J.shape[1])
    cov = np.full((3, 3), np.nan)
    try:
        jtj = J.T @ J
        if np.linalg.cond(jtj) < 1e12:
            cf = s2 * np.linalg.inv(jtj)
            cov = np.zeros((3, 3))
            idx = np.nonzero(free)[0]
            cov[np.ix_(idx, idx)] = cf[:len(idx), :len(idx)]
    except np.linalg.LinAlgError:
        pass
    return RefineResult(x.copy(), th, cov, float(np.sqrt(np.mean(r * r))), float(np.abs(np.mean(np.exp(1j * r)))),
                        float(np.sum(np.cos(r))), True, J.shape[1])


def crlb_position(prob: TagProblem, x: np.ndarray, sigma_rad: float) -> np.ndarray:
    """Cramer-Rao bound of the position (3x3, m^2) at truth ``x`` for phase noise ``sigma_rad``,
    with the group offsets as nuisance parameters (fixed axes: zero)."""
    free = prob.free
    nf = int(free.sum())
    G = 0 if prob.fixed_offsets else prob.n_groups
    diff = x - prob.xyz
    d = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
    gx = (TWO_PI * 2.0 / prob.lam / d)[:, None] * diff
    J = np.zeros((prob.n, nf + G))
    J[:, :nf] = gx[:, free]
    if G:
        J[np.arange(prob.n), nf + prob.group] = 1.0
    fim = J.T @ J / sigma_rad ** 2
    out = np.zeros((3, 3))
    idx = np.nonzero(free)[0]
    try:
        out[np.ix_(idx, idx)] = np.linalg.inv(fim)[:nf, :nf]
    except np.linalg.LinAlgError:
        out[:] = np.nan
    return out


def candidate_peaks(pos: np.ndarray, score: np.ndarray, k: int, min_sep_m: float) -> np.ndarray:
    """Up to ``k`` highest-scoring positions at least ``min_sep_m`` apart (greedy suppression)."""
    order = np.argsort(score)[::-1]
    chosen: List[np.ndarray] = []
    for i in order[: max(50 * k, 200)]:
        p = pos[i]
        if all(np.linalg.norm(p - c) >= min_sep_m for c in chosen):
            chosen.append(p)
            if len(chosen) >= k:
                break
    return np.array(chosen)


def search_and_refine(prob: TagProblem, n_particles: int = 30000, n_candidates: int = 12,
                      sigma_rad: float = 0.1, rng=None, seed: int = 0) -> RefineResult:
    """Global search + local ML (the library's most accurate estimator): ``n_particles`` uniform
    positions scored by :func:`profile_loglik` (offsets profiled, so any number of offset
    groups), the best ``n_candidates`` separated peaks refined by :func:`refine_ml`, the
    highest-likelihood refinement kept."""
    rng = rng if rng is not None else np.random.default_rng(seed)
    lo, hi = prob.lo, prob.hi
    pos = lo + (hi - lo) * rng.random((int(n_particles), 3))
    sc = profile_loglik(prob, pos)
    lam = float(np.median(prob.lam))
    cands = candidate_peaks(pos, sc, n_candidates, 0.25 * lam)
    best = None
    for c in cands:
        r = refine_ml(prob, c, sigma_rad, margin_m=0.0)
        if best is None or r.loglik > best.loglik:
            best = r
    return best


def refine_ml_walls(prob: TagProblem, x0: np.ndarray, walls, gamma0: float = -0.5, sigma_rad: float = 0.1,
                    gamma_bounds=(-1.0, 0.0), margin_m: float = 0.05, max_nfev: int = 80) -> RefineResult:
    """ML refinement with known reflecting planes (the image-method channel of
    :mod:`sdr_reader.localization.scene`): model phase -arg(h(a_k, x)^2), h = LoS + Gamma_w x
    image_w, with one real reflection coefficient per wall estimated (bounded by
    ``gamma_bounds``) together with the position and the group offsets. Numerical Jacobian.
    ``RefineResult.notes`` records the fitted Gammas."""
    from .scene import Wall, monostatic_channel

    x0 = np.asarray(x0, dtype=np.float64).copy()
    free = prob.free
    nf = int(free.sum())
    G = 0 if prob.fixed_offsets else prob.n_groups
    W = len(walls)
    freq = 299792458.0 / prob.lam
    lo, hi = prob.lo - margin_m, prob.hi + margin_m
    x0 = np.clip(x0, lo, hi)

    def unpack(v):
        x = x0.copy()
        x[free] = v[:nf]
        th = v[nf:nf + G] if G else np.zeros(prob.n_groups)
        gam = v[nf + G:]
        return x, th, gam

    def model(x, gam):
        ws = [Wall(w.point, w.normal, float(g)) for w, g in zip(walls, gam)]
        return -np.angle(monostatic_channel(prob.xyz, x, freq, walls=ws))

    def fun(v):
        x, th, gam = unpack(v)
        r = prob.phase - model(x, gam)
        if G:
            r = r - th[prob.group]
        return wrap(r)

    th0 = np.zeros(G)
    if G:
        z = np.exp(1j * (prob.phase - model(x0, [gamma0] * W)))
        for g in range(G):
            th0[g] = np.angle(z[prob.group == g].sum())
    v0 = np.concatenate([x0[free], th0, np.full(W, gamma0)])
    lb = np.concatenate([lo[free], np.full(G, -np.inf), np.full(W, gamma_bounds[0])])
    ub = np.concatenate([hi[free], np.full(G, np.inf), np.full(W, gamma_bounds[1])])
    v0 = np.clip(v0, lb + 1e-9, ub - 1e-9)
    try:
        sol = least_squares(fun, v0, bounds=(lb, ub), loss="soft_l1", f_scale=max(0.3, 3 * sigma_rad),
                            max_nfev=max_nfev, x_scale="jac", diff_step=1e-4)
        v, ok = sol.x, bool(sol.status > 0)
        J = sol.jac
    except (ValueError, np.linalg.LinAlgError):
        v, ok, J = v0, False, None
    x, th, gam = unpack(v)
    r = fun(v)
    cov = np.full((3, 3), np.nan) if J is None else _position_cov(J, r, prob.n, len(v), free)
    res = RefineResult(x, np.mod(th, TWO_PI), cov, float(np.sqrt(np.mean(r * r))),
                       float(np.abs(np.mean(np.exp(1j * r)))), float(np.sum(np.cos(r))), ok, len(v))
    res.notes.append("wall gamma " + ",".join("%.2f" % g for g in gam))
    return res


def wall_search_and_refine(prob: TagProblem, x0: np.ndarray, walls, radius_m: float = 0.35, n_points: int = 2000,
                           gammas=(-0.3, -0.6), n_starts: int = 3, sigma_rad: float = 0.1, rng=None,
                           seed: int = 0) -> RefineResult:
    """Known-wall ML around a line-of-sight estimate ``x0``: score ``n_points`` positions in a
    ball of ``radius_m`` (clipped to the box) x the trial ``gammas`` with the offsets profiled,
    then :func:`refine_ml_walls` from the ``n_starts`` best; keep the highest likelihood (the
    LoS refinement at x0 competes too, so a wrong wall cannot make the fit worse)."""
    from .scene import Wall, monostatic_channel

    rng = rng if rng is not None else np.random.default_rng(seed)
    x0 = np.asarray(x0, dtype=np.float64)
    free = prob.free
    u = rng.normal(size=(n_points, 3)) * free
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    u *= radius_m * rng.random((n_points, 1)) ** (1.0 / max(1, int(free.sum())))
    pts = np.clip(x0 + u, prob.lo, prob.hi)
    pts[0] = x0
    freq = 299792458.0 / prob.lam
    scored = []
    for gam in gammas:
        ws = [Wall(w.point, w.normal, float(gam)) for w in walls]
        sc = np.empty(len(pts))
        for i0 in range(0, len(pts), 256):
            blk = pts[i0:i0 + 256]
            # model phases (blk, n): -arg h^2 for every candidate
            h = monostatic_channel(np.tile(prob.xyz, (len(blk), 1)), np.repeat(blk, ix(prob.n), axis=0), np.tile(freq, len(blk)),
                                   walls=ws).reshape(len(blk), prob.n)
            z = np.exp(1j * (prob.phase[None, :] + np.angle(h)))
            if prob.fixed_offsets:
                sc[i0:i0 + 256] = z.real.sum(axis=1)
            else:
                tot = np.zeros(len(blk))
                for g in range(prob.n_groups):
                    tot += np.abs(z[:, prob.group == g].sum(axis=1))
                sc[i0:i0 + 256] = tot
        for i in np.argsort(sc)[::-1][:n_starts]:
            scored.append((sc[i], pts[i], gam))
    scored.sort(key=lambda t: -t[0])
    best = refine_ml(prob, x0, sigma_rad)
    best.notes.append("wall gamma 0 (line of sight)")
    for _, p, gam in scored[:n_starts]:
        r = refine_ml_walls(prob, p, walls, gamma0=gam, sigma_rad=sigma_rad)
        if r.loglik > best.loglik:
            best = r
    return best
