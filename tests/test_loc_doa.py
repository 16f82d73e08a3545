"""EllDoA (Theorem 4.1, ellipse form), MUSIC, and tone calibration."""

import json
import math

import numpy as np
import pytest

from sdr_reader.errors import InputError
from sdr_reader.localization import doa, tone_calibration as tc

LAM = 299_792_458.0 / 868e6
DX = 0.15


def _phases(tag, tx=(-0.5, 0.0), a=(0.0, 0.0), b=(DX, 0.0), common=1.3):
    t = np.asarray(tag, float)
    dct = np.linalg.norm(t - tx)
    pa = (2 * np.pi * (dct + np.linalg.norm(t - a)) / LAM + common) % (2 * np.pi)
    pb = (2 * np.pi * (dct + np.linalg.norm(t - b)) / LAM + common) % (2 * np.pi)
    return pa, pb


@pytest.mark.parametrize("angle", [-60.0, -35.0, -5.0, 0.5, 20.0, 47.0])
def test_elldoa_closed_form_far_field(angle):
    mid = np.array([DX / 2, 0.0])
    tag = mid + 30.0 * np.array([math.sin(math.radians(angle)), math.cos(math.radians(angle))])
    pa, pb = _phases(tag)
    th = doa.elldoa_closed_form(pa, pb, DX, LAM)
    assert math.degrees(th) == pytest.approx(angle, abs=0.05)
    assert math.degrees(doa.true_doa(tag, (0, 0), (DX, 0))) == pytest.approx(angle, abs=1e-9)


def test_theorem_cases_match_wrapped_difference():
    rng = np.random.default_rng(3)
    pa, pb = rng.uniform(0, 2 * np.pi, (2, 2000))
    th = doa.elldoa_closed_form(pa, pb, DX, LAM)
    s = np.clip(LAM * doa.wrap_pi(pa - pb) / (2 * np.pi * DX), -1, 1)
    assert np.allclose(th, np.arcsin(s), atol=1e-12)


def test_elldoa_rejects_wide_spacing():
    with pytest.raises(ValueError):
        doa.elldoa_closed_form(0.1, 0.2, 0.6 * LAM, LAM)


def test_ellipse_intersections_are_on_both_ellipses():
    pa, pb = _phases((0.4, 1.3))
    L1 = doa.ellipse_axes(pa, LAM, 15)
    L2 = doa.ellipse_axes(pb, LAM, 15)
    pts = doa.ellipse_pair_intersections(-0.5, 0.0, DX, L1, L2)
    assert len(pts) > 5
    s1 = np.hypot(pts[:, 0] + 0.5, pts[:, 1]) + np.hypot(pts[:, 0], pts[:, 1])
    s2 = np.hypot(pts[:, 0] + 0.5, pts[:, 1]) + np.hypot(pts[:, 0] - DX, pts[:, 1])
    assert np.min(np.abs(s1[:, None] - L1[None, :]), axis=1).max() < 1e-9
    assert np.min(np.abs(s2[:, None] - L2[None, :]), axis=1).max() < 1e-9


@pytest.mark.parametrize("tag", [(0.9, 1.2), (-0.6, 1.4), (0.1, 1.6)])
def test_elldoa_ellipses_and_music_near_field(tag):
    truth = math.degrees(doa.true_doa(tag, (0, 0), (DX, 0)))
    pa, pb = _phases(tag)
    th, pts = doa.elldoa_ellipses(pa, pb, -0.5, 0.0, DX, LAM)
    assert math.degrees(th) == pytest.approx(truth, abs=0.3)
    mu = doa.music_doa(doa.snapshots_from_phases([pa], [pb]), DX, LAM)
    assert math.degrees(mu) == pytest.approx(truth, abs=0.5)


def test_music_with_noise_matches_closed_form_on_many_snapshots():
    rng = np.random.default_rng(0)
    pa, pb = _phases((0.7, 1.1))
    n = 200
    common = rng.uniform(0, 2 * np.pi, n)
    A = pa + common + np.deg2rad(10) * rng.standard_normal(n)
    B = pb + common + np.deg2rad(10) * rng.standard_normal(n)
    truth = math.degrees(doa.true_doa((0.7, 1.1), (0, 0), (DX, 0)))
    m = math.degrees(doa.music_doa(doa.snapshots_from_phases(A, B), DX, LAM))
    e = math.degrees(doa.elldoa_from_reads(A, B, DX, LAM))
    assert abs(m - truth) < 1.5 and abs(e - truth) < 1.5


def test_tone_calibration_recovers_offsets_and_roundtrips(tmp_path):
    rng = np.random.default_rng(1)
    rx = np.array([[0, 0, 1.2], [DX, 0, 1.2], [0.6, 0, 1.2]])
    tone = np.array([DX / 2, 1.0, 1.2])
    psi = np.array([0.0, 2.0, -1.0])
    d = np.linalg.norm(rx - tone, axis=1)
    n = np.arange(4000)
    x = np.exp(-1j * 2 * np.pi * d / LAM + 1j * psi)[:, None] * np.exp(1j * 0.02 * n)[None, :]
    x = x + 0.05 * (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape))
    cal = tc.calibrate_tone(x, ["rx1", "rx2", "rx3"], 868e6, tone_xyz=tone, antenna_xyz=rx)
    assert cal.offset("rx2", 868e6) == pytest.approx(2.0, abs=0.01)
    assert cal.offset("rx3", 868e6) == pytest.approx(-1.0, abs=0.01)
    # without the geometry the far receiver (not equidistant) is wrong: the term matters
    bad = tc.calibrate_tone(x, ["rx1", "rx2", "rx3"], 868e6)
    assert abs(doa.wrap_pi(bad.offset("rx3", 868e6) + 1.0)) > 0.5
    p = tmp_path / "cal.json"
    cal.save(str(p))
    back = tc.Calibration.load(str(p))
    assert back.offset("rx3", 868e6 + 100) == pytest.approx(cal.offset("rx3", 868e6))
    # "+" phases: phi_i = geometric - psi_i, corrected = geometric - psi_1
    ph = np.array([1.0 - psi[0], 1.0 - psi[1], 1.0 - psi[2]]) % (2 * np.pi)
    corr = back.correct_phases(ph, ["rx1", "rx2", "rx3"], 868e6)
    assert np.allclose(doa.wrap_pi(corr - 1.0), 0, atol=0.02)
    with pytest.raises(InputError, match="rx9"):
        back.offset("rx9", 868e6)
    with pytest.raises(InputError, match="MHz"):
        back.offset("rx2", 866.9e6)


def test_calibration_file_errors(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"reference": "rx1", "offsets": [{"antenna": "rx2", "freq_hz": 868e6}]}))
    with pytest.raises(InputError, match=r"offsets\[0\].offset_rad"):
        tc.Calibration.load(str(p))
    p.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        tc.Calibration.load(str(p))
    with pytest.raises(InputError, match="coherence"):
        tc.calibrate_tone(np.vstack([np.ones(100), np.random.default_rng(0).standard_normal(100)]),
                          ["a", "b"], 868e6)
