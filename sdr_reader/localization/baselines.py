"""Baseline estimators on the same :class:`~sdr_reader.localization.reads.TagProblem` inputs.

* :func:`relock` - Phase ReLock (Tzitzis, Dimitriou et al. 2019): unwrap the phase along the
  trajectory per antenna pass, then nonlinear least squares for the position with one
  offset per pass (absorbs theta and the unknown 2 pi k of the unwrapped sequence). Passes
  break where consecutive antenna positions are more than ``max_step_m`` apart (the seed's
  pre-filter: 5 cm). Unwrapping needs the phase to change by < pi between reads, i.e. a
  range change < lam/4: sparse reads break it.
* :func:`backpos` - BackPos-style (Liu et al. 2014) hyperbolic positioning: phase differences
  between virtual antennas on the trajectory give range differences modulo lam/2; the integer
  ambiguities of two (2D) or three (3D) baselines are enumerated within the baseline lengths,
  each combination solved by Newton's method, and pruned by the box and by the wrapped
  residuals of the other baselines; the survivor is refined by least squares.
* :func:`hologram` - Tagoram-style grid hologram: |sum_k e^{j(phi_k - 4 pi d_k / lam_k)}| per
  offset group (summed incoherently over groups) on a grid over the box, then zoomed twice.

All return :class:`~sdr_reader.localization.refine.RefineResult` (``notes`` explain failures).
Phases are "+" convention; positions in metres.
"""

import math
from typing import List, Optional

import numpy as np
from scipy.optimize import least_squares

from dsp.indexing import ix
from .reads import TWO_PI, TagProblem
from .refine import RefineResult, evaluate_at, profile_loglik, wrap


# --------------------------------------------------------------------------- ReLock
def relock_passes(prob: TagProblem, max_step_m: Optional[float] = 0.05, min_reads: int = 5) -> List[np.ndarray]:
    """Read indices of each antenna pass (time order within each offset group), split where
    consecutive positions are more than ``max_step_m`` apart (None: never split)."""
    order = prob.order()
    passes = []
    for g in range(prob.n_groups):
        idx = order[prob.group[order] == g]
        if len(idx) == 0:
            continue
        if max_step_m is None:
            cuts = np.zeros(0, dtype=int)
        else:
            steps = np.linalg.norm(np.diff(prob.xyz[idx], axis=0), axis=1)
            cuts = np.nonzero(steps > max_step_m)[0] + 1
        for seg in np.split(idx, cuts):
            if len(seg) >= min_reads:
                passes.append(seg)
    return passes


def relock(prob: TagProblem, max_step_m: Optional[float] = 0.05, min_reads: int = 5, n_starts: int = 3) -> RefineResult:
    """Phase ReLock (see module doc). Starts: an ``n_starts`` per free axis grid over the box;
    the lowest-cost solution wins. If no pass survives the pre-filter, all reads of each group
    are unwrapped as one pass and the result is flagged in ``notes``."""
    notes = []
    passes = relock_passes(prob, max_step_m, min_reads)
    if not passes:
        passes = relock_passes(prob, None, 2)
        notes.append("no pass with %d reads within %.2f m steps; unwrapped across gaps" % (min_reads, max_step_m or 0))
    if not passes:
        r = evaluate_at(prob, (prob.lo + prob.hi) / 2)
        r.success = False
        r.notes.append("relock: too few reads")
        return r
    idx = np.concatenate(passes)
    pid = np.concatenate([np.full(len(p), i) for i, p in enumerate(passes)])
    u = np.concatenate([np.unwrap(prob.phase[p]) for p in passes])
    a = prob.xyz[idx]
    k = TWO_PI * 2.0 / prob.lam[idx]
    free = prob.free
    nf = int(free.sum())
    npass = len(passes)
    cnt = np.bincount(ix(pid), minlength=npass).astype(float)
    center = (prob.lo + prob.hi) / 2

    def full(v):
        x = center.copy()
        x[free] = v
        return x

    def fun(v):
        r = u - k * np.linalg.norm(a - full(v), axis=1)
        off = np.bincount(ix(pid), weights=r, minlength=npass) / cnt
        return r - off[pid]

    def jac(v):
        x = full(v)
        diff = x - a
        d = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
        J = -(k / d)[:, None] * diff[:, free]
        for j in range(nf):
            J[:, j] -= (np.bincount(ix(pid), weights=J[:, j], minlength=npass) / cnt)[pid]
        return J

    grids = [np.linspace(prob.lo[i], prob.hi[i], n_starts + 2)[1:-1] for i in np.nonzero(free)[0]]
    starts = np.stack(np.meshgrid(*grids, indexing="ij"), -1).reshape(-1, nf) if nf else np.zeros((1, 0))
    best = None
    for s in starts:
        try:
            sol = least_squares(fun, s, jac=jac, bounds=(prob.lo[free], prob.hi[free]), max_nfev=100)
        except ValueError:
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    x = full(best.x)
    res = evaluate_at(prob, x)
    r = fun(best.x)
    J = jac(best.x)
    s2 = float(np.sum(r * r)) / max(1, len(r) - nf - npass)
    try:
        cf = s2 * np.linalg.inv(J.T @ J)
        cov = np.zeros((3, 3))
        ii = np.nonzero(free)[0]
        cov[np.ix_(ii, ii)] = cf
        res.cov = cov
    except np.linalg.LinAlgError:
        pass
    res.residual_rms = float(np.sqrt(np.mean(r * r)))
    res.notes.extend(notes + ["relock: %d passes, %d reads" % (npass, len(idx))])
    res.success = not notes
    return res


