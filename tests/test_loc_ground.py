"""Ground-aware multistatic refinement: model conventions, exact recovery, shared floor."""

import numpy as np
import pytest

from sdr_reader.localization import bench_multistatic, ground as gr, multistatic as mst, multistatic_scene as ms


def _clean_scene(height=1.2, n_rx=3, n=6, seed=3, gamma=-0.5):
    st = ms.seed_setup(height, n_rx=n_rx)
    dz = (-0.4, 0.4) if n_rx == 4 else (0.0, 0.0)
    sc = ms.simulate_scene(st, n, 5, noise_deg=0.0, seed=seed, dz_m=dz, ground_gamma=gamma,
                           rssi_sigma_db=0.0, tone_snr_db=300.0)
    return st, sc, bench_multistatic.calibrated_phases(sc), mst.Geometry(st.tx_xyz, st.rx_xyz, st.wavelength)


def test_link_matches_the_scene_channel():
    st = ms.seed_setup(0.9, n_rx=4)
    tags = ms.random_tags(np.random.default_rng(0), st, 7, dz_m=(-0.4, 0.4))
    for gamma in (-0.5, 0.3 + 0.4j):
        want = ms.link_channel(st.rx_xyz[None, :, :], tags[:, None, :], st.wavelength, gamma)
        got = gr.link(st.rx_xyz, tags, st.wavelength, gamma, gr.GroundModel())
        assert np.allclose(got, want, rtol=1e-12, atol=0)
    iso = gr.link(st.rx_xyz, tags, st.wavelength, -0.5, gr.GroundModel(pattern_exp=0.0))
    assert not np.allclose(iso, want)


def test_tone_bounce_is_modelled_not_a_bias():
    st, sc, ph, g = _clean_scene()
    to = lambda v: g.to_global(v[0], v[1], 0.0)
    for p in range(len(sc.tags)):
        obs = gr.observations(ph[p], sc.amplitudes[p])
        s, q = g.to_local(sc.tags[p][None])[0][:2]
        truth = np.array([s, q, -0.5, 0.0])
        with_tone = gr.GroundProblem(g.rx, g.wavelength, obs, gr.GroundModel(), to, sc.tone_xyz)
        without = gr.GroundProblem(g.rx, g.wavelength, obs, gr.GroundModel(), to, None)
        r_t = with_tone.residuals(truth) * np.r_[obs.sig_phi[1:], obs.sig_log[1:]]
        r_0 = without.residuals(truth) * np.r_[obs.sig_phi[1:], obs.sig_log[1:]]
        assert np.max(np.abs(r_t)) < 1e-9
        # the tone (1 m ahead of Rx1-Rx2, off Rx3's axis) bounces: Rx3's offset is biased
        assert abs(r_0[1]) > 0.01 and abs(r_0[0]) < 1e-9


def test_exact_recovery_3d_free_gamma():
    st, sc, ph, g = _clean_scene(n_rx=4, gamma=-0.4 + 0.2j)
    for p in range(len(sc.tags)):
        e = mst.locate_ground(ph[p], g, sc.amplitudes[p], sc.tone_xyz, q_window=(0.3, 2.5))
        assert np.linalg.norm(e.xyz - sc.tags[p]) < 2e-3
        assert abs(e.gamma - (-0.4 + 0.2j)) < 0.02
        # the closed form is biased by the bounce on the same data
        c = mst.locate(ph[p], g, "equating", q_window=(0.3, 2.5))
        assert np.linalg.norm(c.xyz - sc.tags[p]) > 5 * np.linalg.norm(e.xyz - sc.tags[p])


def test_2d_free_gamma_is_flagged_and_known_gamma_is_exact():
    st, sc, ph, g = _clean_scene(n_rx=3, gamma=-0.4 + 0.2j)
    for p in range(len(sc.tags)):
        # 4 data (2 phase, 2 amplitude ratios) for 4 unknowns: not checkable, flagged
        e = mst.locate_ground(ph[p], g, sc.amplitudes[p], sc.tone_xyz, q_window=(0.3, 2.5))
        assert not e.reliable and "exactly determined" in e.notes
        k = mst.locate_ground(ph[p], g, sc.amplitudes[p], sc.tone_xyz, gamma=-0.4 + 0.2j, q_window=(0.3, 2.5))
        assert np.linalg.norm(k.xyz - sc.tags[p]) < 2e-3 and k.reliable


