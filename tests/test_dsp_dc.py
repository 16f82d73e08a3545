"""DC (carrier leakage) tracking and removal against a plain per-block reference model."""

import math

import numpy as np
import pytest

from dsp.dc import DCTracker, estimate_dc, time_constant_samples
from tests.chunking import assert_chunk_invariant


def _reference(x, tau, block):
    """Per-sample model of DCTracker's documented recursion (float64/complex128)."""
    x = np.asarray(x, dtype=np.complex128)
    a = 1 - math.exp(-block / tau)
    y = np.empty_like(x)
    e = None
    for k in range(0, len(x), block):
        seg = x[k : k + block]
        if e is None:
            y[k : k + block] = seg - np.cumsum(seg) / np.arange(1, len(seg) + 1)
        else:
            y[k : k + block] = seg - e
        if len(seg) == block:
            m = seg.mean()
            e = m if e is None else e + a * (m - e)
    return y


def _leaky(n, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n)
    dc = (30 - 40j) * (1 + 0.05 * np.sin(2 * np.pi * t / 50000))
    return (dc + 0.1 * (rng.standard_normal(n) + 1j * rng.standard_normal(n))).astype(np.complex64)


def test_matches_reference_and_is_bit_exact_under_chunking():
    x = _leaky(9000)
    y = assert_chunk_invariant(lambda: DCTracker(2000, block=256), x, rtol=0, atol=0)
    assert y.dtype == np.complex64
    np.testing.assert_allclose(y, _reference(x, 2000, 256), rtol=0, atol=2e-5)


def test_removes_drifting_leakage_within_the_documented_lag():
    n, rate, block = 400_000, 2e6, 1024
    tau = time_constant_samples(2e-3, rate)  # 4000 samples
    rng = np.random.default_rng(3)
    t = np.arange(n)
    dc = (30 - 40j) * (1 + 0.01 * np.sin(2 * np.pi * t / 400_000))  # 0.5-unit swing of a 50-unit carrier
    noise = 0.1 * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    y = DCTracker(tau, block=block).process((dc + noise).astype(np.complex64))
    resid = (y - noise)[20_000:]  # what is left of the carrier
    v = 50 * 0.01 * 2 * np.pi / 400_000  # max drift per sample
    bound = v * (tau + 1.5 * block)
    assert np.max(np.abs(resid)) < 1.1 * bound + 0.01
    assert np.max(np.abs(resid)) > 0.5 * bound  # it is a lagging tracker, not a lookahead
    assert np.std(y[20_000:] - noise[20_000:] - resid) < 1e-4


def test_step_response_has_the_documented_time_constant():
    block, tau = 100, 2000.0
    n = 20_000
    x = np.zeros(n, np.complex64)
    x[5000:] = 1.0  # DC step at block 50
    tr = DCTracker(tau, block=block)
    tr.process(x[:10_000])
    # the estimate applied to block k > 50 has 1 - e = exp(-(k - 50) * block / tau): it decays
    # with time constant tau, one block late (block 50 itself still sees the old estimate)
    k = 10_000 // block - 5000 // block  # tr.dc is the estimate for block 100
    assert 1 - tr.dc.real == pytest.approx(math.exp(-k * block / tau), rel=1e-9)
    assert tr.blocks_done == 100


def test_real_input_and_track_only_mode():
    x = np.full(3000, 2.5, np.float32)
    y = DCTracker(500, block=100).process(x)
    assert y.dtype == np.float32
    np.testing.assert_allclose(y, 0, atol=1e-6)
    t = DCTracker(500, block=100, remove=False)
    assert t.dc is None
    out = t.process(x)
    np.testing.assert_array_equal(out, x)
    assert t.dc == pytest.approx(2.5)
    with pytest.raises(ValueError):
        DCTracker(0)
    with pytest.raises(ValueError):
        time_constant_samples(-1, 2e6)


def test_estimate_dc_mean_and_robust_median():
    rng = np.random.default_rng(5)
    x = (3 + 1j) + 0.01 * (rng.standard_normal(1000) + 1j * rng.standard_normal(1000))
    x[100:300] += 5  # a strong burst on 20 % of the window
    assert abs(estimate_dc(x, "median") - (3 + 1j)) < 0.01
    assert abs(estimate_dc(x) - (4 + 1j)) < 0.01  # the mean sees the burst
    assert math.isnan(estimate_dc(np.zeros(0, np.complex64)).real)
    assert estimate_dc(np.array([1.0, 3.0])) == 2.0
    with pytest.raises(ValueError):
        estimate_dc(x, "mode")
