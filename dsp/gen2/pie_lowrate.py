"""The PIE decoder's low-rate path, vectorized over candidate frames (:class:`_LowrateBatch`).

Below 1 MS/s envelope rate a Gen2 PW (>= 2 us) can span fewer than 2 samples, where no sample of
a pulse may reach the trigger's fall level. :class:`dsp.gen2.pie.PieDecoder` then decodes the
frames at its candidate delimiters from the *cumulative deficit* (the integral of
(high - env) / (high - low), which grows by exactly PW per low pulse whatever the sampling):
the preamble from the deficit's half-area points, each data symbol by a best fit of data-0,
data-1 or "no pulse" on a sample-level pulse model (:func:`_pulse_cells`, edge smoothing of
``_LR_BETAS`` samples) at ``_LR_OFFS`` timing offsets. ``PieDecoder._lowrate_decode`` is the
one-frame reference of the same decisions. Sample n of the envelope integrates
[n - 1/2, n + 1/2) (positions in envelope samples).
"""

import math

import numpy as np

from ..indexing import ix
from .commands import MIN_COMMAND_BITS as MIN_BITS
from .pie_evidence import EVIDENCE_MAX_BITS

# frames whose PW measures below this many envelope samples are decoded from the cumulative
# deficit (see PieDecoder._lowrate); the path exists only at rates where a Gen2 PW (>= 2 us)
# can be that short
LOW_PW = 2.5
#: "samples may still come": a frame cannot be decided yet
_NEED_MORE = object()

# timing offsets (samples) tried for the next pulse by the low-rate decoder's ML step
_LR_OFFS = np.array([-0.3, 0.0, 0.3])
# hypothesis rows of the ML step: timing offset, data-0/data-1 of the next pulse, and of the
# pulse after it (2 = none)
_LR_OFF1 = np.tile(np.repeat(_LR_OFFS, 3), 2)
_LR_SEL1 = np.repeat([0, 1], ix(3 * _LR_OFFS.size))
_LR_SEL2 = np.tile([0, 1, 2], 2 * _LR_OFFS.size)
_LR_NH = 6 * _LR_OFFS.size + 1
# edge-smoothing widths (samples) the low-rate decoder chooses from
_LR_BETAS = (0.0, 0.5, 1.0, 1.5)
# two consecutive samples whose deficits sum below this are carrier (the end of a pulse)
_LR_QUIET = 0.4


def _pulse_cells(n_lo: int, n_hi: int, centres: np.ndarray, hp: float, beta: float) -> np.ndarray:
    """Deficit of samples n_lo..n_hi (sample n integrates [n - 1/2, n + 1/2)) for unit-deficit
    pulses [c - hp, c + hp) at ``centres`` (shape (..., Q); a pulse far before n_lo adds 0), each smoothed by a
    box of ``beta`` samples (0: ideal edges); summed over the last axis: shape (..., n)."""
    b = np.arange(n_lo, n_hi + 2, dtype=float) - 0.5                   # sample boundaries
    lo = (centres - hp)[..., None]
    w = 2.0 * hp
    if beta <= 0:
        F = np.minimum(np.maximum(b - lo, 0.0), w)
    else:
        def R(t):                                                       # integral of min(max(t - lo, 0), w)
            x = np.maximum(t - lo, 0.0)
            y = np.minimum(x, w)
            return y * (x - 0.5 * y)
        F = (R(b + 0.5 * beta) - R(b - 0.5 * beta)) * (1.0 / beta)
    F = F.sum(axis=-2)
    return F[..., 1:] - F[..., :-1]


# model values at or below this are carrier: the smoothed pulse integrals of samples a pulse
# does not touch are 0 but for rounding (~1e-12 for the one-frame decoder's far-away placeholder
# pulses), which must not decide whether a sample counts as carrier
_LR_ZERO = 1e-9


class _More(Exception):
    """The low-rate decoder needs envelope samples past those it was given."""


# boundary columns of _LowrateBatch._step (distance in samples from the window's end)
_BACK = np.arange(4096, -1, -1)
# status of a frame in _LowrateBatch
_LR_ALIVE, _LR_NONE, _LR_MORE = 0, 1, 2


