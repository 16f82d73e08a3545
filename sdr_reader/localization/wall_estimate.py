"""Estimate one unknown reflecting wall shared by many tags (3D, monostatic phase reads).

Model ("+" convention, rad): every read k of tag i follows

    phi_k = -arg(h(a_k, x_i)^2) + theta_{i, g(k)} + n_k  (mod 2 pi),
    h(a, x) = e^{-j k d0} / d0 + Gamma_i e^{-j k d1} / d1,

d0 = |a - x|, d1 = |a - image_W(x)| (the image method of :mod:`.scene`, first- and
second-order terms through the square), with ONE plane W shared by all tags, a real
reflection coefficient Gamma_i per tag (the wall's reflectivity seen by a tag varies with
the tag's mounting) and the unknown offsets theta per tag and offset group (profiled).

The plane is parameterised relative to the antennas: ``u`` is the horizontal unit vector
from the mean antenna position towards the mean of the tags' line-of-sight estimates,
``v = z x u``; the wall normal is ``n(az, el) = cos(el) (cos(az) u + sin(az) v) + sin(el) z``
(az, el in rad; az = el = 0: a vertical wall facing the antennas) and the wall passes through
``a_mean + s n`` (``s`` metres from the mean antenna position). Tags and antennas lie on the
same side (the wall does not block the line of sight).

Algorithm (:func:`estimate_wall`):

1. per-tag line-of-sight estimates (the caller's ``ml``; biased by the wall by up to
   ~20 cm) choose the reference direction and the tags used for the search (``max_tags``
   with the best LoS fit quality, spread over the scene);
2. coarse search: for every candidate (az, el, s) on a grid, each tag's offsets-profiled
   likelihood sum_g |sum_{k in g} e^{j (phi_k + arg h^2)}| / n is maximised over a fixed
   random ball of positions around its LoS estimate and a few trial Gammas; the wall score
   is the sum over tags (the LoS term of every candidate position is computed once, so a
   wall costs one image-distance evaluation per tag);
3. refinement: from the ``n_starts`` best coarse walls, a joint robust least-squares fit of
   the wall (az, el, s) with every search tag's position, offsets and Gamma (sparse
   finite-difference Jacobian); the highest joint log-likelihood sum cos(r) wins;
4. up to ``n_alternations`` rounds: every search tag re-located over its whole box with the
   current wall (:func:`locate_with_wall`: tags the wall had pulled into another phase lobe
   come back), then the joint fit again, kept while the joint likelihood rises;
5. the joint likelihood has local optima about lambda/8 apart in the wall distance: the
   neighbouring lobes are tried (wall moved by ``lobe_steps`` x lambda/8, tags re-located
   over their boxes, joint refit) and the best joint likelihood kept.

Per-tag known-wall ML with the estimated wall then runs as usual
(:func:`sdr_reader.localization.refine.wall_search_and_refine`).
"""

import math
import time
from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from .reads import TWO_PI, TagProblem
from .refine import RefineResult, wrap
from .scene import Wall


@dataclass(frozen=True)
class WallFrame:
    """Reference frame of the wall parameters: ``origin`` (mean antenna position, m), ``u``
    (horizontal unit vector towards the tags), ``v = z x u``."""

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray

    def normal(self, az: float, el: float) -> np.ndarray:
        """Unit wall normal (pointing away from the antennas) for azimuth/elevation in rad."""
        n = math.cos(el) * (math.cos(az) * self.u + math.sin(az) * self.v) + math.sin(el) * np.array([0.0, 0.0, 1.0])
        return n / np.linalg.norm(n)

    def wall(self, az: float, el: float, s: float, gamma: float = -0.5) -> Wall:
        """The :class:`~sdr_reader.localization.scene.Wall` through origin + s n."""
        n = self.normal(az, el)
        p = self.origin + s * n
        return Wall(tuple(float(t) for t in p), tuple(float(t) for t in n), gamma)


def make_frame(antenna_xyz: np.ndarray, tag_xyz: np.ndarray) -> WallFrame:
    """Frame from all antenna positions (n, 3) and the tags' rough positions (m, 3)."""
    o = np.mean(np.asarray(antenna_xyz, dtype=np.float64), axis=0)
    d = np.mean(np.asarray(tag_xyz, dtype=np.float64), axis=0) - o
    d[2] = 0.0
    if np.linalg.norm(d) < 1e-6:
        d = np.array([0.0, 1.0, 0.0])
    u = d / np.linalg.norm(d)
    v = np.cross([0.0, 0.0, 1.0], u)
    return WallFrame(o, u, v)


