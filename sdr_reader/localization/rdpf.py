"""Robust Distance-based Particle Filters RDPF1 and RDPF2 (seed section 2.2.3), vectorized.

The wrap-free distance metric (seed eq. 2.33) for a read (phi, antenna a, wavelength lam) and
a particle (tag position x, offset theta), "+" phase convention:

    delta_rho = lam * ((phi - theta) mod 2 pi) / (4 pi)                      (eqs. 2.19, 2.34-2.35)
    Delta     = | lam/4 - (d_p - (delta_rho - lam/4)) mod lam/2 |,  d_p = |a - x|   (eq. 2.33)

and the weight update w <- w * exp(-Delta^2 / (2 sigma^2)) (eq. 2.39), sigma in metres
(seed: ~0.1 lam with light multipath, up to ~lam with strong multipath).

Implementation (same arithmetic, reorganised): in units of lam/2, with d' = 2 d / lam,
Delta = (lam/2) |1/2 - frac(d' - phi/(2 pi) + theta/(2 pi) + 1/2)|, so the log-weight of a
particle is -sum_k c_k (frac(...) - 1/2)^2 with c_k = lam_k^2 / (8 sigma^2). d^2 comes from one
matrix product of augmented coordinates [x, |x|^2, 1] . [-2a, 1, |a|^2]; everything runs in
float32 over blocks of particles, and log-weights accumulate in float64 (the seed's product of
per-read weights followed by normalisation, without underflow). Weight normalisation after
every read, as in the listing, changes nothing unless resampling is enabled.

Unknown offsets: one theta per offset group (antenna chain, or antenna x channel). RDPF1
carries every group's theta in the particle (the seed's single theta when the chains are
calibrated); RDPF2 sweeps the first group's theta on an outer grid (any other group's theta
stays in the particle). Estimates: the weighted particle mean (seed line 24; theta by circular
mean), averaged over epochs (RDPF1) or over the theta grid (RDPF2; ``combine="mean"`` is the
seed's plain mean, ``"evidence"`` weights each theta by its marginal likelihood).
"""

import math
import time
from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np

from .reads import TWO_PI, TagProblem

_BLOCK_ELEMS = 1 << 20  # elements of a particle x read block (4 MB in float32)


@dataclass
class PFResult:
    """Particle-filter output. ``x``: position estimate (3,), metres; ``theta``: offsets per group
    (rad, NaN when swept/unused); ``cov``: weighted particle covariance of the position (3x3);
    ``ess``: effective sample size at the end; ``runtime_s``; ``trace``: RDPF2 estimates per theta
    ((N, 3)) and ``thetas`` (N,); ``log_evidence`` per theta (RDPF2)."""

    x: np.ndarray
    theta: np.ndarray
    cov: np.ndarray
    ess: float
    runtime_s: float
    method: str
    n_particles: int
    trace: Optional[np.ndarray] = None
    thetas: Optional[np.ndarray] = None
    log_evidence: Optional[np.ndarray] = None
    best: Optional[np.ndarray] = None
    spacing_m: float = 0.0
    notes: List[str] = field(default_factory=list)


class _Geometry:
    """Per-read constants in float32, coordinates centred on the antenna centroid."""

    def __init__(self, prob: TagProblem, rows: np.ndarray):
        self.origin = prob.xyz.mean(axis=0)
        a = (prob.xyz[rows] - self.origin)
        self.n = len(rows)
        aug = np.empty((5, self.n), dtype=np.float64)
        aug[0:3] = -2.0 * a.T
        aug[3] = 1.0
        aug[4] = np.sum(a * a, axis=1)
        self.aug = aug.astype(np.float32)
        lam = prob.lam[rows]
        self.scale = (2.0 / lam).astype(np.float32)
        self.uniform_scale = bool(np.all(lam == lam[0])) if self.n else True
        # x = d' + beta_k + theta/(2 pi)
        self.beta = (0.5 - prob.phase[rows] / TWO_PI).astype(np.float32)
        self.group = prob.group[rows]

    def particles_aug(self, pos: np.ndarray) -> np.ndarray:
        p = pos - self.origin
        out = np.empty((len(p), 5), dtype=np.float32)
        out[:, 0:3] = p
        out[:, 3] = np.sum(p * p, axis=1)
        out[:, 4] = 1.0
        return out


