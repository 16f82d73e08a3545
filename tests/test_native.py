"""The compiled-kernel loader (dsp.native) and the BatchPrimitive kernels (src/primitive.c)."""

import os

import numpy as np
import pytest

from dsp import native
from dsp.gen2.batch import BatchPrimitive
from dsp.native import primitive as native_primitive
from tests.native_util import numpy_only, require

KERNELS = ("primitive",)


@pytest.mark.skipif(os.environ.get("SDR_READER_EXPECT_NATIVE") != "1",
                    reason="SDR_READER_EXPECT_NATIVE=1 not set (CI sets it: the build must not silently fall back)")
@pytest.mark.parametrize("name", KERNELS)
def test_kernels_built_when_expected(name):
    mod = __import__(f"dsp.native.{name}", fromlist=["available"])
    assert mod.available(), f"native kernel {name} was not built or is stale"


def test_switch_off_gives_none():
    with numpy_only():
        assert native_primitive.available() is False
        assert native_primitive.value(np.zeros(3, np.complex64), np.zeros(1, np.int64), np.ones(1, np.int64),
                                      np.zeros(1, np.int64), 1, np.zeros((1, 2)), None) is None


def test_stale_library_is_refused(monkeypatch):
    require(native_primitive.available)
    monkeypatch.setattr(native, "_cache", {})
    monkeypatch.setattr(native, "_source_hash", lambda name: 12345)
    with pytest.warns(RuntimeWarning, match="older source"):
        assert native.library("primitive", native_primitive.ABI, {}) is None
    monkeypatch.setattr(native, "_cache", {})
    monkeypatch.setenv("SDR_READER_NATIVE", "require")
    with pytest.raises(RuntimeError, match="older source"):
        native.library("primitive", native_primitive.ABI, {})


def test_wrong_abi_is_refused(monkeypatch):
    require(native_primitive.available)
    monkeypatch.setattr(native, "_cache", {})
    with pytest.warns(RuntimeWarning, match="interface"):
        assert native.library("primitive", native_primitive.ABI + 1, {}) is None


def _windows(rng, W):
    xs = []
    for _ in range(W):
        n = int(rng.integers(1, 400))
        xs.append((rng.normal(size=n) + 1j * rng.normal(size=n)).astype(np.complex64) * 1e-3)
    return xs


@pytest.mark.parametrize("decim", [1, 2, 5])
def test_primitive_matches_numpy(decim):
    require(native_primitive.available)
    rng = np.random.default_rng(decim)
    xs = _windows(rng, 30)
    lens = np.array([len(x) for x in xs])
    lo = (rng.integers(0, lens) * (rng.random(30) < 0.7))
    hi = np.minimum(lo + rng.integers(0, 500, 30), lens)
    with numpy_only():
        ref = BatchPrimitive(xs, decim, lo, hi)
    got = BatchPrimitive(xs, decim, lo, hi)
    np.testing.assert_array_equal(got.rows, ref.rows)
    np.testing.assert_allclose(got.c, ref.c, rtol=0, atol=1e-6)
    if decim == 1:
        np.testing.assert_array_equal(got.c, ref.c)        # sequential float32 cumsum both ways
    # positions across each row, beyond both ends, at integers and in between
    u = rng.uniform(-20, 520, size=(30, 7, 5))
    u[:, 0, 0] = lo
    u[:, 0, 1] = hi
    with numpy_only():
        v_ref = ref.value(u)
        v_sub = ref.value(u[::3], rows=np.arange(0, 30, 3))
    np.testing.assert_array_equal(got.value(u, rows=None), v_ref) if decim == 1 else \
        np.testing.assert_allclose(got.value(u), v_ref, rtol=0, atol=2e-6)
    np.testing.assert_allclose(got.value(u[::3], rows=np.arange(0, 30, 3)), v_sub, rtol=0, atol=2e-6)
    assert got.value(u).dtype == np.complex64 and got.value(u).shape == u.shape


def test_primitive_nan_position_gives_nan():
    require(native_primitive.available)
    p = BatchPrimitive([np.ones(10, np.complex64)], 1)
    v = p.value(np.array([[np.nan, 3.0]]))
    assert np.isnan(v[0, 0].real) and v[0, 1] == 3.0