@dataclass
class WallEstimate:
    """Result of :func:`estimate_wall`: ``wall`` (point, unit normal, median fitted Gamma);
    ``az``/``el`` (rad) and ``s`` (m) in ``frame``; ``score`` (joint sum cos r over the search
    tags' reads / number of reads, 1 = perfect); ``los_score`` (same, line of sight only: the
    wall is worth keeping only if it explains clearly more); ``tags`` (EPCs used);
    ``positions`` (their fitted positions, m); ``gammas``; ``runtime_s`` (CPU s of the search);
    ``coarse`` (list of (score, az, el, s) of the best coarse walls)."""

    wall: Wall
    frame: WallFrame
    az: float
    el: float
    s: float
    score: float
    los_score: float
    tags: List[str]
    positions: np.ndarray
    gammas: np.ndarray
    runtime_s: float
    coarse: List[Tuple[float, float, float, float]] = field(default_factory=list)

    def distance_error(self, true_wall: Wall, at: np.ndarray) -> float:
        """|signed distance of ``at`` to this wall - to ``true_wall``| (m): the wall position error."""
        def sd(w):
            n = w.unit_normal()
            return float((np.asarray(at, dtype=np.float64) - np.asarray(w.point, dtype=np.float64)) @ n)
        return abs(sd(self.wall) - sd(true_wall))

    def angle_error_deg(self, true_wall: Wall) -> float:
        """Angle between the estimated and the true normal, degrees (sign-free)."""
        c = abs(float(self.wall.unit_normal() @ true_wall.unit_normal()))
        return math.degrees(math.acos(min(1.0, c)))


