"""Moving average, envelope, magnitude and power with carried state."""

import numpy as np
import pytest
from scipy import signal

from dsp.envelope import Envelope, MovingAverage, magnitude, power
from tests.chunking import assert_chunk_invariant


def _cx(n, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.standard_normal(n) + 1j * rng.standard_normal(n)).astype(np.complex64)


@pytest.mark.parametrize("method", ["cumsum", "fir"])
@pytest.mark.parametrize("length", [1, 2, 9, 40])
def test_moving_average_matches_lfilter(method, length):
    x = _cx(2500, seed=length) + np.complex64(5 - 3j)  # offset: cumsum rounding would show
    y = assert_chunk_invariant(lambda: MovingAverage(length, method=method), x, rtol=2e-6, atol=2e-6)
    assert y.dtype == np.complex64
    ref = signal.lfilter(np.ones(length) / length, 1, x.astype(np.complex128))
    np.testing.assert_allclose(y, ref, rtol=2e-6, atol=2e-6)


def test_moving_sum_of_integers_is_exact():
    x = np.random.default_rng(2).integers(-2**15, 2**15, 5000).astype(np.int16)
    y = assert_chunk_invariant(lambda: MovingAverage(37, normalize=False), x)
    assert y.dtype == np.int64
    ref = np.convolve(x.astype(np.int64), np.ones(37, np.int64))[: len(x)]
    np.testing.assert_array_equal(y, ref)
    mean = MovingAverage(37).process(x)
    assert mean.dtype == np.float64
    np.testing.assert_allclose(mean, ref / 37, rtol=1e-12)


def test_auto_method_choice():
    m = MovingAverage(8)
    m.process(np.zeros(3, np.float32))
    assert m.method == "fir"
    m = MovingAverage(8)
    m.process(np.zeros(3, np.int32))
    assert m.method == "cumsum"
    m = MovingAverage(100)
    m.process(np.zeros(3, np.float32))
    assert m.method == "cumsum"
    with pytest.raises(ValueError):
        MovingAverage(0)


def test_envelope_is_smoothed_magnitude():
    x = _cx(3000, seed=4)
    y = assert_chunk_invariant(lambda: Envelope(smooth=6), x, rtol=2e-6, atol=1e-6)
    assert y.dtype == np.float32
    ref = signal.lfilter(np.ones(6) / 6, 1, np.abs(x.astype(np.complex128)))
    np.testing.assert_allclose(y, ref, rtol=2e-6, atol=1e-6)
    raw = Envelope().process(x)
    np.testing.assert_array_equal(raw, np.abs(x))


def test_envelope_of_ask_follows_the_modulation():
    # 40 kHz-ish on/off keying of a rotating carrier: envelope must be ~1 and ~0.2, not the phase
    n = 4000
    a = np.where((np.arange(n) // 500) % 2 == 0, 1.0, 0.2)
    x = (a * np.exp(1j * 2 * np.pi * 0.01 * np.arange(n))).astype(np.complex64)
    e = Envelope(smooth=20).process(x)
    assert np.allclose(e[100:480], 1.0, atol=1e-5)
    assert np.allclose(e[600:980], 0.2, atol=1e-5)


def test_magnitude_and_power_dtypes():
    x = _cx(10)
    assert magnitude(x).dtype == np.float32
    p = power(x)
    assert p.dtype == np.float32
    np.testing.assert_allclose(p, np.abs(x) ** 2, rtol=1e-6)
    np.testing.assert_array_equal(power(np.array([-3.0, 2.0])), [9.0, 4.0])
