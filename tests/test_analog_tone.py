"""Tone/subcarrier estimation kernels, the CRB and robust aggregation."""
import numpy as np
import pytest

from dsp.aggregate import densest_histogram_sg, robust_mean, weighted_median
from dsp.tone import (candan_delta, crb_subcarrier_hz, crb_tone_hz, estimate_subcarrier, estimate_tone,
                      find_carrier, refine_tone_ml, spectrum)


def tone(n, rate, f, amp=1.0, phase=0.3):
    t = np.arange(n) / rate
    return amp * np.exp(1j * (2 * np.pi * f * t + phase))


def test_crb_formula_against_hand_value():
    # var = 6 rate^2 / ((2 pi)^2 snr n (n^2 - 1)); snr 1, n 1000, rate 1e3
    n, rate = 1000, 1e3
    assert crb_tone_hz(1.0, n, rate) == pytest.approx(np.sqrt(6e6 / (4 * np.pi ** 2 * n * (n * n - 1))))
    # two fundamental lines halve the variance of one
    assert crb_subcarrier_hz(1.0, n, rate, (1,)) == pytest.approx(crb_tone_hz(1.0, n, rate) / np.sqrt(2))
    # a 3rd-harmonic pair (1/9 the power, 3x the lever) is worth as much as the fundamental pair
    assert crb_subcarrier_hz(1.0, n, rate, (1, 3)) == pytest.approx(crb_tone_hz(1.0, n, rate) / 2)


@pytest.mark.parametrize("delta", [0.0, 0.13, 0.37, 0.5, -0.29])
def test_noiseless_tone_is_found_to_a_tiny_fraction_of_a_bin(delta):
    n, rate = 4096, 1e5
    f = (500 + delta) * rate / n
    x = tone(n, rate, f)
    assert estimate_tone(x, rate, f - 200, f + 200) == pytest.approx(f, abs=2e-3 * rate / n)
    assert refine_tone_ml(x, rate, f + 0.3 * rate / n) == pytest.approx(f, abs=1e-6 * rate / n)


def test_candan_delta_sign_and_clip():
    n = 1024
    X = spectrum(tone(n, 1.0, 100.25 / n))
    d = candan_delta(complex(X[99]), complex(X[100]), complex(X[101]), n)
    assert d == pytest.approx(0.25, abs=1e-3)
    assert candan_delta(0j, 0j, 0j, n) == 0.0


def test_interpolated_fft_within_2x_crb_in_noise():
    rng = np.random.default_rng(3)
    n, rate, snr_db = 8192, 1e5, -5.0
    sigma = 10 ** (-snr_db / 20)
    errs = []
    for _ in range(150):
        f = 20000 + rng.uniform(0, 20)
        x = tone(n, rate, f, phase=rng.uniform(0, 6)) + sigma * (rng.standard_normal(n) + 1j * rng.standard_normal(n)) / np.sqrt(2)
        errs.append(estimate_tone(x, rate, f - 100, f + 100) - f)
    rmse = np.sqrt(np.mean(np.square(errs)))
    crb = crb_tone_hz(10 ** (snr_db / 10), n, rate)
    assert 0.8 * crb < rmse < 2.0 * crb


def square_subcarrier(n, rate, F, cfo, amp, harmonics=(1, 3, 5)):
    t = np.arange(n) / rate
    ph = 2 * np.pi * F * t + 0.4
    s = sum(4 / (np.pi * k) * np.sin(k * ph) for k in harmonics)
    return np.exp(2j * np.pi * cfo * t) * (1.0 + amp * np.exp(0.9j) * s)


def test_subcarrier_from_sideband_pairs_cancels_cfo_and_uses_harmonics():
    rng = np.random.default_rng(5)
    n, rate = 1 << 16, 5e5
    F, cfo = 61234.37, -23456.8
    amp = 0.01
    line = amp * 2 / np.pi
    sigma = line / 10 ** (-10 / 20)   # per-sample line SNR -10 dB
    x = square_subcarrier(n, rate, F, cfo, amp) + sigma * (rng.standard_normal(n) + 1j * rng.standard_normal(n)) / np.sqrt(2)
    X = spectrum(x.astype(np.complex64))
    car = find_carrier(X, rate, 250e3)
    assert car.found and car.offset_hz == pytest.approx(cfo, abs=0.05)
    # give a CFO 3 Hz off: the pair difference cancels it
    e = estimate_subcarrier(X, rate, car.offset_hz + 3.0, F - 1000, F + 1000, harmonics=(1, 3))
    assert e.detected and e.harmonics_used == (1, 3)
    assert e.frequency_hz == pytest.approx(F, abs=6 * e.std_hz)
    assert e.cfo_hz == pytest.approx(cfo, abs=0.5)
    # a fundamental line's bin SNR is per-sample SNR + 10 log10 N
    assert e.snr_db == pytest.approx(-10 + 10 * np.log10(n), abs=1.5)
    # the nothing-there case
    e2 = estimate_subcarrier(X, rate, car.offset_hz, 100000, 102000)
    assert not e2.detected


def test_carrier_outside_search_range_is_flagged():
    n, rate = 1 << 14, 1e6
    x = tone(n, rate, 300e3, 1.0) + 1e-3 * tone(n, rate, 10e3)
    c = find_carrier(spectrum(x), rate, 250e3)
    assert not c.found and c.outside
    c2 = find_carrier(spectrum(1e-3 * np.ones(n) * 0 + np.random.default_rng(0).standard_normal(n) * 1e-3), rate, 250e3)
    assert not c2.found and not c2.outside


def test_weighted_median_and_robust_mean():
    assert weighted_median([1, 2, 3, 100]) == pytest.approx(2.5)
    assert weighted_median([1, 2, 3], [1, 1, 10]) == 3
    rng = np.random.default_rng(0)
    v = 50 + rng.standard_normal(200)
    v[::10] += rng.uniform(20, 200, 20)       # 10 % gross outliers, all on one side
    r = robust_mean(v)
    assert abs(r.value - 50) < 0.25 and r.n_used <= 182 and r.n_total == 200
    assert abs(np.mean(v) - 50) > 5           # the plain mean is ruined
    h = densest_histogram_sg(v)
    assert abs(h.value - 50) < 1.0
    w = 50 + 0.3 * rng.standard_normal(40)
    w[:22] = rng.uniform(-1200, 1200, 22)      # 55 % scattered outliers: a median would be lost
    assert abs(robust_mean(w).value - 50) < 0.3
    assert np.isnan(robust_mean([np.nan]).value) and robust_mean([]).n_total == 0
    assert robust_mean([3.0, 3.0, 3.0]).value == 3.0


def test_robust_mean_beats_histogram_method_on_clean_and_contaminated_data():
    rng = np.random.default_rng(1)
    err_r, err_h = [], []
    for _ in range(300):
        v = rng.standard_normal(40)
        bad = rng.random(40) < 0.1
        v[bad] += rng.uniform(8, 40, bad.sum()) * rng.choice([-1, 1], bad.sum())
        err_r.append(robust_mean(v).value)
        err_h.append(densest_histogram_sg(v).value)
    assert np.sqrt(np.mean(np.square(err_r))) < 0.8 * np.sqrt(np.mean(np.square(err_h)))