def _image(points: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """Mirror of points (..., 3) in the plane normal . p = offset."""
    s = points @ normal - offset
    return points - 2.0 * s[..., None] * normal


def _dist32(p: np.ndarray, a: np.ndarray) -> np.ndarray:
    """|p_i - a_k| for p (m, 3), a (n, 3) as float32 (m, n), both relative to a's mean."""
    o = a.mean(axis=0)
    p = (p - o).astype(np.float32)
    a = (a - o).astype(np.float32)
    d2 = np.sum(p * p, 1)[:, None] - 2.0 * (p @ a.T) + np.sum(a * a, 1)[None, :]
    return np.sqrt(np.maximum(d2, 1e-12))


def _wall_scores(ephi: np.ndarray, onehot: np.ndarray, fixed: bool, e0: np.ndarray, e1: np.ndarray,
                 gamma: float) -> np.ndarray:
    """Offsets-profiled likelihood (unnormalised) of each row: sum_g |sum_{k in g} e^{j(phi_k + arg h^2)}|
    with h = e0 + gamma e1 ((m, n) complex64 path terms)."""
    h = e0 + np.float32(gamma) * e1
    z = (h * h) * ephi
    z /= np.maximum(np.abs(z), np.float32(1e-30))
    s = z @ onehot
    return s.real.sum(axis=1) if fixed else np.abs(s).sum(axis=1)


def _path_term(k: np.ndarray, d: np.ndarray) -> np.ndarray:
    """e^{-j k d} / d as complex64 (k (n,) rad/m, d (m, n) m)."""
    ph = d * k[None, :]
    return ((np.cos(ph) - 1j * np.sin(ph)) / d).astype(np.complex64)


def _onehot(prob: TagProblem) -> np.ndarray:
    G = 1 if prob.fixed_offsets else prob.n_groups
    oh = np.zeros((prob.n, G), dtype=np.complex64)
    oh[np.arange(prob.n), 0 if prob.fixed_offsets else prob.group] = 1.0
    return oh


class _TagCache:
    """Per-tag data of the coarse search: ball positions, their LoS terms, group one-hot."""

    def __init__(self, prob: TagProblem, x0: np.ndarray, radius_m: float, n_points: int, rng):
        self.prob = prob
        free = prob.free.astype(np.float64)
        u = rng.normal(size=(n_points, 3)) * free
        u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
        u *= radius_m * rng.random((n_points, 1)) ** (1.0 / max(1, int(free.sum())))
        pts = np.clip(x0 + u, prob.lo, prob.hi)
        pts[0] = x0
        self.pts = pts
        self.k = (TWO_PI / prob.lam).astype(np.float32)
        self.e0 = _path_term(self.k, _dist32(pts, prob.xyz))
        self.ephi = np.exp(1j * prob.phase).astype(np.complex64)
        self.onehot = _onehot(prob)
        self.fixed = prob.fixed_offsets

    def scores(self, normal: np.ndarray, offset: float, gamma: float) -> np.ndarray:
        """Profiled likelihood / n of every ball point for this wall and Gamma."""
        e1 = _path_term(self.k, _dist32(_image(self.pts, normal, offset), self.prob.xyz))
        return _wall_scores(self.ephi, self.onehot, self.fixed, self.e0, e1, gamma) / self.prob.n

    def best(self, normal: np.ndarray, offset: float, gammas: Sequence[float]) -> float:
        """max over ball points and ``gammas`` of the profiled likelihood / n for this wall."""
        e1 = _path_term(self.k, _dist32(_image(self.pts, normal, offset), self.prob.xyz))
        return max(float(_wall_scores(self.ephi, self.onehot, self.fixed, self.e0, e1, g).max())
                   for g in gammas) / self.prob.n


def _pick_tags(probs: Sequence[TagProblem], los: Sequence[RefineResult], max_tags: int) -> List[int]:
    """Up to ``max_tags`` tags with the best LoS quality, spread out (greedy farthest-point on
    the LoS positions among the better half)."""
    idx = [i for i in range(len(probs)) if np.all(np.isfinite(los[i].x)) and probs[i].n >= 10]
    if len(idx) <= max_tags:
        return idx
    idx.sort(key=lambda i: -los[i].quality)
    pool = idx[: max(max_tags, len(idx) // 2)]
    chosen = [pool[0]]
    while len(chosen) < max_tags:
        d = [min(np.linalg.norm(los[i].x - los[j].x) for j in chosen) for i in pool]
        chosen.append(pool[int(np.argmax(d))])
    return chosen


def joint_refine(probs: Sequence[TagProblem], x0s: Sequence[np.ndarray], frame: WallFrame, az: float, el: float,
                 s: float, gamma0: float = -0.5, sigma_rad: float = 0.1, max_nfev: int = 100,
                 angle_bounds_rad: float = math.radians(60), gamma_bounds=(-1.0, 0.0)):
    """Joint robust LS of the wall (az, el, s) and every tag's (free) position, offsets and
    Gamma. Returns (az, el, s, positions (m, 3), gammas (m,), mean cos r)."""
    probs = list(probs)
    nf = [int(p.free.sum()) for p in probs]
    G = [0 if p.fixed_offsets else p.n_groups for p in probs]
    sizes = [f + g + 1 for f, g in zip(nf, G)]
    starts = np.concatenate([[3], 3 + np.cumsum(sizes)]).astype(int)
    rows = np.concatenate([[0], np.cumsum([p.n for p in probs])]).astype(int)
    x0s = [np.clip(np.asarray(x, dtype=np.float64), p.lo, p.hi) for x, p in zip(x0s, probs)]

    def model_phase(prob, x, gam, normal, offset):
        d0 = np.linalg.norm(prob.xyz - x, axis=1)
        d1 = np.linalg.norm(prob.xyz - _image(x, normal, offset), axis=1)
        k = TWO_PI / prob.lam
        h = np.exp(-1j * k * d0) / d0 + gam * np.exp(-1j * k * d1) / d1
        return -2.0 * np.angle(h)

    def unpack_tag(v, i):
        p = probs[i]
        b = v[starts[i]:starts[i + 1]]
        x = x0s[i].copy()
        x[p.free] = b[:nf[i]]
        th = b[nf[i]:nf[i] + G[i]]
        return x, th, b[-1]

    def fun(v):
        normal = frame.normal(v[0], v[1])
        offset = float(normal @ frame.origin + v[2])
        out = np.empty(rows[-1])
        for i, p in enumerate(probs):
            x, th, gam = unpack_tag(v, i)
            r = p.phase - model_phase(p, x, gam, normal, offset)
            if G[i]:
                r = r - th[p.group]
            out[rows[i]:rows[i + 1]] = wrap(r)
        return out

    v0 = [az, el, s]
    lb = [az - angle_bounds_rad, el - angle_bounds_rad, 0.05]
    ub = [az + angle_bounds_rad, el + angle_bounds_rad, np.inf]
    normal0 = frame.normal(az, el)
    off0 = float(normal0 @ frame.origin + s)
    for i, p in enumerate(probs):
        x = x0s[i]
        z = np.exp(1j * (p.phase - model_phase(p, x, gamma0, normal0, off0)))
        th = [np.angle(z[p.group == g].sum()) for g in range(G[i])]
        v0 += list(x[p.free]) + th + [gamma0]
        lb += list(p.lo[p.free] - 0.05) + [-np.inf] * G[i] + [gamma_bounds[0]]
        ub += list(p.hi[p.free] + 0.05) + [np.inf] * G[i] + [gamma_bounds[1]]
    v0, lb, ub = np.array(v0), np.array(lb), np.array(ub)
    v0 = np.clip(v0, lb + 1e-9, ub - 1e-9)
    sp = lil_matrix((rows[-1], len(v0)), dtype=np.int8)
    sp[:, :3] = 1
    for i in range(len(probs)):
        sp[rows[i]:rows[i + 1], starts[i]:starts[i + 1]] = 1
    try:
        sol = least_squares(fun, v0, bounds=(lb, ub), loss="soft_l1", f_scale=max(0.3, 3 * sigma_rad),
                            max_nfev=max_nfev, x_scale="jac", diff_step=1e-4, jac_sparsity=sp, tr_solver="lsmr")
        v = sol.x
    except (ValueError, np.linalg.LinAlgError):
        v = v0
    pos = np.array([unpack_tag(v, i)[0] for i in range(len(probs))])
    gam = np.array([unpack_tag(v, i)[2] for i in range(len(probs))])
    r = fun(v)
    return float(v[0]), float(v[1]), float(v[2]), pos, gam, float(np.mean(np.cos(r)))


def estimate_wall(probs: Sequence[TagProblem], los: Sequence[RefineResult], max_tags: int = 8,
                  azimuths_deg: Sequence[float] = (-20.0, 0.0, 20.0),
                  elevations_deg: Sequence[float] = (0.0,), s_step_m: float = 0.03, s_extent_m: float = 1.0,
                  radius_m: float = 0.3, n_points: int = 300, gammas: Sequence[float] = (-0.3, -0.6),
                  n_starts: int = 3, n_alternations: int = 2, lobe_steps: Sequence[int] = (-2, -1, 1, 2),
                  sigma_rad: float = 0.1,
                  seed: int = 0) -> WallEstimate:
    """Estimate the shared wall from every tag's reads (see the module doc).

    ``probs``/``los``: each tag's problem and line-of-sight ML estimate (same order).
    Coarse grid: ``azimuths_deg`` x ``elevations_deg`` (relative to the frame) x ``s`` from the
    median LoS tag depth to the deepest LoS tag + ``s_extent_m`` in ``s_step_m`` steps.
    Raises ValueError when no tag has a usable LoS estimate.
    """
    t0 = time.process_time()
    rng = np.random.default_rng(seed)
    sel = _pick_tags(probs, los, max_tags)
    if not sel:
        raise ValueError("estimate_wall: no tag with a usable line-of-sight estimate")
    all_ant = np.concatenate([probs[i].xyz for i in sel])
    xs = np.array([los[i].x for i in sel])
    frame = make_frame(all_ant, xs)
    caches = [_TagCache(probs[i], los[i].x, radius_m, n_points, rng) for i in sel]
    coarse = []
    for el in np.radians(elevations_deg):
        for az in np.radians(azimuths_deg):
            n = frame.normal(az, el)
            depth = (xs - frame.origin) @ n
            for s in np.arange(float(np.median(depth)), float(depth.max()) + s_extent_m + 1e-9, s_step_m):
                offset = float(n @ frame.origin + s)
                # every antenna must stay on the near side
                if np.any(all_ant @ n >= offset):
                    continue
                sc = sum(c.best(n, offset, gammas) for c in caches)
                coarse.append((sc / len(caches), float(az), float(el), float(s)))
    if not coarse:
        raise ValueError("estimate_wall: no candidate wall behind the tags")
    coarse.sort(key=lambda t: -t[0])
    starts: List[Tuple[float, float, float, float]] = []
    for c in coarse:
        if all(abs(c[3] - b[3]) > 0.04 or abs(c[1] - b[1]) > 1e-6 or abs(c[2] - b[2]) > 1e-6 for b in starts):
            starts.append(c)
        if len(starts) >= n_starts:
            break
    best = None
    sp = [probs[i] for i in sel]
    for c in starts:
        # start each tag at its best ball point for this wall
        n = frame.normal(c[1], c[2])
        off = float(n @ frame.origin + c[3])
        x0s = [cache.pts[int(np.argmax(cache.scores(n, off, -0.5)))] for cache in caches]
        res = joint_refine(sp, x0s, frame, c[1], c[2], c[3], sigma_rad=sigma_rad)
        if best is None or res[5] > best[5]:
            best = res
    lam = float(np.median(np.concatenate([probs[i].lam for i in sel])))

    def alternate(best, rounds):
        # re-locate every search tag over its whole box with the current wall (tags the wall
        # pulled into another phase lobe come back), then refit the wall jointly
        for _ in range(rounds):
            az, el, s, pos, gam, score = best
            w = frame.wall(az, el, s, float(np.median(gam)))
            x0s = [locate_with_wall(probs[i], [w], los[i], n_particles=4000, sigma_rad=sigma_rad,
                                    rng=rng).x for i in sel]
            res = joint_refine(sp, x0s, frame, az, el, s, gamma0=float(np.median(gam)), sigma_rad=sigma_rad)
            if res[5] <= score + 1e-5:
                break
            best = res
        return best

    best = alternate(best, n_alternations)
    # the joint likelihood has local optima about lambda/8 apart in the wall distance: try the
    # neighbouring lobes (wall moved by k lambda/8, tags re-located, joint refit), keep the best
    base = best
    for k in lobe_steps:
        az, el, s, pos, gam, score = base
        trial = alternate((az, el, s + k * lam / 8.0, pos, gam, -np.inf), 1)
        if trial[5] > best[5] + 1e-5:
            best = trial
    az, el, s, pos, gam, score = best
    los_score = float(np.sum([los[i].loglik for i in sel]) / np.sum([probs[i].n for i in sel]))
    wall = frame.wall(az, el, s, float(np.median(gam)))
    return WallEstimate(wall, frame, az, el, s, score, los_score, [probs[i].epc for i in sel], pos, gam,
                        time.process_time() - t0, coarse[:10])


def wall_profile(prob: TagProblem, pos: np.ndarray, walls: Sequence[Wall], gamma: float,
                 block: int = 1 << 21) -> np.ndarray:
    """Offsets-profiled likelihood / n of positions ``pos`` (M, 3) under the first-order image
    model with the planes ``walls`` (all with reflection coefficient ``gamma``): the
    known-wall analogue of :func:`.refine.profile_loglik`."""
    pos = np.asarray(pos, dtype=np.float64)
    planes = [(w.unit_normal(), float(np.asarray(w.point, dtype=np.float64) @ w.unit_normal())) for w in walls]
    k = (TWO_PI / prob.lam).astype(np.float32)
    ephi = np.exp(1j * prob.phase).astype(np.complex64)
    oh = _onehot(prob)
    out = np.empty(len(pos))
    nb = max(1, block // max(1, prob.n))
    for s in range(0, len(pos), nb):
        p = pos[s:s + nb]
        e0 = _path_term(k, _dist32(p, prob.xyz))
        e1 = np.zeros_like(e0)
        for n, off in planes:
            e1 += _path_term(k, _dist32(_image(p, n, off), prob.xyz))
        out[s:s + nb] = _wall_scores(ephi, oh, prob.fixed_offsets, e0, e1, gamma)
    return out / max(1, prob.n)


def locate_with_wall(prob: TagProblem, walls: Sequence[Wall], los: Optional[RefineResult] = None,
                     n_particles: int = 12000, n_per_gamma: int = 2, gammas: Sequence[float] = (-0.3, -0.6),
                     sigma_rad: float = 0.1, rng=None, seed: int = 0) -> RefineResult:
    """Known-wall ML over the whole box: ``n_particles`` uniform positions scored by
    :func:`wall_profile` for each trial Gamma, the ``n_per_gamma`` best separated peaks of
    each (plus the LoS estimate) refined by :func:`.refine.refine_ml_walls` (position,
    offsets, one Gamma per wall); the highest likelihood wins, the LoS fit ``los`` competing
    too (a wrong wall cannot make the fit worse). Unlike a ball search around the LoS
    estimate this recovers tags whose LoS estimate the wall pulled by more than a half
    wavelength."""
    from .refine import candidate_peaks, refine_ml_walls

    rng = rng if rng is not None else np.random.default_rng(seed)
    pos = prob.lo + (prob.hi - prob.lo) * rng.random((int(n_particles), 3))
    lam = float(np.median(prob.lam))
    cands = []
    for g in gammas:
        sc = wall_profile(prob, pos, walls, g)
        cands.extend((c, g) for c in candidate_peaks(pos, sc, n_per_gamma, 0.25 * lam))
    if los is not None and np.all(np.isfinite(los.x)):
        cands.append((los.x, float(np.mean(gammas))))
    best = los
    for c, g in cands:
        r = refine_ml_walls(prob, c, list(walls), gamma0=g, sigma_rad=sigma_rad, margin_m=0.0)
        if best is None or r.loglik > best.loglik:
            best = r
    return best