# --------------------------------------------------------------------------- BackPos
def _virtual_antennas(prob: TagProblem, rows: np.ndarray, n_anchors: int, window: int = 5):
    """``n_anchors`` positions evenly spread (in read order) over ``rows``, each with the
    circular-mean phase of up to ``window`` neighbouring reads within lam/16 of it."""
    lam = float(np.median(prob.lam[rows]))
    pick = np.unique(np.round(np.linspace(0, len(rows) - 1, n_anchors)).astype(int))
    pos, ph = [], []
    for i in pick:
        c = rows[i]
        nb = rows[max(0, i - window // 2): i + window // 2 + 1]
        nb = nb[np.linalg.norm(prob.xyz[nb] - prob.xyz[c], axis=1) <= lam / 16]
        pos.append(prob.xyz[c])
        ph.append(np.angle(np.exp(1j * prob.phase[nb]).sum()))
    return np.array(pos), np.array(ph), lam


def backpos(prob: TagProblem, n_anchors: int = 7, max_combos: int = 200000) -> RefineResult:
    """BackPos-style hyperbolic positioning (see module doc). Uses the largest offset group
    (phase differences cancel its offset); 2D when z is fixed, else 3D."""
    free = prob.free
    nf = int(free.sum())
    g = int(np.argmax(np.bincount(ix(prob.group), minlength=prob.n_groups)))
    order = prob.order()
    rows = order[prob.group[order] == g]
    if len(rows) < nf + 2:
        r = evaluate_at(prob, (prob.lo + prob.hi) / 2)
        r.success = False
        r.notes.append("backpos: too few reads")
        return r
    pos, ph, lam = _virtual_antennas(prob, rows, max(n_anchors, nf + 2))
    na = len(pos)
    ref = na // 2
    others = [i for i in range(na) if i != ref]
    # primary baselines: the farthest anchors from the reference (longest baselines resolve best)
    base = np.linalg.norm(pos - pos[ref], axis=1)
    prim = sorted(others, key=lambda i: -base[i])[:nf]
    if nf == 2:
        # one each side if possible
        left = [i for i in others if i < ref]
        right = [i for i in others if i > ref]
        if left and right:
            prim = [left[0], right[-1]]
    frac = {i: lam / (4 * math.pi) * wrap(ph[i] - ph[ref]) for i in others}
    half = lam / 2
    ranges = [np.arange(-math.ceil(base[i] / half) - 1, math.ceil(base[i] / half) + 2) for i in prim]
    combos = np.stack(np.meshgrid(*ranges, indexing="ij"), -1).reshape(-1, len(prim))
    if len(combos) > max_combos:
        combos = combos[np.random.default_rng(0).choice(len(combos), max_combos, replace=False)]
    dd = np.array([frac[i] for i in prim])[None, :] + combos * half
    ok = np.all(np.abs(dd) <= base[prim][None, :] + 1e-3, axis=1)
    dd = dd[ok]
    if len(dd) == 0:
        r = evaluate_at(prob, (prob.lo + prob.hi) / 2)
        r.success = False
        r.notes.append("backpos: no consistent integer combination")
        return r
    center = (prob.lo + prob.hi) / 2
    ii = np.nonzero(free)[0]
    X = np.repeat(center[None, :], len(dd), axis=0)
    X[:, ii] += 1e-3
    P = pos[prim]
    for _ in range(25):  # vectorized Newton on |x - a_i| - |x - a_ref| = dd_i
        dref = X - pos[ref]
        nref = np.linalg.norm(dref, axis=1, keepdims=True)
        F = np.empty((len(X), len(prim)))
        Jm = np.empty((len(X), len(prim), nf))
        for j, a in enumerate(P):
            di = X - a
            ni = np.linalg.norm(di, axis=1, keepdims=True)
            F[:, j] = ni[:, 0] - nref[:, 0] - dd[:, j]
            Jm[:, j, :] = (di / ni - dref / nref)[:, ii]
        try:
            delta = np.linalg.solve(Jm + 1e-9 * np.eye(nf)[None], F[..., None])[..., 0]
        except np.linalg.LinAlgError:
            delta = np.einsum("nij,nj->ni", np.linalg.pinv(Jm), F)
        delta = np.clip(delta, -0.5, 0.5)
        X[:, ii] -= delta
    inbox = np.all((X >= prob.lo - 1e-3) & (X <= prob.hi + 1e-3), axis=1) & np.all(np.abs(F) < 5e-3, axis=1)
    if not inbox.any():
        r = evaluate_at(prob, center)
        r.success = False
        r.notes.append("backpos: no hyperbola intersection inside the box")
        return r
    X = X[inbox]
    # prune by the other baselines' wrapped residuals (the ambiguity-pruning step)
    rest = [i for i in others if i not in prim]
    score = np.zeros(len(X))
    for i in rest:
        pred = np.linalg.norm(X - pos[i], axis=1) - np.linalg.norm(X - pos[ref], axis=1)
        score += wrap(4 * math.pi / lam * pred - (ph[i] - ph[ref])) ** 2
    x0 = X[int(np.argmin(score))]
    # final least squares on all baselines with the integers fixed at the chosen candidate
    pred0 = np.array([np.linalg.norm(x0 - pos[i]) - np.linalg.norm(x0 - pos[ref]) for i in others])
    meas = np.array([frac[i] for i in others])
    nint = np.round((pred0 - meas) / half)
    target = meas + nint * half

    def fun(v):
        x = x0.copy()
        x[ii] = v
        return np.array([np.linalg.norm(x - pos[i]) - np.linalg.norm(x - pos[ref]) for i in others]) - target

    sol = least_squares(fun, x0[ii], bounds=(prob.lo[ii] - 1e-6, prob.hi[ii] + 1e-6))
    x = x0.copy()
    x[ii] = sol.x
    res = evaluate_at(prob, x)
    res.notes.append("backpos: %d anchors, %d candidates" % (na, len(X)))
    return res


# --------------------------------------------------------------------------- hologram
def hologram(prob: TagProblem, step_m: Optional[float] = None, zoom: int = 2, max_points: int = 60000) -> RefineResult:
    """Tagoram-style hologram on a grid over the box (``step_m`` default 2 cm in 2D, 5 cm in
    3D, coarsened to at most ``max_points``), then ``zoom`` finer grids (step / 4) around the peak."""
    free = prob.free
    nf = int(free.sum())
    step = step_m or (0.02 if nf <= 2 else 0.05)
    lo, hi = prob.lo, prob.hi
    while True:
        axes = [np.arange(lo[i], hi[i] + 1e-9, step) if free[i] else np.array([lo[i]]) for i in range(3)]
        if np.prod([len(a) for a in axes]) <= max_points:
            break
        step *= 1.25
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    sc = profile_loglik(prob, grid)
    x = grid[int(np.argmax(sc))]
    for _ in range(int(zoom)):
        fine = step / 4
        axes = [np.arange(max(lo[i], x[i] - step), min(hi[i], x[i] + step) + 1e-9, fine) if free[i]
                else np.array([x[i]]) for i in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        sc = profile_loglik(prob, grid)
        x = grid[int(np.argmax(sc))]
        step = fine
    res = evaluate_at(prob, x)
    res.notes.append("hologram: final grid step %.4f m" % step)
    return res
