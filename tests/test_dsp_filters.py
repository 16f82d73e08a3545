"""Streaming FIR, polyphase decimator/resampler and boxcar against scipy reference models."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy import signal

from dsp.filters import BoxcarDecimator, Decimator, FirFilter, Resampler, lowpass_taps
from tests.chunking import assert_chunk_invariant


def _cx(n, seed=0, dtype=np.complex64):
    rng = np.random.default_rng(seed)
    return (rng.standard_normal(n) + 1j * rng.standard_normal(n)).astype(dtype)


def _ref_resample(h, x, up, down, phase=0):
    """Causal upfirdn reference: outputs at upsampled positions n*down + phase."""
    pad = np.concatenate([x, np.zeros(len(h) + 1, dtype=x.dtype)])  # upfirdn stops at the last tap
    full = signal.upfirdn(h, pad, up, 1)
    n_out = max(0, -(-(len(x) * up - phase) // down))
    return full[phase::down][:n_out]


def _rel_err(y, ref):
    return np.max(np.abs(y - ref)) / max(np.max(np.abs(ref)), 1e-30)


# ------------------------------------------------------------------ FIR
@pytest.mark.parametrize("method", ["gemm", "fft"])
@pytest.mark.parametrize("ntaps", [1, 2, 25, 64, 200])
def test_fir_matches_lfilter_complex64(method, ntaps):
    x = _cx(3001, seed=ntaps)
    h = signal.firwin(ntaps, 0.3) if ntaps > 1 else np.array([0.7])
    f = FirFilter(h, method=method)
    ref = assert_chunk_invariant(lambda: FirFilter(h, method=method), x, rtol=2e-5, atol=2e-6)
    assert ref.dtype == np.complex64 and len(ref) == len(x)
    assert _rel_err(ref, signal.lfilter(h, 1, x)) < 2e-6
    assert f.method == method


def test_fir_real_and_double_inputs_keep_precision():
    rng = np.random.default_rng(3)
    h = rng.standard_normal(17)
    x32 = rng.standard_normal(2000).astype(np.float32)
    y32 = FirFilter(h).process(x32)
    assert y32.dtype == np.float32
    assert _rel_err(y32, signal.lfilter(h, 1, x32)) < 2e-6
    x64 = rng.standard_normal(2000)
    y64 = FirFilter(h).process(x64)
    assert y64.dtype == np.float64
    assert _rel_err(y64, signal.lfilter(h, 1, x64)) < 1e-13
    xi = rng.integers(-1000, 1000, 500).astype(np.int16)
    yi = FirFilter(h).process(xi)
    assert yi.dtype == np.float64
    assert _rel_err(yi, signal.lfilter(h, 1, xi.astype(float))) < 1e-13


def test_fir_complex_taps_on_real_and_complex_input():
    rng = np.random.default_rng(4)
    h = rng.standard_normal(13) + 1j * rng.standard_normal(13)
    x = _cx(1500, seed=5)
    y = assert_chunk_invariant(lambda: FirFilter(h), x, rtol=2e-5, atol=2e-6)
    assert y.dtype == np.complex64
    assert _rel_err(y, signal.lfilter(h, 1, x)) < 2e-6
    xr = rng.standard_normal(800).astype(np.float32)
    yr = FirFilter(h).process(xr)
    assert yr.dtype == np.complex64
    assert _rel_err(yr, signal.lfilter(h, 1, xr)) < 2e-6


def test_fir_auto_picks_fft_for_long_filters():
    assert FirFilter(np.ones(25)).method == "gemm"
    assert FirFilter(np.ones(400)).method == "fft"


# ------------------------------------------------------------------ decimator / resampler
@pytest.mark.parametrize("down,ntaps", [(2, 15), (5, 25), (5, 3), (7, 40), (10, 80), (3, 1)])
def test_decimator_matches_causal_upfirdn(down, ntaps):
    rng = np.random.default_rng(down * 100 + ntaps)
    h = rng.standard_normal(ntaps)
    x = _cx(2503, seed=down)
    for phase in range(down):
        y = Decimator(h, down, phase=phase).process(x)
        ref = _ref_resample(h, x, 1, down, phase)
        assert len(y) == -(-(len(x) - phase) // down)
        assert y.dtype == np.complex64
        assert _rel_err(y, ref) < 3e-6, phase
    assert_chunk_invariant(lambda: Decimator(h, down, phase=down - 1), x, rtol=3e-5, atol=3e-6)


def test_decimator_phase0_is_upfirdn_truncated():
    h = signal.firwin(25, 0.16)
    x = _cx(1000, seed=9)
    y = Decimator(h, 5).process(x)
    ref = signal.upfirdn(h, x, 1, 5)[: 200]
    assert len(y) == 200
    assert _rel_err(y, ref) < 2e-6


@pytest.mark.parametrize("up,down,ntaps", [(3, 2, 31), (2, 7, 40), (4, 1, 17), (5, 3, 60), (2, 2, 9)])
def test_resampler_matches_upfirdn(up, down, ntaps):
    rng = np.random.default_rng(up * 10 + down)
    h = rng.standard_normal(ntaps)
    x = _cx(1201, seed=up)
    for phase in range(down):
        y = Resampler(h, up, down, phase).process(x)
        assert _rel_err(y, _ref_resample(h, x, up, down, phase)) < 3e-6
    assert_chunk_invariant(lambda: Resampler(h, up, down, phase=down - 1), x, rtol=3e-5, atol=3e-6)


@settings(max_examples=25, deadline=None)
@given(up=st.integers(1, 4), down=st.integers(1, 6), ntaps=st.integers(1, 30),
       n=st.integers(0, 300), block=st.integers(1, 5), seed=st.integers(0, 1000))
def test_resampler_property(up, down, ntaps, n, block, seed):
    rng = np.random.default_rng(seed)
    h = rng.standard_normal(ntaps)
    x = rng.standard_normal(n)
    phase = int(rng.integers(0, down))
    r = Resampler(h, up, down, phase, block=block)
    cut = int(rng.integers(0, n + 1))
    y = np.concatenate([r.process(x[:cut]), r.process(x[cut:])])
    ref = _ref_resample(h, x, up, down, phase)
    assert len(y) == len(ref) == r.n_outputs(n)
    np.testing.assert_allclose(y, ref, rtol=1e-10, atol=1e-10)


def test_resampler_rejects_bad_parameters():
    with pytest.raises(ValueError):
        Resampler([], 1, 2)
    with pytest.raises(ValueError):
        Resampler([1.0, np.nan], 1, 2)
    with pytest.raises(ValueError):
        Resampler([1.0], 1, 0)
    with pytest.raises(ValueError):
        Decimator([1.0], 5, phase=5)
    with pytest.raises(ValueError):
        FirFilter([1.0]).process(np.zeros((2, 2)))


# ------------------------------------------------------------------ boxcar
def test_boxcar_integer_exact_and_chunk_invariant():
    rng = np.random.default_rng(7)
    x = rng.integers(-30000, 30000, 4001).astype(np.int16)
    for phase in (0, 3):
        y = assert_chunk_invariant(lambda: BoxcarDecimator(5, phase=phase), x)
        assert y.dtype == np.int64
        # trailing sums ending at inputs 5n + phase (zero history)
        padded = np.concatenate([np.zeros(4, np.int64), x.astype(np.int64)])
        ref = np.array([padded[4 + 5 * n + phase - 4 : 4 + 5 * n + phase + 1].sum()
                        for n in range(-(-(len(x) - phase) // 5))])
        np.testing.assert_array_equal(y, ref)


def test_boxcar_complex_mean():
    x = _cx(3333, seed=11)
    y = assert_chunk_invariant(lambda: BoxcarDecimator(4, mean=True), x, rtol=2e-5, atol=2e-6)
    assert y.dtype == np.complex64
    ref = signal.upfirdn(np.full(4, 0.25), x, 1, 4)[: len(y)]
    assert len(y) == -(-len(x) // 4)
    assert _rel_err(y, ref) < 2e-6


# ------------------------------------------------------------------ design
def test_lowpass_taps_gain_and_stopband():
    h = lowpass_taps(5)
    assert len(h) == 40
    assert abs(h.sum() - 1) < 1e-12
    w, H = signal.freqz(h, worN=[0.05 * np.pi, 0.3 * np.pi, 0.5 * np.pi])
    assert abs(abs(H[0]) - 1) < 0.01  # passband
    assert 20 * np.log10(abs(H[2])) < -40  # well into the stopband (alias of Nyquist/5)
    assert abs(lowpass_taps(2, up=3).sum() - 3) < 1e-12


# ------------------------------------------------------------------ the harness itself
class _ForgetfulFir:
    """Filters each chunk alone (the classic seam bug): the harness must reject it."""

    def __init__(self, h):
        self.h = h

    def reset(self):
        pass

    def process(self, x):
        return signal.lfilter(self.h, 1, x).astype(x.dtype) if len(x) else x.copy()


class _NoReset(FirFilter):
    """reset() that forgets nothing once constructed."""

    def reset(self):
        if not hasattr(self, "_hist"):
            super().reset()


def test_harness_rejects_seam_and_reset_bugs():
    x = _cx(500, seed=1)
    with pytest.raises(AssertionError):
        assert_chunk_invariant(lambda: _ForgetfulFir(np.ones(3)), x)
    FirFilter(np.ones(3))  # sanity: the real one passes
    assert_chunk_invariant(lambda: FirFilter(np.ones(3)), x, rtol=1e-5, atol=1e-6)
    with pytest.raises(AssertionError):
        assert_chunk_invariant(lambda: _NoReset(np.ones(3)), x, rtol=1e-5, atol=1e-6)
