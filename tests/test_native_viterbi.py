"""The compiled batched Viterbi decoder (dsp/native/src/viterbi.c) against the numpy kernel
(dsp.gen2.viterbi.viterbi_decode_batch with the native kernels off): the same bits and
levels, exactly (dtype, shape and every value), and for the one-frame viterbi_decode the same
path metric too, for FM0 and Miller, with and without the
forced final data-1, over many frame counts and lengths, noisy statistics at several SNRs,
exact ties (integer statistics: many equal path metrics), zeros, extreme magnitudes and NaN."""

import numpy as np
import pytest

from dsp.gen2 import viterbi
from dsp.gen2.tag_encoding import data_levels
from dsp.native import viterbi as native_viterbi
from tests.native_util import numpy_only, require

ENCODINGS = ("FM0", "M2", "M4", "M8")


def _reference(a, b, enc, last):
    with numpy_only():
        return viterbi.viterbi_decode_batch(a, b, enc, last_bit_one=last)


def _assert_same(a, b, enc, last):
    got = native_viterbi.decode_batch(a, b, enc, last)
    assert got is not None
    ref = _reference(a, b, enc, last)
    for g, r in zip(got, ref):
        assert g.dtype == r.dtype and g.shape == r.shape
        assert np.array_equal(g, r), (enc, last, a.shape)
    # the hook in viterbi_decode_batch gives the same
    hooked = viterbi.viterbi_decode_batch(a, b, enc, last_bit_one=last)
    assert all(np.array_equal(h, r) for h, r in zip(hooked, ref))
    return got


def _noisy(rng, W, n, enc, snr_db):
    """Half-symbol statistics of W random frames: the encoded levels plus Gaussian noise at
    ``snr_db`` (per half-symbol, level amplitude 1)."""
    bits = rng.integers(0, 2, size=(W, n))
    bits[:, -1] = 1
    sig = 10.0 ** (-snr_db / 20.0)
    lv = np.array([data_levels(enc, row) for row in bits], dtype=np.float64).reshape(W, 2 * n)
    y = lv + sig * rng.normal(size=lv.shape)
    return y[:, 0::2].copy(), y[:, 1::2].copy(), bits


def test_tables_are_the_numpy_tables():
    require(native_viterbi.available)
    fm0, miller = native_viterbi.tables()
    assert np.array_equal(fm0, viterbi._TAB_ARR["fm0"])
    assert np.array_equal(miller, viterbi._TAB_ARR["miller"])


@pytest.mark.parametrize("enc", ENCODINGS)
def test_random_statistics_identical(enc):
    require(native_viterbi.available)
    rng = np.random.default_rng(sum(map(ord, enc)))
    shapes = [(1, 1), (1, 2), (2, 1), (3, 3), (4, 2), (1, 300), (3, 300), (300, 1), (300, 2), (120, 129)]
    shapes += [(int(rng.integers(1, 301)), int(rng.integers(1, 301))) for _ in range(4)]
    for W, n in shapes:
        for last in (True, False):
            a, b = rng.normal(size=(W, n)), rng.normal(size=(W, n))
            _assert_same(a, b, enc, last)


@pytest.mark.parametrize("enc", ENCODINGS)
@pytest.mark.parametrize("snr_db", [-6.0, 0.0, 6.0, 20.0])
def test_noisy_frames_identical_and_decoded(enc, snr_db):
    require(native_viterbi.available)
    rng = np.random.default_rng(int(snr_db) + 100)
    a, b, bits = _noisy(rng, 40, 64, enc, snr_db)
    for last in (True, False):
        got, _ = _assert_same(a, b, enc, last)
        if snr_db >= 20.0:
            assert np.array_equal(got, bits)     # clean frames decode to the sent bits


@pytest.mark.parametrize("enc", ENCODINGS)
def test_exact_ties_identical(enc):
    """Integer statistics in {-1, 0, 1} (and {-2..2}): most comparisons are ties, so any
    difference in the comparison order or the sums would show."""
    require(native_viterbi.available)
    rng = np.random.default_rng(7)
    for W, n in [(1, 1), (2, 5), (3, 17), (4, 8), (50, 33), (200, 129), (7, 300)]:
        for span in (1, 2):
            a = rng.integers(-span, span + 1, size=(W, n)).astype(np.float64)
            b = rng.integers(-span, span + 1, size=(W, n)).astype(np.float64)
            for last in (True, False):
                _assert_same(a, b, enc, last)
                _assert_same(a, a.copy(), enc, last)     # halves equal: every a - b is 0
                _assert_same(a, -a, enc, last)           # every a + b is 0


@pytest.mark.parametrize("enc", ENCODINGS)
def test_zeros_and_extremes_identical(enc):
    require(native_viterbi.available)
    rng = np.random.default_rng(11)
    for W, n in [(1, 1), (3, 4), (5, 40)]:
        z = np.zeros((W, n))
        for last in (True, False):
            bits, levels = _assert_same(z, z.copy(), enc, last)
            assert set(np.unique(levels)) <= {-1, 1}
            for scale in (1e-300, 1e150, 1e300):
                a, b = scale * rng.normal(size=(W, n)), scale * rng.normal(size=(W, n))
                with np.errstate(all="ignore"):
                    _assert_same(a, b, enc, last)


