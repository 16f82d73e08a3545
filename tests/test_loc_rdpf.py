"""RDPF1/RDPF2 (seed eqs. 2.33-2.39), ML refinement, covariance and the seed scenes' accuracy."""

import math

import numpy as np
import pytest

from sdr_reader.localization import rdpf, refine, scene
from sdr_reader.localization.reads import make_problem

LAM = 299792458.0 / 866.9e6


def test_delta_metric_properties():
    # zero on every circle d = delta_rho + k lam/2, maximal (lam/4) half-way between circles
    phi = 1.3
    drho = LAM * phi / (4 * math.pi)
    d = drho + np.arange(5) * LAM / 2
    np.testing.assert_allclose(rdpf.delta_metric(d, phi, LAM), 0, atol=1e-12)
    assert rdpf.delta_metric(drho + LAM / 4, phi, LAM) == pytest.approx(LAM / 4)
    # wrap-around: phases just above 0 and just below 2 pi are close (seed's motivation)
    d0 = 1.0 - (1.0 % (LAM / 2))  # a distance whose remainder is 0
    assert rdpf.delta_metric(d0, 2 * math.pi - 0.01, LAM) < 0.001
    # the offset theta shifts the circles: (phi - theta) mod 2 pi
    assert rdpf.delta_metric(drho, phi + 0.7, LAM, theta=0.7) == pytest.approx(0, abs=1e-12)


def test_vectorized_loglik_equals_seed_formula():
    sc = scene.los_line_2d(3, n_tags=1, n_reads=40)
    p = make_problem(sc.reads, sc.boxes[sc.reads.epc[0]])
    rng = np.random.default_rng(1)
    pos = p.lo + (p.hi - p.lo) * rng.random((7, 3))
    th = rng.uniform(0, 2 * math.pi, (7, 1))
    sigma = 0.03
    geo = rdpf._Geometry(p, np.arange(p.n))
    c = p.lam ** 2 / (8 * sigma ** 2)
    got = rdpf._loglik_blocks(pos, th, geo, np.arange(p.n), c)
    d = np.linalg.norm(pos[:, None, :] - p.xyz[None], axis=2)
    delta = rdpf.delta_metric(d, p.phase[None], p.lam[None], th)
    want = -(delta ** 2).sum(axis=1) / (2 * sigma ** 2)
    np.testing.assert_allclose(got, want, rtol=2e-3, atol=0.05)


def test_low_variance_resample():
    rng = np.random.default_rng(0)
    assert set(rdpf.low_variance_resample(np.array([0, 1.0, 0, 0]), rng)) == {1}
    idx = rdpf.low_variance_resample(np.full(8, 1 / 8), rng)
    assert sorted(idx) == list(range(8))


@pytest.fixture(scope="module")
def los():
    return scene.los_line_2d(0, n_tags=5)


def test_rdpf1_los_2d_accuracy(los):
    raw, ref = [], []
    for epc in los.reads.epcs():
        p = make_problem(los.reads.for_epc(epc), los.boxes[epc])
        r = rdpf.rdpf1(p, 100000, sigma_m=los.sigma_m, seed=1)
        raw.append(np.linalg.norm(r.x - los.truth[epc]))
        rr = refine.refine_if_better(p, r.x)
        ref.append(np.linalg.norm(rr.x - los.truth[epc]))
        assert p.free[2] == False and rr.x[2] == 0.0  # noqa: E712  (2D: z fixed)
    assert np.mean(raw) < 0.02          # seed: < 2 cm
    assert np.mean(ref) <= 0.015        # target
    assert np.mean(ref) < np.mean(raw)  # refinement improves


def test_rdpf1_with_resampling_and_epochs(los):
    epc = los.reads.epcs()[0]
    p = make_problem(los.reads.for_epc(epc), los.boxes[epc])
    r = rdpf.rdpf1(p, 30000, sigma_m=los.sigma_m, n_epochs=2, resample=True, roughen=0.2, seed=2)
    assert np.linalg.norm(r.x - los.truth[epc]) < 0.05
    # the offset estimate matches the truth (antenna + tag offsets), circularly
    true_th = (los.offsets["antennas"]["1"] + los.offsets["tags"][epc]) % (2 * math.pi)
    assert abs(refine.wrap(r.theta[0] - true_th)) < 0.6


