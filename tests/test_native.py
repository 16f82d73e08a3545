"""The compiled-kernel loader (dsp.native) and the BatchPrimitive kernels (src/primitive.c)."""

import os

import numpy as np
import pytest

from dsp import native
from dsp.gen2.batch import BatchPrimitive
from dsp.native import primitive as native_primitive
from tests.native_util import numpy_only, require

#: every kernel in dsp/native/src (each has a wrapper module dsp.native.NAME with available())
KERNELS = sorted(p.stem for p in native.SRC.glob("*.c"))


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


# ----------------------------------------------------------------------------- search, refits
def _reply_windows(seed, n=24, enc="FM0", blf=40e3):
    """Reply windows (2 MS/s) at 4-20 dB with BLF errors, every fourth one noise only."""
    from dsp.gen2.reply import LinkParams, noise_stats, t1_search_range_s
    from drivers.simulator.gen2_capture import reply_window
    rng = np.random.default_rng(seed)
    link = LinkParams(enc, False, blf)
    xs, refs = [], []
    lo = t1_search_range_s(link)[0] * 2e6
    for i in range(n):
        bits = rng.integers(0, 2, 16)
        x, _ = reply_window(2e6, enc, bits, 0.01 * np.exp(1j * rng.uniform(0, 6.3)), rng.uniform(4, 20),
                            blf * (1 + rng.uniform(-0.04, 0.04)), rng.uniform(200e-6, 300e-6), rng,
                            noise_only=(i % 4 == 3))
        xs.append(x)
        refs.append(noise_stats(x[:int(lo) - 1], 2e6 / (2 * blf)))
    return xs, link, refs


@pytest.mark.parametrize("enc,seed", [("FM0", 1), ("FM0", 2), ("M4", 3)])
def test_search_matches_numpy(enc, seed):
    from dsp.gen2 import batch
    from dsp.gen2.reply import t1_search_range_s
    from dsp.native import search as native_search
    require(native_search.available)
    xs, link, refs = _reply_windows(seed, enc=enc, blf=40e3 if enc == "FM0" else 160e3)
    W = len(xs)
    ell0 = np.full(W, 2e6 / (2 * link.blf_hz))
    s2, s2c = batch.noise_estimates_rows(refs, ell0)
    lo, hi = (np.full(W, v * 2e6) for v in t1_search_range_s(link))
    args = (batch.window_limits(xs, 1), xs, 2e6, link, np.full(W, link.blf_hz), lo, hi, s2c, 1e-3, 0.22)
    with numpy_only():
        ref = batch.batch_search(*args)
    got = batch.batch_search(*args)
    np.testing.assert_array_equal(got[0], ref[0])                   # thresholds
    np.testing.assert_array_equal(got[4], ref[4])                   # status
    for a, b in zip(got[1:4], ref[1:4]):                             # best, start, blf
        np.testing.assert_allclose(a, b, rtol=1e-5, equal_nan=True)
    assert (ref[4] == 1).sum() >= W // 4 and (ref[4] == 0).sum() >= W // 8    # both outcomes covered


@pytest.mark.parametrize("rounds,delta0,cached", [(2, 1 / 3, False), (1, 1 / 6, True), (3, 1 / 3, True)])
def test_refine_timing_matches_numpy(rounds, delta0, cached):
    from dsp.gen2 import batch
    require(native_primitive.available)
    xs, link, refs = _reply_windows(4, n=32)
    W = len(xs)
    start = np.array([500.0 + 7.3 * k for k in range(W)])
    blf = 40e3 * (1 + np.linspace(-0.03, 0.03, W))
    prim = BatchPrimitive(xs, 1)
    rng = np.random.default_rng(5)

    def frames():
        f = batch._Frames(prim, np.arange(W)[::-1].copy(), link, 2e6, start, blf, np.ones(W))
        f.levels = np.where(rng.random((W, 34)) < 0.5, -1, 1).astype(np.int8)
        if cached:
            f.chip_z(f.chips_all().shape[1])
        return f

    state = rng.bit_generator.state
    with numpy_only():
        ref = frames()
        ref.refine_timing(rounds, delta0)
    rng.bit_generator.state = state
    got = frames()
    got.refine_timing(rounds, delta0)
    np.testing.assert_allclose(got.start, ref.start, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.blf, ref.blf, rtol=1e-12)
    assert np.abs(ref.start - start).max() > 0.01                  # the refit did move the timing