@pytest.mark.parametrize("enc", ["FM0", "M4"])
def test_nan_and_inf_identical(enc):
    """Non-finite statistics (a broken channel estimate upstream) take the same paths."""
    require(native_viterbi.available)
    rng = np.random.default_rng(5)
    for W, n in [(1, 3), (4, 9), (30, 20)]:
        a, b = rng.normal(size=(W, n)), rng.normal(size=(W, n))
        mask = rng.random(size=(W, n)) < 0.2
        a[mask] = np.nan
        b[rng.random(size=(W, n)) < 0.1] = np.inf
        a[rng.random(size=(W, n)) < 0.1] = -np.inf
        for last in (True, False):
            with np.errstate(all="ignore"):
                _assert_same(a, b, enc, last)


def _assert_same_scalar(a, b, enc, last):
    """viterbi_decode (one frame; Miller goes to the kernel) against its numpy code."""
    with numpy_only():
        ref = viterbi.viterbi_decode(a, b, enc, last_bit_one=last)
    got = viterbi.viterbi_decode(a, b, enc, last_bit_one=last)
    for g, r in zip(got[:2], ref[:2]):
        assert g.dtype == r.dtype and g.shape == r.shape and np.array_equal(g, r), (enc, last, a.shape)
    assert type(got[2]) is float
    assert got[2] == ref[2] or (np.isnan(got[2]) and np.isnan(ref[2]))


@pytest.mark.parametrize("enc", ENCODINGS)
def test_single_frame_decoder_identical_with_metric(enc):
    """viterbi_decode: same bits, levels and path metric (exactly: the same float64 sums)."""
    require(native_viterbi.available)
    rng = np.random.default_rng(13)
    for n in (1, 2, 3, 8, 17, 64, 129, 300):
        for last in (True, False):
            _assert_same_scalar(rng.normal(size=n), rng.normal(size=n), enc, last)
            ia = rng.integers(-1, 2, size=n).astype(np.float64)
            _assert_same_scalar(ia, rng.integers(-1, 2, size=n).astype(np.float64), enc, last)
            _assert_same_scalar(ia, -ia, enc, last)
            _assert_same_scalar(np.zeros(n), np.zeros(n), enc, last)
            with np.errstate(all="ignore"):
                x = 1e300 * rng.normal(size=n)
                _assert_same_scalar(x, x[::-1].copy(), enc, last)
    if enc != "FM0":
        bits, levels, best = native_viterbi.decode_miller(np.ones(4), -np.ones(4))
        assert bits.dtype == np.uint8 and levels.shape == (8,) and isinstance(best, float)
        assert native_viterbi.decode_miller(np.zeros((2, 3)), np.zeros((2, 3))) is None
        assert native_viterbi.decode_miller(np.zeros(0), np.zeros(0)) is None
        assert native_viterbi.decode_miller(np.float64(1.0), np.float64(1.0)) is None


def test_input_layouts_identical():
    """Non-contiguous views, float32 and integer inputs: converted like numpy's asarray."""
    require(native_viterbi.available)
    rng = np.random.default_rng(3)
    big = rng.normal(size=(60, 90))
    for enc in ("FM0", "M2"):
        _assert_same(big[::2, 1::3], big[1::2, ::3], enc, True)
        _assert_same(big[:40, :40].T, big[20:60, 50:90], enc, False)
        _assert_same(big[:5, :7].astype(np.float32), big[5:10, :7].astype(np.float32), enc, True)
        _assert_same(np.round(3 * big[:6, :9]).astype(np.int64), np.round(3 * big[6:12, :9]).astype(np.int64),
                     enc, False)


def test_inputs_the_kernel_does_not_take_fall_back():
    require(native_viterbi.available)
    assert native_viterbi.decode_batch(np.zeros((0, 5)), np.zeros((0, 5)), "FM0") is None
    assert native_viterbi.decode_batch(np.zeros((3, 0)), np.zeros((3, 0)), "M4") is None
    assert native_viterbi.decode_batch(np.zeros((3, 4)), np.zeros((3, 5)), "M4") is None
    assert native_viterbi.decode_batch(np.zeros(4), np.zeros(4), "FM0") is None
    bits, levels = viterbi.viterbi_decode_batch(np.zeros((3, 0)), np.zeros((3, 0)), "M4")
    assert bits.shape == (3, 0) and levels.shape == (3, 0)
    bits, levels = viterbi.viterbi_decode_batch(np.zeros((0, 5)), np.zeros((0, 5)), "FM0")
    assert bits.shape == (0, 5) and levels.shape == (0, 10)


def test_switched_off_gives_none():
    with numpy_only():
        assert native_viterbi.available() is False
        assert native_viterbi.decode_batch(np.zeros((2, 3)), np.zeros((2, 3)), "FM0") is None
        assert native_viterbi.tables() is None
        assert native_viterbi.decode_miller(np.zeros(3), np.zeros(3)) is None
