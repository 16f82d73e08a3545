"""The compiled fine-fit block sums (dsp/native/src/finefit.c) against the numpy kernel
``dsp.gen2.batch.fine_block_sums`` on real ``BatchPrimitive``s over random windows."""

import numpy as np
import pytest

from dsp.gen2 import batch
from dsp.gen2.batch import BatchPrimitive
from dsp.native import finefit
from tests.native_util import numpy_only, require


def _case(rng, decim, levels="chips", Dk=None, n_frames=None):
    """Random frames over random windows: returns the fine_block_sums argument tuple."""
    W = int(rng.integers(3, 12))
    R = int(n_frames if n_frames is not None else rng.integers(1, 40))
    K = int(rng.integers(20, 301))
    Dk = int(Dk if Dk is not None else rng.integers(1, 9))
    ell = rng.uniform(4.0, 40.0, R)
    rows = rng.integers(0, W, R)
    # reply starts: mostly inside the window, some before its first sample (i0 clamps to 0)
    start = rng.uniform(-30.0, 200.0, R)
    start[rng.random(R) < 0.1] = rng.integers(0, 100)        # integer starts (zero fraction)
    i0 = np.maximum(np.floor(start).astype(np.int64), 0)
    # blocks: the frame's span, some rows shorter (nbk < N), one row always the longest
    span = np.ceil(start + ell * K).astype(np.int64) - i0
    nb_full = np.maximum(span // Dk, 1)
    nbk = np.where(rng.random(R) < 0.4, np.maximum((nb_full * rng.uniform(0.1, 1.0, R)).astype(np.int64), 1),
                   nb_full)
    N = int(nbk.max()) + int(rng.integers(0, 3))
    # windows long enough for every frame's blocks (the numpy slice must hold nbk * Dk samples)
    need = np.zeros(W, dtype=np.int64)
    np.maximum.at(need, rows, i0 + nbk * Dk)
    xs = []
    for w in range(W):
        n = int(need[w] + rng.integers(0, 50))
        x = (rng.normal(size=n) + 1j * rng.normal(size=n)) * 10.0 ** rng.uniform(-4, 2)
        xs.append(x.astype(np.complex64))
    # primitive spans: some windows covered only in part (nbr < nbk, or i0 before lo)
    lens = np.array([len(x) for x in xs])
    lo = np.where(rng.random(W) < 0.3, rng.integers(0, 80, W), 0)
    hi = np.where(rng.random(W) < 0.4, (lens * rng.uniform(0.2, 1.0, W)).astype(np.int64), lens)
    prim = BatchPrimitive(xs, decim, lo, hi)
    if levels == "chips":
        chips = rng.choice([-1.0, 0.0, 1.0], size=(R, K), p=[0.45, 0.1, 0.45])
    else:                                  # wide float levels
        chips = rng.normal(size=(R, K)) * 10.0 ** rng.uniform(-6, 6, (R, 1))
    cum = np.concatenate((np.zeros((R, 1)), np.cumsum(chips, axis=1)), axis=1)
    return xs, prim, rows, start, ell, i0, nbk, Dk, N, cum


def _compare(args, exact_segs):
    with numpy_only():
        assert finefit.fine_block_sums(*args) is None            # switched off: the caller's numpy
        ref = batch.fine_block_sums(*args)
    got = finefit.fine_block_sums(*args)
    assert got is not None
    wv, segs, sw, sww, sx, sxw, sxx = got
    rwv, rsegs, rsw, rsww, rsx, rsxw, rsxx = ref
    assert wv.shape == rwv.shape and wv.dtype == np.float64
    assert segs.shape == rsegs.shape and segs.dtype == np.complex64
    assert sx.dtype == sxw.dtype == np.complex128
    # the model: np.interp's formula and the same float64 operations, so the same values
    np.testing.assert_array_equal(wv, rwv)
    if exact_segs:
        np.testing.assert_array_equal(segs, rsegs)
    else:
        np.testing.assert_allclose(segs, rsegs, rtol=1e-6, atol=1e-6 * np.abs(rsegs).max(initial=0.0))
    # sums: to 1e-12 of the sum of the terms' magnitudes (the sums' order differs, not their terms)
    aw = np.abs(rwv)
    ax = np.abs(rsegs.astype(np.complex128))
    for g, r, mag in ((sw, rsw, aw.sum(axis=1)), (sww, rsww, (aw * aw).sum(axis=1)),
                      (sx.real, rsx.real, ax.sum(axis=1)), (sx.imag, rsx.imag, ax.sum(axis=1)),
                      (sxw.real, rsxw.real, (ax * aw).sum(axis=1)), (sxw.imag, rsxw.imag, (ax * aw).sum(axis=1)),
                      (sxx, rsxx, (ax * ax).sum(axis=1))):
        assert np.all(np.abs(g - r) <= 1e-12 * mag + 1e-300), np.max(np.abs(g - r) / np.maximum(mag, 1e-300))
    return ref


@pytest.mark.parametrize("decim", [1, 2])
@pytest.mark.parametrize("seed", range(6))
def test_matches_numpy(decim, seed):
    require(finefit.available)
    rng = np.random.default_rng(100 * decim + seed)
    args = _case(rng, decim, levels="chips" if seed % 3 else "wide")
    ref = _compare(args, exact_segs=True)
    wv, segs = ref[0], ref[1]
    assert np.any(wv != 0) and np.any(segs != 0)                # a case with content


def test_primitive_shorter_than_blocks():
    """decim 1, windows covered in part: rows whose blocks run past the primitive's span have
    zero block sums there (nbr < nbk) while the model stays; the C kernel does the same."""
    require(finefit.available)
    rng = np.random.default_rng(7)
    xs, prim, rows, start, ell, i0, nbk, Dk, N, cum = _case(rng, 1, Dk=3, n_frames=30)
    hi = prim.lo + prim.ns // 3                                   # a third of each window
    prim = BatchPrimitive(xs, 1, prim.lo, hi)
    args = (xs, prim, rows, start, ell, i0, nbk, Dk, N, cum)
    ref = _compare(args, exact_segs=True)
    wv, segs = ref[0], ref[1]
    short = [r for r in range(len(rows)) if nbk[r] > 1 and np.all(segs[r, nbk[r] - 1] == 0)]
    assert short and all(np.any(wv[r, :nbk[r]] != 0) for r in short)


@pytest.mark.parametrize("Dk", [4, 5, 8, 13, 64, 65, 150])
def test_direct_block_sums_exact_numpy_order(Dk):
    """decim > 1: the block sums follow numpy's pairwise float32 order (bit-identical), for
    block lengths in each of its branches (< 4 sequential, <= 64 four partial sums, recursion)."""
    require(finefit.available)
    rng = np.random.default_rng(Dk)
    args = _case(rng, 2, Dk=Dk, n_frames=8)
    _compare(args, exact_segs=True)


def test_interp_edges_and_clamping():
    """Block edges exactly on chip boundaries, before chip 0 and past chip K (np.interp clamps)."""
    require(finefit.available)
    rng = np.random.default_rng(11)
    xs, prim, rows, start, ell, i0, nbk, Dk, N, cum = _case(rng, 1, Dk=4, n_frames=12)
    ell = np.full(len(rows), 8.0)                                 # block edges on half chips
    start = np.round(start).astype(np.float64)
    start[:3] = -40.0                                            # 5 chips before the first block
    i0 = np.maximum(np.floor(start).astype(np.int64), 0)
    nbk = np.minimum(nbk, N)
    _compare((xs, prim, rows, start, ell, i0, nbk, Dk, N, cum), exact_segs=True)
    # a frame whose blocks run far past chip K: its model level is 0 there (clamped primitive)
    K = cum.shape[1] - 1
    got = finefit.fine_block_sums(xs, prim, rows, start, ell, i0, nbk, Dk, N, cum)
    past = (i0[:, None] + Dk * np.arange(N)[None, :] - start[:, None]) / ell[:, None] > K
    assert np.all(got[0][past] == 0.0)


def test_empty_and_refused_inputs():
    require(finefit.available)
    rng = np.random.default_rng(3)
    xs, prim, rows, start, ell, i0, nbk, Dk, N, cum = _case(rng, 2, Dk=4, n_frames=5)
    # no frames
    got = finefit.fine_block_sums(xs, prim, rows[:0], start[:0], ell[:0], i0[:0], nbk[:0], Dk, N, cum[:0])
    assert got is not None and got[0].shape == (0, N) and got[1].shape == (0, N)
    # nbk beyond N, a block span past the window, float32 positions: left to numpy (None)
    bad = nbk.copy()
    bad[2] = N + 1
    assert finefit.fine_block_sums(xs, prim, rows, start, ell, i0, bad, Dk, N, cum) is None
    big = nbk.copy()
    big[1] = N
    longer = i0.copy()
    longer[1] = len(xs[rows[1]])
    assert finefit.fine_block_sums(xs, prim, rows, start, ell, longer, big, Dk, N, cum) is None
    assert finefit.fine_block_sums(xs, prim, rows, start.astype(np.float32), ell, i0, nbk, Dk, N, cum) is None
    # decim 1: a frame naming a window the primitive does not have
    xs1, prim1, rows1, start1, ell1, i01, nbk1, Dk1, N1, cum1 = _case(rng, 1, Dk=4, n_frames=5)
    wrong = rows1.copy()
    wrong[0] = len(prim1.rows)
    assert finefit.fine_block_sums(xs1, prim1, wrong, start1, ell1, i01, nbk1, Dk1, N1, cum1) is None


def test_realistic_batch_matches():
    """The benchmark's batch (EPC frames: K = 12 + 2 * 128 chips, ell 25, Dk 4) both ways."""
    require(finefit.available)
    args = realistic_batch(np.random.default_rng(5), 1, n_frames=40)
    _compare(args, exact_segs=True)
    args = realistic_batch(np.random.default_rng(6), 2, n_frames=40)
    _compare(args, exact_segs=True)


def realistic_batch(rng, decim, n_frames=120, K=12 + 2 * 128, ell=25.0, Dk=4):
    """EPC-like frames: one window each, reply start 40-60 samples in, FM0-like +-1 chips."""
    R = n_frames
    start = rng.uniform(40.0, 60.0, R)
    ells = ell * (1.0 + rng.uniform(-0.01, 0.01, R))
    i0 = np.floor(start).astype(np.int64)
    n_win = int(np.ceil(60 + ell * 1.02 * K)) + 80
    xs = [((rng.normal(size=n_win) + 1j * rng.normal(size=n_win)) * 0.01).astype(np.complex64) for _ in range(R)]
    lens = np.array([len(x) for x in xs])
    i1 = np.minimum(np.ceil(start + ells * K).astype(np.int64), lens)
    nbk = (i1 - i0) // Dk
    N = int(nbk.max())
    prim = BatchPrimitive(xs, decim, np.full(R, 20), lens)
    chips = rng.choice([-1.0, 1.0], size=(R, K))
    cum = np.concatenate((np.zeros((R, 1)), np.cumsum(chips, axis=1)), axis=1)
    return xs, prim, np.arange(R), start, ells, i0, nbk, Dk, N, cum


def _ab_table(repeat: int = 5, inner: int = 20) -> None:
    """Stage A/B (not a test): numpy vs C fine_block_sums on the realistic batch, best of
    ``repeat`` (ms per call; noisy on a shared machine). ``python -m tests.test_native_finefit``"""
    import time

    from dsp import native

    def best(f):
        t = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            for _ in range(inner):
                f()
            t.append((time.perf_counter() - t0) / inner)
        return min(t)

    print(f"fine_block_sums A/B (EPC frames K = 268 chips, ell 25, Dk 4), best of {repeat}; "
          f"compiled kernel available: {finefit.available()}")
    print(f"{'frames':>7}{'decim':>6}{'numpy ms':>10}{'C ms':>8}{'speedup':>9}")
    for decim in (1, 2):
        for R in (30, 120):
            a = realistic_batch(np.random.default_rng(R), decim, n_frames=R)
            prev = native.set_enabled(False)
            tn = best(lambda: batch.fine_block_sums(*a))
            native.set_enabled(prev)
            if not finefit.available():
                print(f"{R:>7}{decim:>6}{tn * 1e3:>10.3f}{'-':>8}{'-':>9}")
                continue
            tc = best(lambda: finefit.fine_block_sums(*a))
            print(f"{R:>7}{decim:>6}{tn * 1e3:>10.3f}{tc * 1e3:>8.3f}{tn / tc:>8.1f}x")


if __name__ == "__main__":
    _ab_table()
