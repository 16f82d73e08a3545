"""Sensor decoder and the 555 capacitance model."""
import math

import numpy as np
import pytest

from dsp.capacitance import (ceff_from_sensor, frequency_from_sensor, frequency_range, sensor_from_frequency)
from sdr_reader.sensors.decoder import SensorDecoder, analog_values, decode_analog, decode_fsk, vref_ok
from sdr_reader.sensors.deployment import parse_deployment

R2, CP, CS = 100e3, 47e-12, 150e-12


def test_555_forward_matches_documented_span():
    # sensor-tags.md: 5.5-455 pF spans about 138 kHz down to 45 kHz
    f = frequency_from_sensor(np.array([5.5e-12, 455e-12]), R2, CP, CS)
    assert f[0] == pytest.approx(137.9e3, rel=2e-3)
    assert f[1] == pytest.approx(45.14e3, rel=2e-3)
    # hand computation for 100 pF: Ceff = 60 pF, F = 1/(2 ln2 * 1e5 * 107e-12)
    assert float(ceff_from_sensor(100e-12, CS)) == pytest.approx(60e-12)
    assert float(frequency_from_sensor(100e-12, R2, CP, CS)) == pytest.approx(1 / (2 * math.log(2) * 1e5 * 107e-12))


def test_inverse_round_trip_and_validity():
    cs = np.geomspace(1e-12, 1e-9, 50)
    f = frequency_from_sensor(cs, R2, CP, CS)
    ceff, back, valid = sensor_from_frequency(f, R2, CP, CS)
    assert valid.all()
    np.testing.assert_allclose(back, cs, rtol=1e-9)
    fmin, fmax = frequency_range(R2, CP, CS)
    bad = np.array([fmax * 1.01, fmin, fmin * 0.9, 0.0, -5.0, np.nan, np.inf])
    ceff, cs2, valid = sensor_from_frequency(bad, R2, CP, CS)
    assert not valid.any() and np.isnan(cs2).all() and np.isnan(ceff).all()
    _, c0, v0 = sensor_from_frequency(fmax, R2, CP, CS)
    assert bool(v0) and float(c0) == pytest.approx(0.0, abs=1e-18)


def test_vref_check_bounds():
    assert vref_ok(1638) and vref_ok(1687) and vref_ok(1589)
    assert not vref_ok(1688) and not vref_ok(1588)
    assert not vref_ok(None) and not vref_ok(float("nan")) and not vref_ok("x")
    assert vref_ok(2000, expected=2000, tolerance=0.01) and not vref_ok(2021, expected=2000, tolerance=0.01)


DEP = parse_deployment({"tag": [
    {"id": 7, "protocol": "fsk", "calibration": {"coefficients": [-12.0, 85.0], "unit": "%VWC"}},
    {"id": 9, "protocol": "fsk", "vref_expected": 2000},
    {"id": "soil-a", "protocol": "analog", "center_hz": 120000.0, "r2_ohm": 120e3,
     "calibration": {"coefficients": [-5.0, 0.25], "input": "capacitance", "unit": "%VWC",
                     "temperature_coefficient": -0.1, "reference_temperature_c": 20.0}},
]}, "dep")


def test_fsk_values_through_deployment():
    dec = SensorDecoder(DEP)
    r = dec.fsk(7, sensor=819, vref=1638)
    assert r.ratio == pytest.approx(0.5) and r.vref_ok and r.unit == "%VWC"
    assert r.value == pytest.approx(-12 + 85 * 0.5)
    assert dec.fsk("0x7", 819, 1638).value == pytest.approx(30.5)
    bad = dec.fsk(7, 819, 1500)
    assert not bad.vref_ok and bad.value is None and bad.ratio == pytest.approx(819 / 1500)
    # tag 9 expects 2000: 1638 fails, 2000 passes
    assert not dec.fsk(9, 500, 1638).vref_ok
    r9 = dec.fsk(9, 500, 2000)
    assert r9.vref_ok and r9.value == pytest.approx(0.25) and r9.unit == "ratio"
    # unknown tag: defaults
    u = dec.fsk(1234, 409, 1638)
    assert u.unit == "ratio" and u.value == pytest.approx(409 / 1638)
    assert decode_fsk(10, 0).ratio is None and decode_fsk(10, 0).value is None


def test_analog_values_through_deployment():
    dec = SensorDecoder(DEP)
    tag = DEP.find("soil-a")
    csens = 80e-12
    f = float(frequency_from_sensor(csens, 120e3, CP, CS))
    r = dec.analog("soil-a", f)
    assert r.valid and r.capacitance_pf == pytest.approx(80.0, rel=1e-9)
    assert r.value == pytest.approx(-5 + 0.25 * 80) and r.unit == "%VWC" and not r.temperature_corrected
    rt = dec.analog("soil-a", f, temperature_c=30.0)
    assert rt.value == pytest.approx(15.0 - 1.0) and rt.temperature_corrected
    assert r.in_band == (tag.band[0] <= f <= tag.band[1])
    # default tag (analog-555 parts) gives a different capacitance for the same frequency
    d = dec.analog("unknown", f)
    assert d.unit == "pF" and d.capacitance_pf != pytest.approx(80.0, rel=1e-3)
    inv = decode_analog(500e3)
    assert not inv.valid and inv.value is None and math.isnan(inv.capacitance_pf)
    np.testing.assert_allclose(analog_values([f, f], tag), [80.0, 80.0], rtol=1e-9)
