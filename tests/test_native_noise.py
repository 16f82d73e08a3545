"""The compiled noise statistics (dsp/native/src/noise.c) against dsp.gen2.batch.noise_stats_rows.

The numpy reference runs with the native kernels switched off, so it stays the numpy code
after the hook in batch.noise_stats_rows lands. The robust variance is float32 order
statistics and float32 arithmetic (no sums), so it must agree exactly; the block variance
involves the row mean and cumulative sums (float64), compared to 1e-12 relative.
"""

import numpy as np
import pytest

from dsp.gen2 import batch
from dsp.gen2.channel_fit import LN2
from dsp.native import noise as native_noise
from tests.native_util import numpy_only, require

RTOL = 1e-12


def _reference(x, ell):
    with numpy_only(), np.errstate(all="ignore"):   # overflow to inf, NaN ell cast: expected
        return batch.noise_stats_rows(x, ell)


def _check(x, ell):
    ref_var, ref_bv = _reference(x, ell)
    got = native_noise.noise_stats_rows(x, ell)
    assert got is not None
    var, bv = got
    assert var.dtype == np.float64 and bv.dtype == np.float64
    assert var.shape == ref_var.shape and bv.shape == ref_bv.shape
    np.testing.assert_array_equal(var, ref_var)
    np.testing.assert_array_equal(np.isnan(bv), np.isnan(ref_bv))
    ok = ~np.isnan(ref_bv)
    np.testing.assert_allclose(bv[ok], ref_bv[ok], rtol=RTOL, atol=0)
    return var, bv


def _noise(rng, R, n, scale, dtype=np.complex64):
    return ((rng.normal(size=(R, n)) + 1j * rng.normal(size=(R, n))) * scale).astype(dtype)


def test_ln2_is_channel_fits():
    assert native_noise.LN2 == LN2


@pytest.mark.parametrize("seed", range(6))
def test_random_shapes_match_numpy(seed):
    require(native_noise.available)
    rng = np.random.default_rng(seed)
    for _ in range(12):
        R = int(rng.integers(1, 201))
        n = int(rng.integers(16, 801))
        n += (seed + n) % 2                      # odd and even lengths across the seeds
        scale = 10.0 ** rng.uniform(-6, 3)
        x = _noise(rng, R, n, scale)
        ell = rng.uniform(1.0, 40.0, R)          # several floor(ell0) in one call
        ell[::7] = np.floor(ell[::7])            # integer chip lengths (w = 0)
        var, bv = _check(x, ell)
        assert np.all(var > 0)
        # rows too short for their chip length: NaN exactly there
        short = n < 4 * (np.floor(ell) + 1)
        assert np.array_equal(np.isnan(bv), short)


def test_scalar_ell_and_small_rows():
    require(native_noise.available)
    rng = np.random.default_rng(10)
    for n in (16, 17, 19, 20, 31, 32, 33, 40, 41):
        x = _noise(rng, 9, n, 1e-2)
        for ell in (1.0, 1.5, 3.0, 3.99, 4.0, 7.25, 9.0):
            _check(x, ell)


def test_block_nan_where_too_short():
    require(native_noise.available)
    rng = np.random.default_rng(11)
    x = _noise(rng, 6, 40, 1.0)
    # floor(ell) + 1 = 10 -> 40 samples just enough; 10.0 -> 11 -> too short; < 1 -> NaN
    ell = np.array([9.0, 9.99, 10.0, 0.5, 25.0, 1.0])
    var, bv = _check(x, ell)
    assert np.isfinite(bv[[0, 1, 5]]).all() and np.isnan(bv[[2, 3, 4]]).all()


def test_constant_rows_and_ties():
    require(native_noise.available)
    rng = np.random.default_rng(12)
    x = _noise(rng, 8, 330, 1e-3)
    x[0] = 0.25 - 0.5j                          # constant: var 0, block var 0
    x[1] = 0
    x[2] = np.round(x[2] * 2e3) / 2e3            # heavy ties
    x[3, :200] = 0.1                             # most of the row one value
    x[4] = np.where(rng.random(330) < 0.5, 1, -1).astype(np.complex64)
    var, bv = _check(x, rng.uniform(1, 20, 8))
    assert var[0] == 0 and var[1] == 0 and bv[0] == 0 and bv[1] == 0


@pytest.mark.parametrize("scale", [1e-6, 1e-3, 1.0, 1e3])
def test_scales(scale):
    require(native_noise.available)
    rng = np.random.default_rng(13)
    x = _noise(rng, 40, 331, scale)
    x[5] *= 1e3                                   # one row far above the rest
    x[6, ::10] += 50 * scale                      # outliers the medians must ignore
    var, _ = _check(x, rng.uniform(1, 30, 40))
    np.testing.assert_allclose(np.median(var[7:]), 2 * scale ** 2, rtol=0.15)


def test_extreme_float32_values():
    require(native_noise.available)
    rng = np.random.default_rng(14)
    x = _noise(rng, 4, 64, 1e30)                  # squared deviations overflow float32 to inf
    x[1] = _noise(rng, 1, 64, 1e-30)[0]           # squares underflow / subnormal
    _check(x, 3.3)


def test_complex128_rows():
    require(native_noise.available)
    rng = np.random.default_rng(15)
    for n in (64, 65, 330):
        x = _noise(rng, 30, n, 1e-2, np.complex128)
        ell = rng.uniform(1, 20, 30)
        ref_var, ref_bv = _reference(x, ell)
        var, bv = native_noise.noise_stats_rows(x, ell)
        np.testing.assert_array_equal(var, ref_var)
        ok = ~np.isnan(ref_bv)
        np.testing.assert_array_equal(np.isnan(bv), ~ok)
        np.testing.assert_allclose(bv[ok], ref_bv[ok], rtol=RTOL, atol=0)


def test_views_and_many_rows():
    """Non-contiguous input and more rows than batch's NOISE_ROWS_MAX chunking."""
    require(native_noise.available)
    rng = np.random.default_rng(16)
    big = _noise(rng, 300, 700, 1e-3)
    _check(big[::2, 50:380], rng.uniform(1, 40, 150))


def test_left_to_numpy():
    """Inputs the kernel does not take: None, so the caller's numpy code runs (and defines
    NaN ordering, errors)."""
    require(native_noise.available)
    x = _noise(np.random.default_rng(17), 3, 32, 1.0)
    x[1, 4] = np.nan
    assert native_noise.noise_stats_rows(x, 2.0) is None
    x[1, 4] = np.inf
    assert native_noise.noise_stats_rows(x, 2.0) is None
    assert native_noise.noise_stats_rows(x.real.copy(), 2.0) is None
    assert native_noise.noise_stats_rows(x[0], 2.0) is None
    with pytest.raises(ValueError):
        native_noise.noise_stats_rows(np.zeros((3, 32), np.complex64), np.ones(2))


def test_nonfinite_ell_gives_nan_block_var():
    require(native_noise.available)
    x = _noise(np.random.default_rng(18), 4, 100, 1.0)
    var, bv = _check(x, np.array([np.nan, np.inf, -np.inf, 2.5]))
    assert np.isnan(bv[:3]).all() and np.isfinite(bv[3])


def test_switched_off_gives_none():
    with numpy_only():
        assert native_noise.available() is False
        assert native_noise.noise_stats_rows(np.zeros((2, 32), np.complex64), 2.0) is None