def test_rdpf2_theta_grid_and_combinations(los):
    epc = los.reads.epcs()[1]
    p = make_problem(los.reads.for_epc(epc), los.boxes[epc])
    ev = rdpf.rdpf2(p, 10000, sigma_m=los.sigma_m, n_theta=24, seed=0)
    mean = rdpf.rdpf2(p, 10000, sigma_m=los.sigma_m, n_theta=24, combine="mean", seed=0)
    assert ev.trace.shape == (24, 3) and len(ev.thetas) == 24
    assert np.linalg.norm(ev.x - los.truth[epc]) < 0.02
    # the seed's plain mean over theta is biased along the range; evidence weighting is not
    assert np.linalg.norm(ev.x - los.truth[epc]) < np.linalg.norm(mean.x - los.truth[epc])
    assert rdpf.multipath_score(ev, LAM) < 0.35


def test_multipath_score_on_synthetic_traces():
    th = np.arange(32) * 2 * math.pi / 32
    smooth = np.stack([np.zeros(32), 1 + LAM * th / (4 * math.pi), np.zeros(32)], 1)
    erratic = np.random.default_rng(0).uniform(0, 1, (32, 3))
    mk = lambda tr: rdpf.PFResult(tr[0], np.zeros(1), np.eye(3), 1, 0, "rdpf2", 1, trace=tr, thetas=th)  # noqa: E731
    assert rdpf.multipath_score(mk(smooth), LAM) == 0.0
    assert rdpf.multipath_score(mk(erratic), LAM) > 0.8


def test_refine_covariance_matches_crlb(los):
    ratios = []
    for epc in los.reads.epcs():
        p = make_problem(los.reads.for_epc(epc), los.boxes[epc])
        r = refine.refine_ml(p, los.truth[epc] + np.array([0.01, -0.01, 0]))
        crlb = refine.crlb_position(p, los.truth[epc], 0.1)
        ratios.append(np.sqrt(r.cov[1, 1] / crlb[1, 1]))
        assert r.quality > 0.9 and r.residual_rms == pytest.approx(0.1, rel=0.25)
    assert 0.7 < np.median(ratios) < 1.4


def test_sparse_reads_within_5cm():
    sc = scene.los_line_2d(1, n_tags=5, sparse=True)
    gaps = np.diff(sc.reads.for_epc(sc.reads.epcs()[0]).xyz[:, 0])
    assert gaps.min() > LAM / 8
    errs = [np.linalg.norm(refine.search_and_refine(make_problem(sc.reads.for_epc(e), sc.boxes[e])).x - sc.truth[e])
            for e in sc.reads.epcs()]
    assert np.mean(errs) <= 0.05


def test_library_3d_three_unknown_offsets_with_wall():
    sc = scene.library_3d(2, n_tags=6)
    errs = []
    for epc in sc.reads.epcs():
        p = make_problem(sc.reads.for_epc(epc), sc.boxes[epc])
        assert p.n_groups >= 2
        los = refine.search_and_refine(p, n_particles=20000)
        w = refine.wall_search_and_refine(p, los.x, sc.walls, n_points=1500)
        errs.append(np.linalg.norm(w.x - sc.truth[epc]))
    assert np.mean(errs) <= 0.15


def test_fixed_offsets_path():
    sc = scene.los_line_2d(4, n_tags=1)
    epc = sc.reads.epc[0]
    tr = sc.reads.for_epc(epc)
    tr.phase_rad = (tr.phase_rad - sc.offsets["antennas"]["1"] - sc.offsets["tags"][epc]) % (2 * math.pi)
    p = make_problem(tr, sc.boxes[epc], fixed_offsets=True)
    r = rdpf.rdpf1(p, 50000, sigma_m=0.035, seed=0)
    assert np.isnan(r.theta).all() and np.linalg.norm(r.x - sc.truth[epc]) < 0.03
    assert np.linalg.norm(refine.search_and_refine(p).x - sc.truth[epc]) < 0.005


def test_ml_robust_to_outliers_pi_flips_and_quantization():
    sc = scene.scene_by_name("los2d-robust", seed=3, quick=True)
    errs = [np.linalg.norm(refine.search_and_refine(make_problem(sc.reads.for_epc(e), sc.boxes[e])).x - sc.truth[e])
            for e in sc.reads.epcs()]
    assert np.mean(errs) < 0.01
