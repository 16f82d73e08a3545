"""Baselines on the common bench: ReLock, BackPos-style hyperbolic positioning, hologram."""

import numpy as np
import pytest

from sdr_reader.localization import baselines, refine, scene
from sdr_reader.localization.reads import make_problem

LAM = 299792458.0 / 866.9e6


@pytest.fixture(scope="module")
def los():
    return scene.los_line_2d(5, n_tags=4)


@pytest.fixture(scope="module")
def sparse():
    return scene.los_line_2d(6, n_tags=4, sparse=True)


def _errs(sc, fn):
    out = []
    for epc in sc.reads.epcs():
        p = make_problem(sc.reads.for_epc(epc), sc.boxes[epc],
                         groups="antenna_channel" if sc.per_channel else "antenna")
        out.append(np.linalg.norm(fn(p).x - sc.truth[epc]))
    return np.array(out)


def test_relock_dense_los(los):
    assert _errs(los, baselines.relock).mean() < 0.01


def test_relock_fails_on_sparse_reads_where_ml_does_not(sparse):
    e_relock = _errs(sparse, baselines.relock)
    e_ml = _errs(sparse, lambda p: refine.search_and_refine(p))
    assert e_ml.mean() <= 0.05
    assert e_relock.mean() > 0.10 and e_relock.mean() > 5 * e_ml.mean()


def test_relock_passes_split_at_large_steps():
    sc = scene.los_line_2d(0, n_tags=1, n_reads=100)
    epc = sc.reads.epc[0]
    tr = sc.reads.for_epc(epc)
    tr.xyz[50:, 0] += 0.5  # a 0.5 m jump in the middle of the pass
    p = make_problem(tr, (0, 3.5, 0.3, 1.5, 0, 0))
    passes = baselines.relock_passes(p, 0.05, 5)
    assert [len(q) for q in passes] == [50, 50]
    r = baselines.relock(p)
    assert "2 passes" in " ".join(r.notes)


def test_relock_flags_when_no_pass_survives(sparse):
    epc = sparse.reads.epcs()[0]
    p = make_problem(sparse.reads.for_epc(epc), sparse.boxes[epc])
    r = baselines.relock(p)
    assert not r.success and any("unwrapped across gaps" in n for n in r.notes)


def test_backpos_los(los):
    assert _errs(los, baselines.backpos).mean() < 0.02


def test_hologram_los_and_hopping(los):
    assert _errs(los, baselines.hologram).mean() < 0.01
    hop = scene.los_line_2d(7, n_tags=2, hop=True, quantize_bits=12)
    assert len(set(hop.reads.freq_hz.tolist())) == 4
    assert _errs(hop, baselines.hologram).mean() < 0.01


def test_hologram_peak_is_the_coherent_sum():
    sc = scene.los_line_2d(8, n_tags=1, sigma_rad=0.0)
    epc = sc.reads.epc[0]
    p = make_problem(sc.reads.for_epc(epc), sc.boxes[epc])
    # noiseless: the profile likelihood is exactly 1 at the truth and lower elsewhere
    s = refine.profile_loglik(p, np.array([sc.truth[epc], sc.truth[epc] + [0.05, 0.0, 0.0]]))
    assert s[0] == pytest.approx(1.0, abs=1e-4) and s[1] < 0.9


def test_scene_channel_model():
    # line of sight alone gives exactly 4 pi d / lambda; a wall image adds the seed's h^2 terms
    a = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]])
    t = np.array([0.1, 1.0, 0.0])
    d = np.linalg.norm(a - t, axis=1)
    ph = scene.channel_phase_plus(scene.monostatic_channel(a, t, 866.9e6))
    np.testing.assert_allclose(ph, np.mod(4 * np.pi * d / LAM, 2 * np.pi), atol=1e-9)
    w = scene.Wall((0, 1.5, 0), (0, 1, 0), -0.5)
    assert np.allclose(scene.mirror(t, w), [0.1, 2.0, 0.0])
    k = 2 * np.pi / LAM
    d1 = np.linalg.norm(a - [0.1, 2.0, 0.0], axis=1)
    h = np.exp(-1j * k * d) / d - 0.5 * np.exp(-1j * k * d1) / d1
    np.testing.assert_allclose(scene.monostatic_channel(a, t, 866.9e6, walls=(w,)), h * h, rtol=1e-12)


def test_impairments():
    rng = np.random.default_rng(0)
    q = scene.impair_phase(np.full(1000, 1.0), rng, sigma_rad=0.0, quantize_bits=12)
    step = 2 * np.pi / 4096
    np.testing.assert_allclose(q / step, np.round(q / step), atol=1e-9)
    amb = scene.impair_phase(np.full(4000, 1.0), rng, sigma_rad=0.0, pi_ambiguity_frac=0.25)
    frac = np.mean(np.abs(amb - (1.0 + np.pi)) < 1e-9)
    assert 0.2 < frac < 0.3


def test_bistatic_and_rician_simulation():
    rng = np.random.default_rng(0)
    rx = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    tx = np.array([0.5, -0.2, 0.0])
    tag = np.array([0.3, 1.0, 0.2])
    r = scene.simulate_bistatic(tx, rx, ["a", "b"], tag, "T", rng, sigma_rad=0.0, theta_rx={"b": 0.5})
    d = np.linalg.norm(tx - tag) + np.linalg.norm(rx - tag, axis=1)
    want = np.mod(2 * np.pi * d / LAM + np.array([0.0, 0.5]), 2 * np.pi)
    np.testing.assert_allclose(r.phase_rad, want, atol=1e-9)
    path = scene.line_path([0, 0, 0], [2, 0, 0], 400)
    ric = scene.simulate_monostatic(path, ["1"] * 400, tag, "T", rng, sigma_rad=0.0, rician_k_db=6.0)
    clean = scene.simulate_monostatic(path, ["1"] * 400, tag, "T", rng, sigma_rad=0.0)
    spread = np.std(np.angle(np.exp(1j * (ric.phase_rad - clean.phase_rad))))
    # K = 6 dB: phase spread ~ sqrt(1 / (2K)) ~ 0.35 rad
    assert 0.25 < spread < 0.5
