"""Carrier acquisition, tracking, NCO and DC removal (dsp/carrier.py)."""

import numpy as np
import pytest

from dsp.carrier import (STATUS_NO_CARRIER, STATUS_OK, STATUS_OUT_OF_RANGE, CarrierTracker, DcRemover, Nco,
                         acquire_carrier, phasor)


def _noise(rng, n, sigma):
    return (rng.standard_normal(n) + 1j * rng.standard_normal(n)) * sigma / np.sqrt(2)


def _tone(n, rate, f, amp=1.0, phase=0.0, drift=0.0):
    t = np.arange(n) / rate
    return amp * np.exp(1j * (phase + 2 * np.pi * (f * t + 0.5 * drift * t * t)))


def _chunks(x, rng):
    """Random uneven chunking including empty and 1-sample chunks."""
    out, i = [], 0
    while i < len(x):
        k = int(rng.choice([0, 1, 7, 1000, 4093, 20011]))
        out.append(x[i:i + k])
        i += k
    return out


@pytest.mark.parametrize("rate", [250e3, 1e6, 4e6])
def test_acquire_anywhere_in_range(rate):
    rng = np.random.default_rng(1)
    n = 1 << 15
    for f in (-240e3, -51234.5, 0.0, 3.3, 99999.9, 249e3):
        if abs(f) >= rate / 2:
            continue
        x = _tone(n, rate, f, 0.3, 0.7) + _noise(rng, n, 0.05)
        # a weaker tag-like line must not capture the estimate
        x += _tone(n, rate, f + rate / 10, 0.01)
        est = acquire_carrier(x, rate)
        assert est.status == STATUS_OK
        assert abs(est.freq_hz - f) < 0.02 * est.bin_hz, (f, est)
        assert abs(est.power_dbfs - 20 * np.log10(0.3)) < 1.5


def test_no_carrier_and_out_of_range():
    rng = np.random.default_rng(2)
    rate, n = 1e6, 1 << 15
    est = acquire_carrier(_noise(rng, n, 0.1), rate)
    assert est.status == STATUS_NO_CARRIER and np.isnan(est.freq_hz)
    x = _tone(n, rate, 320e3, 0.5) + _noise(rng, n, 0.01) + _tone(n, rate, 220e3, 0.005)
    est = acquire_carrier(x, rate)
    assert est.status == STATUS_OUT_OF_RANGE
    assert abs(est.strongest_hz - 320e3) < 2 * est.bin_hz
    assert "outside" in est.message()


def test_nco_phase_continuous_across_calls():
    rate = 1e6
    x = _tone(50000, rate, 12345.6, 1.0, 0.3).astype(np.complex64)
    nco = Nco(rate)
    y = np.concatenate([nco.mix(x[:1], 12345.6), nco.mix(x[1:777], 12345.6), nco.mix(x[777:], 12345.6)])
    assert np.max(np.abs(y - np.exp(0.3j))) < 2e-4
    p = phasor(3000, 0.01, 0.5)
    assert np.max(np.abs(p - np.exp(1j * (0.5 + 0.01 * np.arange(3000))))) < 1e-5


