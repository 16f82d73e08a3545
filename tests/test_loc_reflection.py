"""K-path reflection model, known-wall and joint wall + tag solves, the wall CLI module."""

import argparse
import json
import math

import numpy as np
import pytest

from sdr_reader.errors import InputError
from sdr_reader.localization import bench_wall, reflection as rf

FREQ = 866.9e6
LAM = rf.C_LIGHT / FREQ
WALL = rf.Wall((0.0, 0.0), math.pi / 2)   # the line x = 0


def test_wall_image_and_eq_3_7():
    w = rf.Wall((1.5, -2.0), math.pi / 2)
    assert np.allclose(w.image([0.84, 2.8]), [2 * 1.5 - 0.84, 2.8])
    reader = np.array([[0.3, 0.0], [1.0, 0.5]])
    tag = np.array([0.84, 2.8])
    dr = np.linalg.norm(reader - w.image(tag), axis=1)
    eq37 = np.sqrt((2 * 1.5 - tag[0] - reader[:, 0]) ** 2 + (tag[1] - reader[:, 1]) ** 2)
    assert np.allclose(dr, eq37)
    tilted = rf.Wall((0.0, 0.0), math.radians(30))
    p = np.array([0.2, 1.1])
    assert np.allclose(tilted.image(tilted.image(p)), p)
    assert tilted.signed_distance(tilted.image(p)) == pytest.approx(-tilted.signed_distance(p))
    assert WALL.shifted(0.25).distance_to(WALL, p) == pytest.approx(0.25)


def test_round_trip_channel_is_the_three_path_model():
    """h^2 = LoS + 2 Gamma (first order) + Gamma^2 (second order) with the model's columns."""
    reader = np.column_stack([np.linspace(1.0, 2.2, 40), np.zeros(40)])
    tag = np.array([0.84, 2.8])
    g = -0.5
    h2 = rf.round_trip_channel(reader, tag, LAM, WALL, g)
    cols = [rf.path_columns(reader, [FREQ], tag[None, :], WALL, k)[:, 0] for k in (0, 1, 2)]
    # raw columns are (lambda/4pi)^2 (4pi d_ref/lambda)^2 x (path loss) = path loss at d_ref = 1 m
    model = cols[0] + 2 * g * cols[1] + g * g * cols[2]
    assert np.allclose(h2, model, rtol=1e-10, atol=0)


def test_measurement_order_frequency_fastest():
    reader = np.array([[0.0, 0.0], [0.1, 0.0]])
    A = rf.path_columns(reader, [866e6, 868e6], np.array([[0.0, 1.0]]), None, 0)
    lam = rf.C_LIGHT / np.array([866e6, 868e6])
    d = np.array([1.0, math.hypot(0.1, 1.0)])
    expect_phase = -4 * np.pi * np.array([d[0] / lam[0], d[0] / lam[1], d[1] / lam[0], d[1] / lam[1]])
    assert np.allclose(np.angle(A[:, 0] * np.exp(-1j * expect_phase)), 0, atol=1e-9)


def _trial(seed, tag, track_m=1.2):
    return bench_wall.foil_wall_trial(np.random.default_rng(seed), tag, track_m=track_m)


def test_known_wall_beats_los_near_the_wall():
    y, reader, t, wall, _ = _trial(11, (0.84, 2.8))
    grid = rf.grid_points(t[0] - 0.8, t[0] + 1.1, t[1] - 0.9, t[1] + 1.0, 0.03)
    los = rf.solve_los(y, reader, [FREQ], grid)
    kw = rf.solve_known_wall(y, reader, [FREQ], grid, wall, (1,))
    e_los, e_kw = np.linalg.norm(los.xy - t), np.linalg.norm(kw.xy - t)
    assert e_kw < 0.1 and e_kw < 0.7 * e_los
    assert kw.residual < los.residual and kw.path_power[1] > 0.1