def _dist_units(paug: np.ndarray, geo: _Geometry, cols: slice, out: np.ndarray) -> np.ndarray:
    """d' = 2 d / lam for a block of particles x reads (float32, into ``out``)."""
    np.matmul(paug, geo.aug[:, cols], out=out)
    np.maximum(out, 0.0, out=out)
    np.sqrt(out, out=out)
    out *= geo.scale[cols]
    return out


def delta_metric(d_m: np.ndarray, phase: np.ndarray, lam: np.ndarray, theta: np.ndarray = 0.0) -> np.ndarray:
    """Seed eq. 2.33 literally (metres): Delta = |lam/4 - (d - (delta_rho - lam/4)) mod lam/2|,
    delta_rho = lam ((phase - theta) mod 2 pi) / (4 pi). Broadcasts; used for checks and plots."""
    drho = lam * np.mod(phase - theta, TWO_PI) / (4.0 * math.pi)
    return np.abs(lam / 4.0 - np.mod(d_m - (drho - lam / 4.0), lam / 2.0))


def _loglik_blocks(pos: np.ndarray, theta: Optional[np.ndarray], geo: _Geometry, rows_sel: np.ndarray,
                   c: np.ndarray, theta_fixed: Optional[np.ndarray] = None) -> np.ndarray:
    """Sum over the reads ``rows_sel`` (indices into geo) of -c_k Delta'_k^2 for every particle.

    ``theta``: (M, G) particle offsets (cycles are theta / 2 pi), or None; ``theta_fixed``: (G,)
    offsets shared by all particles (RDPF2), or None. Returns float64 (M,).
    """
    m = len(pos)
    out = np.zeros(m, dtype=np.float64)
    if len(rows_sel) == 0:
        return out
    paug = geo.particles_aug(pos)
    groups = geo.group[rows_sel]
    for g in np.unique(groups):
        rg = rows_sel[groups == g]
        aug = geo.aug[:, rg]
        scale = geo.scale[rg]
        beta = geo.beta[rg].copy()
        if theta_fixed is not None and np.isfinite(theta_fixed[g]):
            beta += np.float32(theta_fixed[g] / TWO_PI)
        col = None
        if theta is not None and np.isfinite(theta[0, g]):
            col = (theta[:, g] / TWO_PI).astype(np.float32)
        cg = c[rg].astype(np.float32)
        nb = max(1, _BLOCK_ELEMS // max(1, len(rg)))
        buf = np.empty((min(nb, m), len(rg)), dtype=np.float32)
        tmp = np.empty_like(buf)
        for s in range(0, m, nb):
            e = min(m, s + nb)
            x = buf[: e - s]
            t = tmp[: e - s]
            np.matmul(paug[s:e], aug, out=x)
            np.maximum(x, 0.0, out=x)
            np.sqrt(x, out=x)
            x *= scale
            x += beta
            if col is not None:
                x += col[s:e, None]
            np.floor(x, out=t)
            x -= t
            x -= 0.5
            x *= x
            out[s:e] -= x @ cg
    return out


def _normalize(logw: np.ndarray) -> np.ndarray:
    w = np.exp(logw - logw.max())
    return w / w.sum()


def _uniform_particles(rng, prob: TagProblem, m: int) -> np.ndarray:
    lo, hi = prob.lo, prob.hi
    return lo + (hi - lo) * rng.random((m, 3))


def low_variance_resample(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Low-variance (systematic) resampling: indices of the M particles kept."""
    m = len(w)
    u = (rng.random() + np.arange(m)) / m
    idx = np.searchsorted(np.cumsum(w), u)
    return np.minimum(idx, m - 1)


def _circ_mean(theta: np.ndarray, w: np.ndarray) -> float:
    return float(np.mod(np.angle(np.sum(w * np.exp(1j * theta))), TWO_PI))


def _weighted_stats(pos, w):
    mu = w @ pos
    d = pos - mu
    cov = (d * w[:, None]).T @ d
    return mu, cov


def default_sigma_m(prob: TagProblem, multipath: str = "light") -> float:
    """The seed's sigma per environment: 0.1 lam (light multipath) or lam (strong)."""
    lam = float(np.median(prob.lam))
    return (0.1 if multipath == "light" else 1.0) * lam



def _filter_setup(prob, rng, seed, sigma_m):
    """What RDPF1 and RDPF2 both start from: the generator, sigma (m; the environment default
    when None), the reads' geometry in processing order and the per-read metric weight
    c = lambda^2 / (8 sigma^2) of eq. 2.33."""
    rng = rng if rng is not None else np.random.default_rng(seed)
    sigma_m = sigma_m or default_sigma_m(prob)
    rows = prob.order()
    return rng, sigma_m, _Geometry(prob, rows), prob.lam[rows] ** 2 / (8.0 * sigma_m ** 2)

def rdpf1(prob: TagProblem, n_particles: int = 100000, sigma_m: Optional[float] = None, n_epochs: int = 1,
          resample: bool = False, batch_reads: int = 50, roughen: float = 0.0, rng=None,
          seed: int = 0) -> PFResult:
    """RDPF1: particles (x, y, z, theta_1..theta_G) uniform in the box x [0, 2 pi)^G.

    ``sigma_m``: kernel sigma in metres (default 0.1 lam); ``n_epochs``: independent repetitions
    whose estimates are averaged; ``resample``: low-variance resampling after every
    ``batch_reads`` reads when the effective sample size falls below M/2, with optional
    ``roughen`` Gaussian jitter (fraction of the per-axis particle spread) to keep diversity.
    Axes whose box min == max stay fixed. Offsets known (``prob.fixed_offsets``): theta = 0.
    """
    t0 = time.perf_counter()
    rng, sigma_m, geo, c = _filter_setup(prob, rng, seed, sigma_m)
    m = int(n_particles)
    G = prob.n_groups
    ests, thetas, covs, ess_l, bests = [], [], [], [], []
    for _ in range(int(n_epochs)):
        pos = _uniform_particles(rng, prob, m)
        th = None if prob.fixed_offsets else rng.uniform(0.0, TWO_PI, (m, G))
        logw = np.zeros(m)
        batches = [np.arange(s, min(geo.n, s + batch_reads)) for s in range(0, geo.n, batch_reads)] \
            if resample else [np.arange(geo.n)]
        for b in batches:
            logw += _loglik_blocks(pos, th, geo, b, c)
            if resample:
                w = _normalize(logw)
                if 1.0 / np.sum(w * w) < 0.5 * m:
                    idx = low_variance_resample(w, rng)
                    pos, logw = pos[idx], np.zeros(m)
                    if th is not None:
                        th = th[idx]
                    if roughen > 0:
                        spread = pos.std(axis=0) * prob.free
                        pos = np.clip(pos + rng.normal(0, 1, pos.shape) * roughen * spread, prob.lo, prob.hi)
                        if th is not None:
                            th = np.mod(th + rng.normal(0, roughen * 0.5, th.shape), TWO_PI)
        w = _normalize(logw)
        mu, cov = _weighted_stats(pos, w)
        ests.append(mu)
        covs.append(cov)
        bests.append(pos[int(np.argmax(logw))])
        ess_l.append(1.0 / np.sum(w * w))
        thetas.append(np.full(G, np.nan) if th is None else np.array([_circ_mean(th[:, g], w) for g in range(G)]))
    x = np.mean(ests, axis=0)
    return PFResult(x, thetas[-1] if len(thetas) == 1 else _circ_rows(thetas), np.mean(covs, axis=0),
                    float(np.mean(ess_l)), time.perf_counter() - t0, "rdpf1", m, best=bests[-1])


def _circ_rows(thetas):
    t = np.array(thetas)
    return np.mod(np.angle(np.exp(1j * t).mean(axis=0)), TWO_PI)


def rdpf2(prob: TagProblem, n_particles: int = 10000, sigma_m: Optional[float] = None, n_theta: int = 32,
          theta_range=(0.0, TWO_PI), combine: str = "evidence", rng=None, seed: int = 0) -> PFResult:
    """RDPF2: particles hold the position only; the first offset group's theta runs over the
    grid theta_min + n (theta_max - theta_min) / N, n = 0..N-1, shared by all particles (one
    fresh particle set per theta, as the seed's outer loop); other groups' offsets (if any)
    stay in the particle. Final estimate: ``combine="mean"`` (seed: plain mean over theta) or
    ``"evidence"`` (weights exp(log marginal likelihood) per theta). ``trace`` keeps the
    estimate per theta (the multipath score's input, see :func:`multipath_score`).
    """
    t0 = time.perf_counter()
    rng, sigma_m, geo, c = _filter_setup(prob, rng, seed, sigma_m)
    m = int(n_particles)
    G = prob.n_groups
    if prob.fixed_offsets:
        n_theta, thetas = 1, np.array([0.0])
    else:
        thetas = theta_range[0] + np.arange(n_theta) * (theta_range[1] - theta_range[0]) / n_theta
    rows_g0 = np.nonzero(geo.group == 0)[0]
    rest = np.nonzero(geo.group != 0)[0]
    trace, logz, covs, bests = [], [], [], []
    for th0 in thetas:
        pos = _uniform_particles(rng, prob, m)
        th = None
        if G > 1 and not prob.fixed_offsets:
            th = rng.uniform(0.0, TWO_PI, (m, G))
            th[:, 0] = np.nan
        fixed = np.full(G, np.nan)
        fixed[0] = th0
        logw = _loglik_blocks(pos, None, geo, rows_g0, c, fixed) if len(rows_g0) else np.zeros(m)
        if len(rest):
            logw = logw + _loglik_blocks(pos, th, geo, rest, c)
        mx = logw.max()
        w = np.exp(logw - mx)
        z = w.sum()
        w /= z
        mu, cov = _weighted_stats(pos, w)
        trace.append(mu)
        covs.append(cov)
        bests.append(pos[int(np.argmax(logw))])
        logz.append(mx + math.log(z / m))
    trace = np.array(trace)
    logz = np.array(logz)
    if combine == "mean":
        x = trace.mean(axis=0)
    elif combine == "evidence":
        wz = _normalize(logz)
        x = wz @ trace
    else:
        raise ValueError("combine must be 'mean' or 'evidence'")
    kbest = int(np.argmax(logz))
    theta = np.full(G, np.nan)
    theta[0] = thetas[kbest]
    ext = (prob.hi - prob.lo)[prob.free]
    spacing = float(np.prod(ext) / m) ** (1.0 / max(1, len(ext))) if len(ext) else 0.0
    return PFResult(x, theta, covs[kbest], float("nan"), time.perf_counter() - t0, "rdpf2", m,
                    trace=trace, thetas=thetas, log_evidence=logz, best=bests[kbest], spacing_m=spacing)


def multipath_score(res: PFResult, lam: float, jump_factor: float = 3.0) -> float:
    """Multipath richness from RDPF2's estimate-versus-theta behaviour (seed Fig. 2.11).

    With light multipath the estimate moves almost continuously as theta steps (a step of
    d_theta shifts the range by lam d_theta / (4 pi)), apart from one wrap-around jump per
    2 pi; with rich multipath it jumps. Score = fraction of theta steps (excluding the largest,
    the wrap) whose estimate moves more than ``jump_factor`` x max(lam d_theta / (4 pi), the
    particle spacing (the estimate's own sampling jitter)): 0 = smooth (line of sight),
    -> 1 = erratic (rich multipath).
    """
    if res.trace is None or len(res.trace) < 4:
        return float("nan")
    tr = np.vstack([res.trace, res.trace[:1]])
    steps = np.linalg.norm(np.diff(tr, axis=0), axis=1)
    dth = float(np.median(np.diff(res.thetas)))
    thresh = jump_factor * max(lam * dth / (4.0 * math.pi), res.spacing_m)
    steps = np.sort(steps)[:-1]
    return float(np.mean(steps > thresh))
