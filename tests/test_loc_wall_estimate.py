"""Unknown shared wall (sdr_reader.localization.wall_estimate) on the 3D library scene."""

import math

import numpy as np
import pytest

from sdr_reader.localization import refine as rf
from sdr_reader.localization import scene
from sdr_reader.localization import wall_estimate as we
from sdr_reader.localization.reads import make_problem


@pytest.fixture(scope="module")
def lib():
    sc = scene.library_3d(seed=1, n_tags=7, n_reads=220)
    epcs = sc.reads.epcs()
    probs = [make_problem(sc.reads.for_epc(e), sc.boxes[e]) for e in epcs]
    los = [rf.search_and_refine(p, rng=np.random.default_rng(0)) for p in probs]
    return sc, epcs, probs, los


def test_frame_normal_and_wall():
    fr = we.make_frame(np.array([[0.0, 0, 1], [2.0, 0, 1]]), np.array([[1.0, 1.0, 0.5]]))
    assert np.allclose(fr.u, [0, 1, 0]) and np.allclose(fr.v, [-1, 0, 0])
    assert np.allclose(fr.normal(0, 0), [0, 1, 0])
    assert np.allclose(fr.normal(math.radians(90), 0), [-1, 0, 0], atol=1e-12)
    w = fr.wall(0.0, 0.0, 1.2)
    assert np.allclose(w.point, [1.0, 1.2, 1.0]) and np.allclose(w.unit_normal(), [0, 1, 0])


def test_wall_profile_peaks_at_truth_with_the_true_wall(lib):
    """The one-wall profiled likelihood is maximal (= mean cos of the noise) at the true tag
    position with the true wall, and lower with the wall moved by lambda/8."""
    sc, epcs, probs, _ = lib
    p, t = probs[0], sc.truth[epcs[0]]
    w = sc.walls[0]
    moved = scene.Wall((0.0, 1.2 + 0.043, 0.0), (0.0, 1.0, 0.0), -0.5)
    s_true = we.wall_profile(p, t[None, :], [w], -0.5)[0]
    s_moved = we.wall_profile(p, t[None, :], [moved], -0.5)[0]
    s_los = we.wall_profile(p, t[None, :], [w], 0.0)[0]
    assert s_true > 0.93 and s_true > s_moved + 0.02 and s_true > s_los + 0.02


def test_estimate_wall_position_and_tags(lib):
    sc, epcs, probs, los = lib
    est = we.estimate_wall(probs, los)
    tw = sc.walls[0]
    centre = np.mean([sc.truth[e] for e in epcs], axis=0)
    assert est.distance_error(tw, centre) < 0.03
    assert est.angle_error_deg(tw) < 3.0
    assert -0.7 < est.wall.gamma < -0.3
    assert est.score > est.los_score + 0.002
    los_err = [np.linalg.norm(l.x - sc.truth[e]) for l, e in zip(los, epcs)]
    # the joint fit's own tag positions are already wall-aware
    joint_err = [np.linalg.norm(x - sc.truth[e]) for x, e in zip(est.positions, est.tags)]
    assert np.median(joint_err) < 0.03 and np.median(joint_err) < 0.3 * np.median(los_err), (joint_err, los_err)
    # and per-tag known-wall ML with the estimated wall beats LoS
    p, l, e = probs[0], los[0], epcs[0]
    x = we.locate_with_wall(p, [est.wall], l).x
    assert np.linalg.norm(x - sc.truth[e]) < 0.03


def test_no_wall_scene_gains_little(lib):
    """Line-of-sight reads (no wall): the joint wall fit barely beats LoS, so the CLI keeps LoS."""
    from sdr_reader.commands.localize import WALL_MIN_GAIN
    sc = scene.library_3d(seed=3, n_tags=3, n_reads=200, wall_gamma=0.0, outlier_frac=0.0)
    epcs = sc.reads.epcs()
    probs = [make_problem(sc.reads.for_epc(e), sc.boxes[e]) for e in epcs]
    los = [rf.search_and_refine(p, rng=np.random.default_rng(0)) for p in probs]
    est = we.estimate_wall(probs, los, max_tags=4, n_alternations=1, lobe_steps=())
    assert est.score - est.los_score < WALL_MIN_GAIN


def test_estimate_wall_needs_a_usable_tag(lib):
    _, _, probs, los = lib
    with pytest.raises(ValueError):
        we.estimate_wall([], [])