def test_joint_wall_search_finds_the_wall():
    y, reader, t, wall, _ = _trial(3, (0.84, 2.8), track_m=2.0)
    grid = rf.grid_points(t[0] - 0.9, t[0] + 0.9, t[1] - 0.9, t[1] + 0.9, 0.03)
    fit = rf.joint_wall_tag(y, reader, [FREQ], grid, wall.shifted(-0.47), np.arange(0, 1.0001, 0.2),
                            (1, 2), n_random=4)
    los = rf.solve_los(y, reader, [FREQ], grid)
    assert fit.wall.distance_to(wall, t) < 0.05
    assert np.linalg.norm(fit.xy - t) < 0.05 < np.linalg.norm(los.xy - t)
    assert fit.n_solves == 10


class _UI:
    def info(self, m):
        pass

    verbose = warn = info


def _run(argv):
    from sdr_reader.commands import localize_wall as cmd
    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    return cmd.run(p.parse_args(argv), _UI())


def test_cli_known_wall_and_bad_input(tmp_path):
    y, reader, t, wall, _ = _trial(11, (0.84, 2.8))
    reads = tmp_path / "r.jsonl"
    with open(reads, "w") as fh:
        for (x, yy), v in zip(reader, y):
            fh.write(json.dumps({"epc": "AA", "phase_rad": float(-np.angle(v) % (2 * np.pi)),
                                 "rssi_dbm": float(20 * np.log10(abs(v))), "antenna_xyz": [x, yy, 1.5],
                                 "freq_hz": FREQ}) + "\n")
        fh.write(json.dumps({"epc": "BB", "phase_rad": 1.0, "antenna_xyz": [0, 0], "freq_hz": FREQ}) + "\n")
    out = tmp_path / "o.jsonl"
    box = f"{t[0] - 0.8:.3f},{t[0] + 1.1:.3f},{t[1] - 0.9:.3f},{t[1] + 1.0:.3f}"
    assert _run([str(reads), "--search", box, "--wall", "0,0,90", "--out", str(out)]) == 0
    recs = {r["epc"]: r for r in map(json.loads, open(out))}
    assert math.dist([recs["AA"]["x"], recs["AA"]["y"]], t) < 0.1 and recs["AA"]["reliable"]
    assert recs["BB"]["reliable"] is False and "fewer than 3" in recs["BB"]["notes"]
    with pytest.raises(InputError, match="--search"):
        _run([str(reads), "--search", "1,0,0,1", "--out", str(out)])
    with pytest.raises(InputError, match="--orders"):
        _run([str(reads), "--search", box, "--orders", "3", "--wall", "0,0,90", "--out", str(out)])
    with open(reads, "a") as fh:
        fh.write(json.dumps({"epc": "CC", "phase_rad": float("nan"), "antenna_xyz": [0, 0], "freq_hz": FREQ})
                 .replace("NaN", "NaN") + "\n")
    with pytest.raises(InputError, match="non-finite"):
        _run([str(reads), "--search", box, "--out", str(out)])


def test_cli_wall_search_shares_one_wall(tmp_path):
    rng = np.random.default_rng(5)
    reads = tmp_path / "w.jsonl"
    truth = {}
    with open(reads, "w") as fh:
        for epc, tag in (("T1", (0.84, 2.8)), ("T2", (1.3, 2.9))):
            y, reader, t, wall, _ = bench_wall.foil_wall_trial(rng, tag, track_m=2.0, gamma=-0.6)
            truth[epc] = t
            for (x, yy), v in zip(reader, y):
                fh.write(json.dumps({"epc": epc, "phase_rad": float(-np.angle(v) % (2 * np.pi)),
                                     "rssi_dbm": float(20 * np.log10(abs(v))), "antenna_xyz": [x, yy],
                                     "freq_hz": FREQ}) + "\n")
    out = tmp_path / "o.jsonl"
    assert _run([str(reads), "--search=0.5,1.7,2.3,3.4", "--grid-step", "0.04",
                 "--wall-search=-0.5,0,90,0,1,0.25", "--out", str(out)]) == 0
    recs = {r["epc"]: r for r in map(json.loads, open(out))}
    assert recs["T1"]["wall_x0"] == recs["T2"]["wall_x0"]
    assert abs(recs["T1"]["wall_x0"]) < 0.05
    for epc, t in truth.items():
        assert math.dist([recs[epc]["x"], recs[epc]["y"]], t) < 0.06