def test_tracker_follows_drift_and_is_chunk_invariant():
    rng = np.random.default_rng(3)
    rate, n = 1e6, 2_000_000
    f0, drift = -123456.0, 40.0  # Hz, Hz/s
    x = (_tone(n, rate, f0, 0.2, 1.0, drift) + _noise(rng, n, 0.05)).astype(np.complex64)
    tr = CarrierTracker(rate, mode="bistatic")
    y = np.concatenate([tr.process(c) for c in np.array_split(x, 37)] + [tr.flush()])
    assert len(y) == n
    assert tr.status == STATUS_OK
    true_end = f0 + drift * n / rate
    assert abs(tr.cfo_hz - true_end) < 3.0, (tr.cfo_hz, true_end)
    # after lock-in the shifted carrier has a stable phase: residual frequency < 3 Hz
    tail = y[n // 2:].reshape(-1, 1000).mean(axis=1)
    f_res = np.angle(np.sum(tail[1:] * np.conj(tail[:-1]))) * rate / (2 * np.pi * 1000)
    assert abs(f_res) < 3.0
    tr2 = CarrierTracker(rate, mode="bistatic")
    y2 = np.concatenate([tr2.process(c) for c in _chunks(x, rng)] + [tr2.flush()])
    assert np.allclose(y, y2, atol=1e-4)


def test_tracker_reports_no_carrier_and_passes_samples():
    rng = np.random.default_rng(4)
    x = _noise(rng, 100000, 0.1).astype(np.complex64)
    tr = CarrierTracker(1e6)
    y = np.concatenate([tr.process(x[:30000]), tr.process(x[30000:]), tr.flush()])
    assert tr.status == STATUS_NO_CARRIER
    assert np.array_equal(y, x)


def test_dc_remover_keeps_subcarrier_and_kills_drifting_carrier():
    rng = np.random.default_rng(5)
    rate, n = 1e6, 400_000
    carrier = _tone(n, rate, 0.0, 0.8, 0.2, drift=0.0) * np.exp(1j * 2 * np.pi * 5.0 * np.arange(n) / rate)
    sub = _tone(n, rate, 5e3, 0.01, 0.4)
    x = (carrier + sub + _noise(rng, n, 1e-4)).astype(np.complex64)
    dc = DcRemover(rate)
    y = np.concatenate([dc.process(c) for c in _chunks(x, rng)])
    seg = slice(10000, n)
    resid = y[seg] - sub[seg]
    # carrier suppressed by > 50 dB relative to its amplitude
    lowpass = resid[: len(resid) // 1000 * 1000].reshape(-1, 1000).mean(axis=1)
    assert np.sqrt(np.mean(np.abs(lowpass) ** 2)) < 0.8 * 10 ** (-50 / 20)
    # subcarrier amplitude preserved to within 1 %
    amp = np.abs(np.mean(y[seg] * np.exp(-2j * np.pi * 5e3 * np.arange(n)[seg] / rate)))
    assert abs(amp / 0.01 - 1) < 0.01
    # chunk invariance
    y1 = DcRemover(rate).process(x)
    assert np.allclose(y, y1, atol=1e-6)


def test_nco_is_frequency_shift_with_changing_frequency():
    # carrier.Nco is dsp.nco.FrequencyShift at -f: the same rotation as a float-phase mixer
    # exp(-j (phi0 + sum of 2 pi f_k / rate)) when f changes between calls
    from dsp.nco import FrequencyShift

    rng = np.random.default_rng(3)
    rate = 2e6
    x = (_noise(rng, 40000, 1.0)).astype(np.complex64)
    nco, fs = Nco(rate, 0.4), FrequencyShift(0.0, rate, -0.4)
    phi, pos, ys, ref, ref2 = 0.4, 0, [], [], []
    for n in (1, 999, 4096, 7, 20000, 14897):
        f = float(rng.uniform(-250e3, 250e3))
        seg = x[pos:pos + n]
        ys.append(nco.mix(seg, f))
        fs.set_frequency(-f)
        ref2.append(fs.process(seg))
        ref.append(seg * np.exp(-1j * (phi + 2 * np.pi * f / rate * np.arange(n))))
        phi += 2 * np.pi * f / rate * n
        assert abs(np.angle(np.exp(1j * (nco.phase - phi)))) < 1e-9
        pos += n
    y = np.concatenate(ys)
    assert np.array_equal(y, np.concatenate(ref2))
    assert np.max(np.abs(y - np.concatenate(ref))) < 1e-5 * np.max(np.abs(x))
    assert y.dtype == np.complex64


def test_dc_remover_is_not_the_iir_dc_tracker():
    # why DcRemover is not folded into dsp.dc.DCTracker: on a linearly drifting DC the
    # two-block extrapolation leaves ~0, the one-pole IIR a lag of v (tau + 1.5 block)
    from dsp.dc import DCTracker

    rate, n = 1e6, 200000
    v = 0.2                                   # DC drift per second (full scale)
    x = (0.3 + v * np.arange(n) / rate).astype(np.complex64)
    y1 = DcRemover(rate, block=1000).process(x)
    y2 = DCTracker(time_constant=5000, block=1000).process(x)
    tail = slice(n // 2, None)
    assert np.max(np.abs(y1[tail])) < 1e-5
    lag = v * (5000 + 1.5 * 1000) / rate
    assert abs(float(np.median(np.abs(y2[tail]))) - lag) < 0.3 * lag
