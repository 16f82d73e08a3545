"""NCO frequency shift: convention, exact phase continuity, frequency changes."""

import math
from fractions import Fraction

import numpy as np
import pytest

from dsp.nco import FrequencyShift
from tests.chunking import assert_chunk_invariant


def _cx(n, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.standard_normal(n) + 1j * rng.standard_normal(n)).astype(np.complex64)


def test_matches_direct_formula_and_is_chunk_invariant():
    x = _cx(5000)
    f, rate, ph0 = 123456.789, 2e6, 0.7
    # same rotation per sample whatever the chunking; only the last bit of a multiply may differ
    y = assert_chunk_invariant(lambda: FrequencyShift(f, rate, phase0=ph0), x, rtol=1e-6, atol=1e-7)
    assert y.dtype == np.complex64
    ref = x * np.exp(1j * (ph0 + 2 * np.pi * f * np.arange(len(x)) / rate))
    np.testing.assert_allclose(y, ref, rtol=0, atol=2e-6)


def test_positive_shift_moves_spectrum_up():
    rate, f = 1e6, 125e3
    n = 4096
    y = FrequencyShift(f, rate).process(np.ones(n, np.complex64))
    spec = np.abs(np.fft.fft(y))
    k = int(np.argmax(spec))
    assert np.fft.fftfreq(n, 1 / rate)[k] == pytest.approx(f)


def test_no_phase_drift_over_a_long_stream():
    rate, f = Fraction(2_000_000), 77777.7
    s = FrequencyShift(f, rate)
    n_total = 0
    ones = np.ones(65536 * 4 + 3, np.complex64)
    for _ in range(12):  # ~3.1 M samples in uneven chunks
        y = s.process(ones)
        n_total += len(ones)
    exact = (Fraction(repr(f)) / rate * (n_total - 1)) % 1  # phase of the last sample, cycles
    got = np.angle(y[-1]) / (2 * np.pi) % 1
    err = abs((got - float(exact) + 0.5) % 1 - 0.5)
    assert err < 1e-6
    assert s.phase_cycles() == (Fraction(repr(f)) / rate * n_total) % 1


def test_frequency_change_keeps_phase_continuous():
    x = np.ones(3000, np.complex64)
    s = FrequencyShift(1000.0, 1e6, phase0=0.25)
    a = s.process(x[:1234])
    s.set_frequency(-20000.5)
    b = s.process(x[1234:])
    ph = np.concatenate([0.25 + 2 * np.pi * 1000 * np.arange(1234) / 1e6,
                         0.25 + 2 * np.pi * 1000 * 1234 / 1e6 + 2 * np.pi * -20000.5 * np.arange(3000 - 1234) / 1e6])
    np.testing.assert_allclose(np.concatenate([a, b]), np.exp(1j * ph), atol=2e-6)
    # the jump between the last old and first new sample is one step of the old frequency
    step = np.angle(b[0] / a[-1])
    assert step == pytest.approx(2 * np.pi * 1000 / 1e6, abs=1e-5)
    s.reset()
    assert s.shift_hz == 1000 and s.phase == pytest.approx(0.25)


def test_real_input_and_errors():
    y = FrequencyShift(0.0, 1.0, phase0=math.pi / 2).process(np.array([1.0, 2.0], np.float32))
    assert y.dtype == np.complex64
    np.testing.assert_allclose(y, [1j, 2j], atol=1e-6)
    with pytest.raises(ValueError):
        FrequencyShift(1.0, 0)
    with pytest.raises(ValueError):
        FrequencyShift(float("nan"), 1e6)