class _LowrateBatch:
    """:meth:`PieDecoder._lowrate_decode` for many candidate delimiters at once (vectorized over
    frames; see :meth:`PieDecoder._lowrate_many`). Frame f reads the deficit
    u_f(n) = (high_f - env(n)) / (high_f - low_f) of samples s_f, s_f + 1, ... up to (not
    including) ``lim_f``: the stream's available end (with 64 samples of carrier after it at the
    end of the stream) or its first NaN sample. A frame that must read further ends as
    ``_NEED_MORE`` (samples may still come) or None, as the one-frame decoder's ``_More``.
    ``dec``: the calling :class:`dsp.gen2.pie.PieDecoder` (its envelope buffer and limits)."""

    def __init__(self, dec, f0, r0, lo, hi, prev, final: bool):
        self.dec = dec
        F = f0.size
        self.f0, self.r0 = f0.astype(float), r0.astype(float)
        self.lo, self.hi, self.prev = lo, hi, prev
        with np.errstate(divide="ignore", invalid="ignore"):
            self.scale = 1.0 / (hi - lo)
        s = np.floor(f0).astype(np.int64) - 2
        self.s = s
        self.off = 0.5 - s                      # fractional position t -> local index int(t + off)
        buf, b0 = dec._buf, dec._buf0
        avail = b0 + buf.size if final else min(b0 + buf.size, dec._scan - 2)
        self.avail = avail
        self.status = np.where(s < b0, _LR_NONE, _LR_ALIVE).astype(np.int8)
        seg = buf[:max(avail - b0, 0)]
        nanpos = np.flatnonzero(seg != seg) + b0
        if nanpos.size:
            k = np.searchsorted(nanpos, s)
            nan_at = np.where(k < nanpos.size, nanpos[np.minimum(k, nanpos.size - 1)], avail)
        else:
            nan_at = np.full(F, avail, dtype=np.int64)
        has_nan = nan_at < avail
        lim = np.where(has_nan, nan_at, avail + 64 if final else avail)
        self.N = lim - s                         # local index of the first sample no read may touch
        self.lim = lim
        self.more = np.where(has_nan | final, _LR_NONE, _LR_MORE).astype(np.int8)
        alive = self.status == _LR_ALIVE
        self.e0 = int(s[alive].min()) if alive.any() else b0
        self.env = buf[self.e0 - b0:max(avail - b0, self.e0 - b0)].astype(np.float64)
        self.W = 0
        self._grow(int(math.ceil(dec.delim_hi + 8.0 * dec.tari_hi)) + 64)

    # ---------------------------------------------------------------- samples
    def U(self, a, n):
        """Deficit of frames ``a`` at absolute samples ``n`` (shape (A,) or (A, K); 0 at and after
        the available end: the carrier appended at the end of the stream)."""
        v = self.env[np.clip(n - self.e0, 0, max(self.env.size - 1, 0))] if self.env.size else np.zeros(n.shape)
        hi, sc = self.hi[a], self.scale[a]
        if n.ndim == 2:
            hi, sc = hi[:, None], sc[:, None]
        return np.where(n < self.avail, (hi - v) * sc, 0.0)

    def _grow(self, W: int) -> None:
        """Local deficit ``Uh`` and its cumulative sum ``Cl`` (Cl[:, j] = sum of u[:j], summed in
        sample order as the one-frame decoder does) over the first ``W`` samples of each frame."""
        W = int(W)
        if W <= self.W:
            return
        F = self.s.size
        Uh = self.U(np.arange(F), self.s[:, None] + np.arange(W))
        Cl = np.zeros((F, W + 1))
        np.cumsum(Uh, axis=1, out=Cl[:, 1:])
        self.Uh, self.Cl, self.W = Uh, Cl, W

    def _kill(self, a, bad, code=None) -> None:
        """Frames a[bad] end: None (code _LR_NONE) or as reading past their samples (default)."""
        if bad.any():
            ab = a[bad]
            ab = ab[self.status[ab] == _LR_ALIVE]
            self.status[ab] = self.more[ab] if code is None else code

    def _local(self, a, j, grow: bool = True):
        """Local indices j (int, shape (A,) or (A, K)) of frames a: frames reading at or past
        their end are ended; returns clipped indices (the local arrays grown to cover them)."""
        N = self.N[a] if j.ndim == 1 else self.N[a][:, None]
        bad = j >= N
        if bad.any():
            self._kill(a, bad if j.ndim == 1 else bad.any(axis=1))
        ok = ~bad
        if grow and ok.any():
            top = int(j[ok].max())
            if top + 1 > self.W:
                self._grow(max(2 * self.W, top + 2))
        return np.clip(j, 0, self.W - 1)

    def I(self, a, t):
        """Cumulative deficit from s at fractional positions t (exact at sample boundaries)."""
        j = t + self.off[a]
        jf = self._local(a, j.astype(np.int64))
        return self.Cl[a, jf] + (j - jf) * self.Uh[a, jf]

    def cross(self, a, lo_t, hi_t, target):
        """First t in [lo_t, hi_t] where I reaches target (hi_t when it never does)."""
        off = self.off[a]
        ja = (lo_t + off).astype(np.int64)
        jb = self._local(a, (hi_t + off).astype(np.int64))
        width = max(int((jb - ja).max()) + 1, 1) if a.size else 1
        J = ja[:, None] + np.arange(width)
        J = np.minimum(J, self.W - 1)
        inside = J <= jb[:, None]
        rows = a[:, None]
        hit = inside & (self.Cl[rows, J + 1] >= target[:, None])
        found = hit.any(axis=1)
        j = ja + hit.argmax(axis=1)
        j = np.minimum(j, self.W - 1)
        v = self.Uh[a, j]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (j - off) + np.where(v > 0, (target - self.Cl[a, j]) / np.where(v > 0, v, 1.0), 0.0)
        t = np.minimum(np.maximum(t, lo_t), hi_t)
        return np.where(found, t, hi_t)

    def span(self, a, lo_t, hi_t):
        """(half-mass point, mass) of the deficit in [lo_t, hi_t]."""
        ia, ib = self.I(a, lo_t), self.I(a, hi_t)
        return self.cross(a, lo_t, hi_t, 0.5 * (ia + ib)), ib - ia

    def pulse(self, a, c, hp_, tari_):
        return self.span(a, np.floor(c - hp_ - 0.5 + 0.5) - 0.5,
                         np.minimum(np.floor(c + hp_ + 0.5) + 0.5, c + 0.5 * tari_ + 0.5 * hp_))

    def edges_fit(self, a, c, hp_, lo_b, hi_b):
        """Two Gauss-Newton steps on the samples holding a lone pulse's edges (see the one-frame
        decoder)."""
        c = c.copy()
        go = np.ones(a.size, dtype=bool)
        s = self.s[a]
        for _ in range(2):
            kl = np.floor(c - hp_ + 0.5)
            kr = np.floor(c + hp_ + 0.5)
            go &= ~((kl == kr) | (kl - 0.5 < lo_b) | (kr + 0.5 > hi_b))
            klr = kl.astype(np.int64) - s
            krr = kr.astype(np.int64) - s
            bad = go & (krr >= self.N[a])
            self._kill(a, bad)
            go &= ~bad
            krr = self._local(a[go], krr[go]) if go.any() else krr[go]
            klr = np.clip(klr[go], 0, self.W - 1)
            cg, hg = c[go], hp_[go]
            ml = np.minimum(kl[go] + 0.5, cg + hg) - (cg - hg)
            mr = (cg + hg) - np.maximum(kr[go] - 0.5, cg - hg)
            ag = a[go]
            d = 0.5 * ((self.Uh[ag, krr] - mr) - (self.Uh[ag, klr] - ml))
            c[go] = cg + np.minimum(np.maximum(d, -0.3), 0.3)
        return c

    def alive(self, a):
        return a[self.status[a] == _LR_ALIVE]

    # ---------------------------------------------------------------- decoding
    def run(self) -> list:
        """Per frame: a one-frame ``_measure``-style dict, None or ``_NEED_MORE``."""
        dec = self.dec
        thr = dec.LR_THR
        F = self.s.size
        res: list = [None] * F
        a = np.flatnonzero(self.status == _LR_ALIVE)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            head = self._head(a, thr) if a.size else None
            if head is not None:
                self._data(*head, res)
        for f in np.flatnonzero(self.status == _LR_MORE).tolist():
            res[f] = _NEED_MORE
        return res

    def _head(self, a, thr):
        """Delimiter, data-0, RTcal, edge smoothing (as the one-frame decoder, stage by stage)."""
        dec = self.dec
        s = self.s
        r0 = self.r0[a]
        # --- data-0 pulse: from b0 the deficit reaches LR_THR, then two quiet samples follow
        b0 = np.floor(r0 + 0.5) + 0.5
        jb = (b0 + self.off[a]).astype(np.int64)
        L = int(1.2 * dec.tari_hi) + 4
        self._local(a, jb + L + 2)
        keep = self.status[a] == _LR_ALIVE
        a, b0, jb, r0 = a[keep], b0[keep], jb[keep], r0[keep]
        if a.size == 0:
            return None
        uu = self.Uh[a[:, None], np.minimum(jb[:, None] + np.arange(L + 3), self.W - 1)]
        hit = np.cumsum(uu[:, :-2], axis=1) >= thr
        k = hit.argmax(axis=1)
        quiet = (uu[:, :-1] + uu[:, 1:]) < _LR_QUIET          # pair p: samples p, p + 1
        quiet &= np.arange(L + 2) >= (k + 1)[:, None]
        ok = hit.any(axis=1) & quiet.any(axis=1)
        p = quiet.argmax(axis=1)
        self._kill(a, ~ok, _LR_NONE)
        a, b0, r0 = a[ok], b0[ok], r0[ok]
        if a.size == 0:
            return None
        e0 = b0 + p[ok] + 1.0
        c0, m0 = self.span(a, b0, e0)
        ok = (m0 >= thr) & (self.status[a] == _LR_ALIVE)
        self._kill(a, ~(m0 >= thr), _LR_NONE)
        a, b0, r0, c0, m0 = a[ok], b0[ok], r0[ok], c0[ok], m0[ok]
        if a.size == 0:
            return None
        tari_e = c0 + 0.5 * m0 - r0
        # --- RTcal pulse
        a1 = np.floor(c0 + 0.5 * m0 + 0.5) + 0.5
        tg = self.I(a, a1) + 0.5 * m0
        n1 = self.cross(a, np.maximum(a1, c0 + 1.8 * tari_e), c0 + 3.6 * tari_e + 1.0, tg)
        c1, m1 = self.pulse(a, n1, 0.5 * m0, tari_e)
        c1, m1 = self.pulse(a, c1, 0.5 * m1, tari_e)
        pw = 0.5 * (m0 + m1)
        ok = (0.0 < pw) & (pw < LOW_PW) & (np.minimum(m0, m1) >= 0.4 * pw) & (np.maximum(m0, m1) <= 1.8 * pw)
        al = self.status[a] == _LR_ALIVE
        self._kill(a, al & ~ok, _LR_NONE)
        ok &= al
        a, b0, r0, c0, c1, pw, tari_e = a[ok], b0[ok], r0[ok], c0[ok], c1[ok], pw[ok], tari_e[ok]
        if a.size == 0:
            return None
        hp = 0.5 * pw
        c0 = self.edges_fit(a, c0, hp, b0, c0 + 2.0)
        c1 = self.edges_fit(a, c1, hp, c1 - 2.0, c1 + 0.5 * tari_e + 0.25 * pw)
        # --- delimiter edges from its mass and half-mass point
        f0 = self.f0[a]
        cd, md = self.span(a, np.floor(f0 - 1.0 + 0.5) - 0.5, b0)
        fix = np.abs(md - (r0 - f0)) < 1.0
        f0 = np.where(fix, cd - 0.5 * md, f0)
        r0 = np.where(fix, cd + 0.5 * md, r0)
        rtcal = c1 - c0
        tari = np.minimum(np.maximum(c0 + 0.5 * pw - r0, rtcal / 3.0), rtcal / 2.5)
        prev = self.prev[a]
        ok = ~(prev == prev) | ~(f0 - prev < rtcal)
        ok &= np.abs(self.I(a, c1 - pw - 0.5) - self.I(a, c0 + pw + 0.5)) < 0.5 * pw
        al = self.status[a] == _LR_ALIVE
        self._kill(a, al & ~ok, _LR_NONE)
        ok &= al
        a, f0, r0, c0, c1, pw, hp, rtcal, tari = (v[ok] for v in (a, f0, r0, c0, c1, pw, hp, rtcal, tari))
        if a.size == 0:
            return None
        # --- edge smoothing: the box width that best fits the two head pulses
        sa = s[a]
        n_a, n_b = np.floor(c0 - hp - 1.5).astype(np.int64), np.floor(c0 + hp + 2.5).astype(np.int64)
        n_c, n_d = np.floor(c1 - hp - 2.5).astype(np.int64), np.floor(c1 + hp + 1.5).astype(np.int64)
        self._local(a, np.maximum(n_b, n_d) - sa)
        keep = self.status[a] == _LR_ALIVE
        a, f0, r0, c0, c1, pw, hp, rtcal, tari, sa, n_a, n_b, n_c, n_d = (
            v[keep] for v in (a, f0, r0, c0, c1, pw, hp, rtcal, tari, sa, n_a, n_b, n_c, n_d))
        if a.size == 0:
            return None
        best = np.full(a.size, np.inf)
        beta = np.zeros(a.size)
        for bt in _LR_BETAS:
            e2 = self._fit_err(a, n_a, n_b, c0, hp, bt) + self._fit_err(a, n_c, n_d, c1, hp, bt)
            better = e2 < best
            beta = np.where(better, bt, beta)
            best = np.where(better, e2, best)
        return a, f0, r0, c0, c1, pw, hp, rtcal, tari, beta

    def _fit_err(self, a, n_lo, n_hi, c, hp, beta):
        """Squared error of samples n_lo..n_hi against one unit pulse at c (box-smoothed by
        beta), in the one-frame decoder's arithmetic (the same operations on windows of the same
        length, so equal fits of two widths compare as they do there)."""
        K = n_hi - n_lo + 1
        out = np.empty(a.size)
        for k in range(int(K.min()), int(K.max()) + 1):
            g = np.flatnonzero(K == k)
            if g.size == 0:
                continue
            obs = self.U(a[g], n_lo[g, None] + np.arange(k))
            b = (n_lo[g, None] + np.arange(k + 1)).astype(float) - 0.5
            lo = (c[g] - hp[g])[:, None]
            w = (2.0 * hp[g])[:, None]
            if beta <= 0:
                F = np.minimum(np.maximum(b - lo, 0.0), w)
            else:
                def R(t):
                    x = np.maximum(t - lo, 0.0)
                    y = np.minimum(x, w)
                    return y * (x - 0.5 * y)
                F = (R(b + 0.5 * beta) - R(b - 0.5 * beta)) * (1.0 / beta)
            out[g] = ((obs - (F[:, 1:] - F[:, :-1])) ** 2).sum(axis=1)
        return out

    def _step(self, a, c, T, D1, hp, beta, n0=None):
        """The one-frame decoder's ``step`` for frames a (pulse at c, data-0 at c + T, data-1 at
        c + D1): (has a next pulse, bit, next centre, the six fit-margin terms), frames reading
        past their samples being ended. Frames with smoothing (beta > 0) must follow the
        ``n0`` frames without (see :func:`_cell_F`). Arrays hold frames on their last axis (long
        inner loops: a window has only ~4 samples)."""
        A = a.size
        if n0 is None:
            n0 = int(np.count_nonzero(beta == 0))
        n_lo = np.ceil(c + T - hp - 0.5).astype(np.int64)
        n_hi = np.floor(c + D1 + hp + 0.5).astype(np.int64)
        bad = n_hi >= self.lim[a]
        if bad.any():
            self._kill(a, bad)
        K = n_hi - n_lo + 1
        Km = int(K.max())
        # windows aligned on their last sample: boundary row j sits Km - j samples before the
        # end of sample n_hi (clamped to the window's start: cells there are 0); cell j is sample
        # n_hi - (Km - 1 - j)
        back = (_BACK[_BACK.size - Km - 1:] if Km < _BACK.size else np.arange(Km, -1, -1))[:, None]
        bnd = np.maximum((n_hi + 0.5) - back, n_lo - 0.5)                              # (Km+1, A)
        inside = back[1:] < K
        obs = self.obs(a, n_hi, back[1:], inside)                                       # (Km, A)
        w = 2.0 * hp
        # the pulse at c and the next one's six positions ((c + offset) + data-0 / data-1)
        P7 = np.empty((7, A))
        P7[0] = c
        co = c + _LR_OFFS[:, None]
        P7[1:4] = co + T
        P7[4:7] = co + D1
        F7 = _cell_F(bnd - (P7 - hp)[:, None, :], w, beta, n0)                     # (7, Km+1, A)
        G7 = F7[:, 1:] - F7[:, :-1]
        Gc = G7[0]
        G1 = G7[1:].reshape(2, 3, Km, A)
        # the pulse after the next one (data-0 / data-1 after each) reaches only the last cells:
        # rows <= jz hold none of it
        p1 = P7[1:]
        P12 = np.empty((6, 2, A))
        P12[:, 0] = p1 + T
        P12[:, 1] = p1 + D1
        P12 = P12.reshape(12, A)
        m2 = P12.min(axis=0) - hp - 0.5 * beta
        jz = int(min(max(np.floor(Km - (n_hi + 0.5 - m2) - 1e-6).min(), 0), Km))
        F2 = _cell_F(bnd[jz:] - (P12 - hp)[:, None, :], w, beta, n0)               # (12, Km+1-jz, A)
        G2t = (F2[:, 1:] - F2[:, :-1]).reshape(2, 3, 2, Km - jz, A)
        r0 = obs - Gc
        r1 = r0 - G1                                                                    # (2, 3, Km, A)
        r1a, r1b = r1[:, :, :jz], r1[:, :, jz:]
        pre = (r1a * r1a).sum(axis=2)
        r2b = r1b[:, :, None] - G2t
        S = np.empty((2, 3, 3, A))
        S[:, :, :2] = pre[:, :, None] + (r2b * r2b).sum(axis=3)
        S[:, :, 2] = pre + (r1b * r1b).sum(axis=2)
        sn = (r0 * r0).sum(axis=0)
        S9 = S.reshape(2, 9, A)
        i0 = S9[0].argmin(axis=0)
        i1 = S9[1].argmin(axis=0)
        ar = np.arange(A)
        s0, s1 = S9[0, i0, ar], S9[1, i1, ar]
        has = np.minimum(s0, s1) < sn
        one = s1 < s0
        sel = one.astype(np.int64)
        ih = np.where(one, i1, i0)
        io = np.where(one, i0, i1)
        oh, oo = ih // 3, io // 3
        kh, ko = ih % 3, io % 3
        # residuals of the chosen and the other hypothesis, (A, Km)
        rh = r1[sel, oh, :, ar]
        ro = r1[1 - sel, oo, :, ar]
        rh[:, jz:] -= np.where((kh < 2)[:, None], G2t[sel, oh, kh & 1, :, ar], 0.0)
        ro[:, jz:] -= np.where((ko < 2)[:, None], G2t[1 - sel, oo, ko & 1, :, ar], 0.0)
        obs_t = obs.T
        dm = ro - rh
        mh = obs_t - rh
        z = (mh <= _LR_ZERO) & inside.T
        zo = np.where(z, obs_t, 0.0)
        mg = np.empty((A, 6))
        mg[:, 0] = np.abs(s1 - s0)
        mg[:, 1] = np.einsum("ij,ij->i", dm, dm)
        mg[:, 2] = np.minimum(s0, s1)
        mg[:, 3] = K
        mg[:, 4] = np.einsum("ij,ij->i", zo, zo)
        mg[:, 5] = z.sum(axis=1)
        p = p1[sel * 3 + oh, ar]
        # the samples holding the chosen pulse's fall and rise, as columns
        kl = np.floor(p - hp + 0.5).astype(np.int64) - n_lo
        kr = np.floor(p + hp + 0.5).astype(np.int64) - n_lo
        gn = (kl != kr) & (kl >= 0) & (kl < K) & (kr >= 0) & (kr < K)
        sh = Km - K
        klc = np.minimum(np.maximum(kl + sh, 0), Km - 1)
        krc = np.minimum(np.maximum(kr + sh, 0), Km - 1)
        d = rh[ar, krc] - rh[ar, klc]
        corr = np.minimum(np.maximum(0.5 * d, -0.3), 0.3)
        p = np.where(gn, p + self.dec.LR_GAIN * corr, p)
        return has, one, p, mg

    def obs(self, a, n_hi, back, inside):
        """Deficit of frames a (last axis) at samples n_hi - back (rows; 0 where not ``inside``)."""
        j = (n_hi - self.s[a]) - back
        if int(j.max()) < self.W:
            return np.where(inside, self.Uh[a, np.maximum(j, 0)], 0.0)
        return np.where(inside, self.U(a, (n_hi - back).T).T, 0.0)

    def _data(self, a, f0, r0, c0, c1, pw, hp, rtcal, tari, beta, res) -> None:
        """TRcal (Query preamble), the data symbols (one ML decision per step for every frame
        still decoding) and the frame checks; fills ``res``."""
        dec = self.dec
        # frames without edge smoothing first (_cell_F forms the smoothed integrals of the others)
        order = np.argsort(beta > 0, kind="stable")
        a, f0, r0, c0, c1, pw, hp, rtcal, tari, beta = (
            v[order] for v in (a, f0, r0, c0, c1, pw, hp, rtcal, tari, beta))
        d1 = rtcal - tari
        trcal = np.full(a.size, np.nan)
        c = c1.copy()
        # the first decision after the RTcal pulse; none: a TRcal pulse may follow
        first = self._step(a, c1, tari, d1, hp, beta)
        al = self.status[a] == _LR_ALIVE
        t = np.flatnonzero(al & ~first[0])
        if t.size:
            at = a[t]
            c1t, hpt, pwt, tt, rt = c1[t], hp[t], pw[t], tari[t], rtcal[t]
            aT = np.floor(c1t + hpt + 0.5) + 0.5
            tg = self.I(at, aT) + hpt
            nT = self.cross(at, np.maximum(aT, c1t + d1[t] + pwt), c1t + 3.3 * rt + 1.0, tg)
            cT, mT = self.pulse(at, nT, hpt, tt)
            cT, mT = self.pulse(at, cT, 0.5 * mT, tt)
            cT = self.edges_fit(at, cT, hpt, cT - 2.0, cT + 0.5 * tt + 0.5 * hpt)
            ok = (0.4 * pwt <= mT) & (mT <= 1.8 * pwt)
            ok &= np.abs(self.I(at, cT - pwt - 0.5) - self.I(at, c1t + pwt + 0.5)) < 0.5 * pwt
            self._kill(at, ~ok, _LR_NONE)
            trcal[t] = cT - c1t
            c[t] = cT
        keep = self.status[a] == _LR_ALIVE
        a, f0, r0, c, pw, hp, rtcal, tari, d1, beta, trcal = (
            v[keep] for v in (a, f0, r0, c, pw, hp, rtcal, tari, d1, beta, trcal))
        first = tuple(v[keep] for v in first)
        if a.size == 0:
            return
        # --- data symbols: every frame still decoding takes one ML decision per step; the
        # decisions are kept as per-step arrays (frame row, bit, symbol length, fit terms)
        A = a.size
        worst = np.full(A, np.inf)
        T, D1 = tari.copy(), d1.copy()
        alpha = dec.LR_ALPHA
        act = np.arange(A)                       # frames (rows of the arrays above) still decoding
        maxp = dec.MAX_PULSES
        R_, B_, L_, M_ = [], [], [], []
        notr = trcal != trcal                    # no TRcal: the first decision is known already
        k = 0
        while act.size and k < maxp:
            fa = a[act]
            ca, Ta, Da = c[act], T[act], D1[act]
            if k == 0:
                has, one, p, mg = (v.copy() for v in first)
                tr_ = np.flatnonzero(~notr)
                if tr_.size:
                    st = self._step(fa[tr_], ca[tr_], Ta[tr_], Da[tr_], hp[tr_], beta[tr_])
                    for dst, src in zip((has, one, p, mg), st):
                        dst[tr_] = src
            else:
                has, one, p, mg = self._step(fa, ca, Ta, Da, hp[act], beta[act])
            has &= self.status[fa] == _LR_ALIVE
            act, one, p, mg, ca, Ta, Da = act[has], one[has], p[has], mg[has], ca[has], Ta[has], Da[has]
            L = p - ca
            piv = 0.5 * (Ta + Da)
            spread = Da - Ta
            mt = np.where(spread > 0, np.abs(L - piv) / np.where(spread > 0, spread, 1.0), 0.0)
            worst[act] = np.minimum(worst[act], np.where((L > piv) == one, mt, 0.0))
            D1[act] = np.where(one, Da + alpha * (L - Da), Da)
            T[act] = np.where(one, Ta, Ta + alpha * (L - Ta))
            R_.append(act)
            B_.append(one)
            L_.append(L)
            M_.append(mg)
            c[act] = p
            k += 1
        fr = np.concatenate(R_)
        nb = np.bincount(ix(fr), minlength=A)
        al = self.status[a] == _LR_ALIVE
        al &= (nb >= MIN_BITS) & (nb < maxp)
        if not al.any():
            return
        srt = np.argsort(fr, kind="stable")      # per frame, its decisions in order
        fr = fr[srt]
        bits = np.concatenate(B_)[srt]
        syms = np.concatenate(L_)[srt]
        mg = np.concatenate(M_)[srt]
        # --- frame checks (segments of frames with at least one decision)
        offs = np.zeros(A + 1, dtype=np.int64)
        np.cumsum(nb, out=offs[1:])
        seg_f = np.flatnonzero(nb > 0)
        seg = offs[seg_f]

        def per_frame(ufunc, v, empty):
            out = np.full(A, empty, dtype=float)
            out[seg_f] = ufunc.reduceat(v, ix(seg))
            return out

        fsum = np.zeros((A, 4))
        fsum[seg_f] = np.add.reduceat(mg[:, 2:], ix(seg), axis=0)
        var = fsum[:, 0] / np.maximum(fsum[:, 1], 1.0)
        al &= (var <= dec.LR_MAX_VAR) & (fsum[:, 2] <= dec.LR_MAX_VAR * np.maximum(fsum[:, 3], 1.0))
        den = np.maximum(mg[:, 1], dec.LR_NOISE_K * var[fr])
        g = np.where(den > 0, 0.5 * mg[:, 0] / np.where(den > 0, den, 1.0), 0.0)
        worst = np.minimum(worst, per_frame(np.minimum, g, np.inf))
        n1 = per_frame(np.add, bits.astype(float), 0.0)
        nz = nb - n1
        tari_m = np.where(nz > 0, per_frame(np.add, np.where(bits, 0.0, syms), 0.0) / np.maximum(nz, 1), tari)
        mean1 = np.where(n1 > 0, per_frame(np.add, np.where(bits, syms, 0.0), 0.0) / np.maximum(n1, 1), np.nan)
        delim = r0 - f0
        al &= (2.2 * tari_m <= rtcal) & (rtcal <= 3.3 * tari_m) & (dec.tari_lo <= tari_m) & (tari_m <= dec.tari_hi)
        al &= (n1 == 0) | (np.abs(mean1 - (rtcal - tari_m)) <= dec.DATA1_TOL * tari_m)
        tm = tari_m[fr]
        sym_bad = (syms < np.where(bits, 1.2, 0.7) * tm) | (syms > np.where(bits, 2.5, 1.35) * tm)
        al &= per_frame(np.add, sym_bad.astype(float), 0.0) == 0
        al &= (pw <= 0.8 * tari_m) & (delim >= dec.MIN_DELIM_PW * pw)
        al &= (dec.delim_spec[0] <= delim) & (delim <= dec.delim_spec[1])
        al &= ~(trcal > 3.3 * rtcal)
        end = c + 0.5 * pw
        hi, lo = self.hi[a], self.lo[a]
        depth = np.minimum(np.maximum(1.0 - lo / hi, 0.0), 1.0)
        margin = np.minimum(np.maximum(worst, 0.0), 0.5)
        al &= margin >= dec.LR_MIN_MARGIN
        ok = np.flatnonzero(al)
        if ok.size == 0:
            return
        chars = (bits.astype(np.uint8) + 48).tobytes().decode("ascii")
        sl = syms.tolist()
        todo = np.where(offs[1:] - offs[:-1] <= EVIDENCE_MAX_BITS, -np.inf, np.nan)   # evidence: see _add_evidence
        vals = np.stack([f0, end, delim, tari_m, rtcal, trcal, pw, hi, lo, depth, margin, np.ones(A), todo],
                        axis=1)[ok].tolist()
        has_tr = (trcal == trcal)[ok].tolist()
        for j, r in enumerate(ok.tolist()):
            o0, o1 = int(offs[r]), int(offs[r + 1])
            res[int(a[r])] = {"valid": [True], "bits": chars[o0:o1], "offs": [0, o1 - o0], "sym": sl[o0:o1],
                              "has_tr": [has_tr[j]], "vals": [vals[j]]}


def _cell_F(x, w, beta, n0: int):
    """Integral up to a sample boundary of a unit-deficit pulse of width ``w`` whose low starts
    ``x`` samples before that boundary, edges smoothed by a box of ``beta`` samples (0: ideal).
    ``x`` (a temporary: overwritten with the result) has frames on its last axis; ``w`` and
    ``beta`` hold one value per frame, the first ``n0`` frames having beta 0 and the others > 0
    (the smoothed integral is formed for those only)."""
    h = x[..., :n0]
    np.maximum(h, 0.0, out=h)
    np.minimum(h, w[:n0], out=h)
    if n0 < x.shape[-1]:
        xs, ws, bs = x[..., n0:], w[n0:], beta[n0:]
        hb = 0.5 * bs
        r1 = _ramp_integral(xs + hb, ws)
        r1 -= _ramp_integral(xs - hb, ws)
        r1 *= 1.0 / bs
        xs[...] = r1
    return x


def _ramp_integral(t, w):
    """Integral of min(max(t, 0), w) from -inf to t (``t`` is overwritten)."""
    np.maximum(t, 0.0, out=t)
    y = np.minimum(t, w)
    y2 = 0.5 * y
    t -= y2
    t *= y
    return t