# ----------------------------------------------------------------------------- decode_reply's kernels
def _frame_pair(enc, seed):
    """The same reply._Frame twice (a window with a reply at 8 dB), for a numpy/C comparison."""
    from dsp.gen2 import reply
    from dsp.gen2.reply import LinkParams, Primitive
    from drivers.simulator.gen2_capture import reply_window
    rng = np.random.default_rng(seed)
    blf = 40e3 if enc == "FM0" else 160e3
    link = LinkParams(enc, False, blf)
    x, truth = reply_window(2e6, enc, rng.integers(0, 2, 16), 0.01 * np.exp(0.4j), 8.0, blf * 1.02, 250e-6, rng)
    prim = Primitive(x, 1)

    def frame():
        fr = reply._Frame(prim, link, 2e6, truth["reply_start"] + 1.7, blf * 0.99, 1e-4)
        fr.levels = np.where(rng.random(2 * 17) < 0.5, -1, 1).astype(np.int8)
        return fr
    return frame, rng


@pytest.mark.parametrize("enc", ["FM0", "M4"])
def test_decode_reply_frame_kernels_match_numpy(enc):
    require(native_primitive.available)
    frame, rng = _frame_pair(enc, 11)
    state = rng.bit_generator.state
    with numpy_only():
        ref = frame()
        ref.refit_channel()
        fit0 = ref.fit
        ref.refine_timing()
        ref.refit_channel()
        a_ref, b_ref = ref.half_stats(16)
        u = np.array([[-3.0, 10.5, 400.25, 1e9]])
        v_ref = ref.prim.value(u)
        corr_ref = ref.prim.template_corr(np.arange(400.0, 480.0, 2.0), np.array([24.0, 25.0, 26.1]),
                                          np.array([0.0, 3.0, 7.0]), np.array([1.0, -2.0, 1.0]))
    rng.bit_generator.state = state
    got = frame()
    got.refit_channel()
    np.testing.assert_allclose([got.fit.h, got.fit.d], [fit0.h, fit0.d], rtol=1e-11)
    assert got.fit.residual_var == pytest.approx(fit0.residual_var, rel=1e-9)
    got.refine_timing()
    assert got.start == pytest.approx(ref.start, abs=1e-9) and got.blf == pytest.approx(ref.blf, rel=1e-12)
    got.refit_channel()
    assert got.fit.residual_var == pytest.approx(ref.fit.residual_var, rel=1e-9)
    assert abs(got.fit.h - ref.fit.h) <= 1e-9 * abs(ref.fit.h)
    a, b = got.half_stats(16)
    np.testing.assert_allclose(a, a_ref, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(b, b_ref, rtol=1e-9, atol=1e-15)
    np.testing.assert_array_equal(got.prim.value(u), v_ref)
    assert np.isnan(got.prim.value(np.array([np.nan]))[0])        # (the numpy kernel cannot index NaN)
    corr = got.prim.template_corr(np.arange(400.0, 480.0, 2.0), np.array([24.0, 25.0, 26.1]),
                                  np.array([0.0, 3.0, 7.0]), np.array([1.0, -2.0, 1.0]))
    np.testing.assert_allclose(corr, corr_ref, rtol=1e-12, atol=1e-18)


def test_stamp_covers_the_headers_a_kernel_includes(tmp_path):
    """A kernel's stamp changes with its source and with every header it includes (also
    through another header), not with a header it does not include."""
    from dsp.native import stamp
    (tmp_path / "k.c").write_text('#include <math.h>\n#include "a.h"\nint f(void) { return 1; }\n')
    (tmp_path / "a.h").write_text('#include "b.h"\n')
    (tmp_path / "b.h").write_text("/* b */\n")
    (tmp_path / "other.h").write_text("/* other */\n")
    k = tmp_path / "k.c"
    assert [p.name for p in stamp.sources(k)] == ["k.c", "a.h", "b.h"]
    d0 = stamp.digest(k)
    (tmp_path / "other.h").write_text("/* other, edited */\n")
    assert stamp.digest(k) == d0
    (tmp_path / "b.h").write_text("/* b, edited */\n")
    assert stamp.digest(k) != d0


def test_ptr_is_the_data_address_of_writable_read_only_empty_and_offset_arrays():
    """``ptr`` (buffer protocol, with ``__array_interface__`` for what that refuses) gives
    the address numpy reports, for every kind of array a wrapper passes."""
    from dsp.native import addresses, ptr
    a = np.arange(12, dtype=np.complex64)
    ro = np.arange(5.0)
    ro.flags.writeable = False
    arrays = [a, a[3:], ro, np.zeros(0), np.frombuffer(b"\x00" * 16, dtype=np.float64)]
    want = [x.ctypes.data for x in arrays]
    assert [ptr(x) for x in arrays] == want
    assert addresses(arrays).tolist() == want
    assert ptr(None) is None
