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


# --------------------------------------------------------------------------- pruned spectrum, derotation, ML

from dsp.carrier import shift_frequency  # noqa: E402
from dsp.tone import (PrunedSpectrum, derotate_carrier, pruned_branches, refine_line, refine_line_ml,  # noqa: E402
                      remove_carrier_phase)


def noisy(rng, n, sigma):
    return sigma * (rng.standard_normal(n) + 1j * rng.standard_normal(n)) / np.sqrt(2)


@pytest.mark.parametrize("n,shift", [(500000, 0), (500000, -30617), (1 << 16, 123), (12347, 5)])
def test_pruned_spectrum_equals_the_fft_at_any_bins(n, shift):
    rng = np.random.default_rng(7)
    x = (noisy(rng, n, 1.0) + 0.5).astype(np.complex64)
    X = spectrum(x)
    P = PrunedSpectrum(x.copy(), shift=shift)
    assert P.branches == pruned_branches(n) and len(P) == n
    scale = float(np.max(np.abs(X)))
    k = rng.integers(-2 * n, 2 * n, 3000)
    assert np.max(np.abs(P[k] - X[(k + shift) % n])) < 1e-6 * scale
    for lo, hi in [(30000 % n, 30000 % n + 1250), (-4000, 4000), (n - 300, n + 300)]:
        kk = np.arange(lo, hi + 1)
        assert np.max(np.abs(P.run(lo, hi) - X[(kk + shift) % n])) < 1e-6 * scale
    assert np.max(np.abs(P[np.arange(-90, 90, 3)] - X[(np.arange(-90, 90, 3) + shift) % n])) < 1e-6 * scale
    assert P[7] == pytest.approx(complex(X[(7 + shift) % n]), abs=1e-6 * scale)
    d = P.dense([(100, 200), (-50, 50, 5)])
    assert np.isnan(d[(300 + shift) % n]) or P.branches == 1
    assert np.max(np.abs(d[np.arange(100, 201) % n] - X[(np.arange(100, 201) + shift) % n])) < 1e-6 * scale
    assert np.max(np.abs(P.full() - np.roll(X, -shift))) < 1e-6 * scale


def test_quiet_outside_agrees_with_the_whole_spectrum():
    n, rate = 500000, 1e6
    t = np.arange(n)
    rng = np.random.default_rng(2)
    sh = int(round(-61234.3 * n / rate))
    for f2, a2, quiet in [(123456.7, 0.2, False), (125000.3, 0.2, False), (-187495.0, 0.15, True),
                          (40000.0, 0.01, True), (3000.0, 0.3, False)]:
        x = (0.5 * np.exp(2j * np.pi * -61234.3 * t / rate) + a2 * np.exp(2j * np.pi * f2 * t / rate)
             + noisy(rng, n, 1e-3)).astype(np.complex64)
        Y = np.roll(spectrum(x), -sh)
        lim = float(np.max(np.abs(Y[:3])) ** 2) / 10
        assert (float(np.max(np.abs(Y[13750:n - 13750 + 1])) ** 2) <= lim) == quiet
        P = PrunedSpectrum(x, shift=sh)
        assert P.quiet_outside(13750, lim) == quiet


@pytest.mark.parametrize("f_hz", [-61234.3, 0.0, -61233.0, 123456.78])
def test_one_pass_derotation_equals_nco_then_phase_strip(f_hz):
    n, rate, block = 500000, 1e6, 176
    t = np.arange(n)
    rng = np.random.default_rng(4)
    pn = np.cumsum(rng.standard_normal(n)) * 1e-4          # carrier phase noise (random walk)
    x = (0.5 * np.exp(1j * (2 * np.pi * f_hz * t / rate + pn))
         + 1e-3 * np.exp(1j * (2 * np.pi * (f_hz + 60000.2) * t / rate + pn)) + noisy(rng, n, 1e-4)).astype(np.complex64)
    y = shift_frequency(x, rate, f_hz)
    applied, step = remove_carrier_phase(y, block)
    Y = spectrum(y)
    z = x.copy()
    d = derotate_carrier(z, rate, block, f_hz)
    assert d.applied == applied and d.step_rad == pytest.approx(step, abs=1e-6)
    assert d.shift_bins == int(round(f_hz * n / rate))
    Q = PrunedSpectrum(z, shift=d.shift_bins)
    kk = np.arange(29000, 31000)
    # the carrier phase noise is gone from the sideband in both; they agree to ~1e-5 of the line
    assert np.max(np.abs(Q[kk] - Y[kk])) < 2e-5 * np.max(np.abs(Y[kk]))
    assert int(np.argmax(np.abs(Q[kk]))) == int(np.argmax(np.abs(Y[kk])))


def test_derotation_without_a_carrier_is_only_the_shift():
    rng = np.random.default_rng(5)
    n, rate = 100000, 1e6
    x = noisy(rng, n, 1.0).astype(np.complex64)
    z = x.copy()
    d = derotate_carrier(z, rate, 176, 12345.6)
    assert not d.applied and d.step_rad == 0.0
    ref = shift_frequency(x, rate, 12345.6)
    Q = PrunedSpectrum(z, shift=d.shift_bins)
    R = spectrum(ref)
    k = np.arange(-500, 500)
    # equal up to a constant phase (the NCO's) and the sub-block phase steps (< 1e-4 rad)
    c = np.vdot(Q[k], R[k % n]) / abs(np.vdot(Q[k], R[k % n]))
    assert np.max(np.abs(Q[k] * c - R[k % n])) < 2e-4 * np.max(np.abs(R))


def test_ml_line_refinement_reaches_the_crb():
    rng = np.random.default_rng(11)
    n, rate, snr_db = 8192, 1e5, -10.0
    t = np.arange(n)
    # noiseless: exact, at any offset
    for dlt in (0.0, 0.21, 0.5, -0.37):
        X = spectrum(np.exp(1j * (2 * np.pi * (500 + dlt) * t / n + 0.3)))
        pos, pw = refine_line_ml(X, 500)
        assert pos == pytest.approx(500 + dlt, abs=1e-6) and pw == pytest.approx(n * n, rel=1e-6)
    sig = 10 ** (-snr_db / 20)
    ec, em = [], []
    for _ in range(300):
        f = 20000 + rng.uniform(0, 20)
        x = np.exp(1j * (2 * np.pi * f * t / rate + rng.uniform(0, 6))) + noisy(rng, n, sig)
        X = spectrum(x)
        k = int(round(f * n / rate))
        ec.append(refine_line(X, k)[0] * rate / n - f)
        em.append(refine_line_ml(X, k)[0] * rate / n - f)
    crb = crb_tone_hz(10 ** (snr_db / 10), n, rate)
    rc, rm = np.sqrt(np.mean(np.square(ec))) / crb, np.sqrt(np.mean(np.square(em))) / crb
    assert 1.3 < rc < 1.8          # Candan: ~1.5x the CRB
    assert 0.85 < rm < 1.2         # ML on 9 bins: ~1.05x


def test_robust_mean_does_not_collapse_onto_a_pair_of_equal_values():
    # a few windows of a drifting value, two of which coincide: the Hampel passes used to
    # shrink the scale to 0 and keep only the pair (value 1.0, std_err 0.0)
    r = robust_mean([1.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    assert r.n_used >= 3
    assert r.std_err > 0.2
    assert 1.2 < r.value < 4.0
    # near-equal pair: same guard
    r = robust_mean([1.0, 1.01, 2.0, 3.0, 4.0, 5.0])
    assert r.n_used >= 3 and r.std_err > 0.2