def test_gamma_linear_is_exact_without_tone_error():
    st = ms.seed_setup(1.2, n_rx=3)
    g = mst.Geometry(st.tx_xyz, st.rx_xyz, st.wavelength)
    tag = np.array([0.3, 1.1, 1.2])
    h = gr.link(st.rx_xyz, tag, st.wavelength, 0.2 - 0.6j, gr.GroundModel())
    r = h / h[0]
    obs = gr.Observations(dphi=-np.angle(r), sig_phi=np.full(3, 1e-3), dlog=np.log(np.abs(r)),
                          sig_log=np.full(3, 1e-3))
    s, q = g.to_local(tag[None])[0][:2]
    prob = gr.GroundProblem(g.rx, g.wavelength, obs, gr.GroundModel(), lambda v: g.to_global(v[0], v[1]), None)
    assert abs(prob.gamma_linear(np.array([s, q])) - (0.2 - 0.6j)) < 1e-9


def test_shared_gamma_ignores_outliers():
    rng = np.random.default_rng(1)
    z = -0.45 + 0.02 * (rng.standard_normal(40) + 1j * rng.standard_normal(40))
    z[:8] = 0.9 + 0.9j   # wrong minima
    m = gr.shared_gamma(list(z))
    assert abs(m - (-0.45)) < 0.03
    assert abs(np.mean(z) - (-0.45)) > 0.2   # a plain mean would not


@pytest.mark.parametrize("n_rx,target", [(3, 0.09), (4, 0.069)])
def test_shared_floor_beats_closed_form_on_ground_scene(n_rx, target):
    h = 0.9  # the hardest height: strongest bounce
    st = ms.seed_setup(h, n_rx=n_rx)
    dz = (-0.4, 0.4) if n_rx == 4 else (0.0, 0.0)
    sc = ms.simulate_scene(st, 16, 20, 1.0, seed=11, dz_m=dz)
    ph = bench_multistatic.calibrated_phases(sc)
    g = mst.Geometry(st.tx_xyz, st.rx_xyz, st.wavelength)
    kw = dict(q_window=(0.3, 2.5), z_window=(h - 0.8, h + 0.8))
    est, G = mst.locate_ground_shared(list(ph), g, list(sc.amplitudes), sc.tone_xyz, **kw)
    err = np.array([np.linalg.norm(e.xyz - t) for e, t in zip(est, sc.tags)])
    ref = np.array([np.linalg.norm(mst.locate(ph[p], g, "equating", **kw).xyz - sc.tags[p]) for p in range(16)])
    assert np.mean(err) <= target and np.mean(err) < 0.5 * np.mean(ref)
    assert abs(G - (-0.5)) < 0.25   # Gamma itself is a nuisance; 16 positions
    assert all(e.method == "ground_shared" and e.cov is not None for e in est)


def test_bad_inputs():
    st, sc, ph, g = _clean_scene(n=1)
    with pytest.raises(ValueError, match="shape"):
        mst.locate_ground(ph[0], g, sc.amplitudes[0][:, :2])
    bad = sc.amplitudes[0].copy()
    bad[0, 1] = 0.0
    with pytest.raises(ValueError, match="positive"):
        mst.locate_ground(ph[0], g, bad)
    nanph = ph[0].copy()
    nanph[1, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        mst.locate_ground(nanph, g, sc.amplitudes[0])
    # a window that excludes the tag: flagged, no position
    e = mst.locate_ground(ph[0], g, sc.amplitudes[0], sc.tone_xyz, q_window=(2.6, 3.0))
    assert not e.reliable and np.all(np.isnan(e.xyz))
