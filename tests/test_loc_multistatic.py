"""Multistatic 2D/3D localization, the scene simulator, the bench and the CLI module."""

import argparse
import json
import math

import numpy as np
import pytest

from sdr_reader.errors import InputError
from sdr_reader.localization import bench_multistatic, multistatic as mst, multistatic_scene as ms


def _noise_free(setup, tags):
    h = ms.bistatic_channel(setup, tags, ground_gamma=0.0)
    return np.mod(-np.angle(h) + 0.7, 2 * np.pi)  # (P, M), a common offset 0.7


@pytest.mark.parametrize("method", mst.METHODS_2D)
def test_2d_exact_without_noise(method):
    st = ms.seed_setup(1.2, n_rx=3)
    tags = ms.random_tags(np.random.default_rng(0), st, 12)
    ph = _noise_free(st, tags)
    g = mst.Geometry(st.tx_xyz, st.rx_xyz, st.wavelength)
    errs = [np.linalg.norm(mst.locate(ph[p][None, :], g, method).xyz - tags[p]) for p in range(len(tags))]
    tol = 0.05 if method == "double_doa" else 1e-3  # far-field lines vs exact conics
    assert max(errs) < tol


def test_3d_exact_without_noise():
    st = ms.seed_setup(1.5, n_rx=4)
    tags = ms.random_tags(np.random.default_rng(1), st, 12, dz_m=(-0.4, 0.4))
    ph = _noise_free(st, tags)
    g = mst.Geometry(st.tx_xyz, st.rx_xyz, st.wavelength)
    for p in range(len(tags)):
        e = mst.locate(ph[p][None, :], g, "equating")
        assert np.linalg.norm(e.xyz - tags[p]) < 1e-3
        assert e.runtime_s > 0


def test_phase_differences_survive_a_random_common_phase():
    rng = np.random.default_rng(2)
    base = np.array([0.3, 1.0, 2.0])
    ph = np.mod(base[None, :] + rng.uniform(0, 6.3, (50, 1)), 2 * np.pi)
    d, se = mst.phase_differences(ph)
    assert np.allclose(d, [0.0, 0.7, 1.7], atol=1e-9) and np.all(se[1:] <= 1e-3)


def test_scene_and_estimators_on_ground_reflection_scene():
    st = ms.seed_setup(1.5, n_rx=3)
    sc = ms.simulate_scene(st, n_positions=40, n_reads=20, noise_deg=1.0, seed=4)
    ph = bench_multistatic.calibrated_phases(sc)
    g = mst.Geometry(st.tx_xyz, st.rx_xyz, st.wavelength)
    errs = np.array([np.linalg.norm(mst.locate(ph[p], g).xyz - sc.tags[p]) for p in range(40)])
    assert np.median(errs) < 0.08
    # uncalibrated phases are far worse: the calibration is doing its job
    raw = np.array([np.linalg.norm(mst.locate(sc.phases[p], g).xyz - sc.tags[p]) for p in range(40)])
    assert np.nanmedian(raw) > 2 * np.median(errs) or np.isnan(raw).sum() > 5


def test_geometry_rejects_bad_layouts():
    with pytest.raises(ValueError, match="lambda/2"):
        mst.Geometry([-0.5, 0, 1], [[0, 0, 1], [0.3, 0, 1], [0.6, 0, 1]], 0.345)
    with pytest.raises(ValueError, match="off the Rx1-Rx2 line"):
        mst.Geometry([-0.5, 0, 1], [[0, 0, 1], [0.15, 0, 1], [0.6, 0.2, 1]], 0.345)


def test_bench_rows_quick():
    rows = bench_multistatic.run(seed=0, quick=True)
    keys = {"scene", "method", "n", "rmse", "median", "p90", "runtime_s", "notes"}
    assert all(keys <= set(r) and ("mae_m" in r or "mae_deg" in r) for r in rows)
    by = {(r["scene"], r["method"]): r for r in rows}
    doa_e = by[("multistatic_doa_h1.2_noise10deg_20reads", "elldoa")]["mae_deg"]
    doa_m = by[("multistatic_doa_h1.2_noise10deg_20reads", "music")]["mae_deg"]
    assert doa_e <= 4.0 and doa_e <= doa_m + 0.05
    assert by[("multistatic_3d_h1.2_noise1deg_20reads_noground", "equating")]["mae_m"] < 0.05
    # ground-aware rows on the same ground-bounce scenes: targets met, closed forms not
    for dim, target in (("2d", 0.09), ("3d", 0.069)):
        sc = f"multistatic_{dim}_h1.2_noise1deg_20reads"
        shared = by[(sc, "ground_shared")]["mae_m"]
        assert shared <= target and shared < 0.5 * by[(sc, "equating")]["mae_m"]
        assert by[(sc, "ground_shared")]["runtime_s"] > 0      # measured (the figure is the benchmark's)
    assert (("multistatic_2d_h1.2_noise10deg_20reads", "ground") not in by)  # quick: 1-degree scenes only


class _UI:
    def __init__(self):
        self.msgs = []

    def info(self, m):
        self.msgs.append(m)

    verbose = warn = info


def _args(**kw):
    p = argparse.ArgumentParser()
    from sdr_reader.commands import localize_multistatic as cmd
    cmd.add_arguments(p)
    argv = [kw.pop("reads")]
    for k, v in kw.items():
        for x in (v if isinstance(v, list) else [v]):
            argv.append("--" + k.replace("_", "-") + "=" + x)
    return cmd, p.parse_args(argv)


def test_cli_end_to_end(tmp_path):
    st = ms.seed_setup(1.2, n_rx=3)
    sc = ms.simulate_scene(st, n_positions=2, n_reads=10, noise_deg=1.0, seed=5, ground_gamma=0.0)
    cal = bench_multistatic.tc.calibrate_tone(sc.tone, st.ids, st.freq_hz, tone_xyz=sc.tone_xyz,
                                              antenna_xyz=st.rx_xyz)
    cal.save(str(tmp_path / "cal.json"))
    reads = tmp_path / "reads.jsonl"
    with open(reads, "w") as fh:
        for p in range(2):
            for n in range(10):
                for i, a in enumerate(st.ids):
                    fh.write(json.dumps({"epc": f"E{p}", "phase_rad": float(sc.phases[p, n, i]),
                                         "antenna": a, "freq_hz": st.freq_hz, "round": n}) + "\n")
    rx = [f"{a}={x},{y},{z}" for a, (x, y, z) in zip(st.ids, st.rx_xyz)]
    cmd, args = _args(reads=str(reads), rx_xyz=rx, calibration=str(tmp_path / "cal.json"),
                      tx_xyz="-0.5,0,1.2", out=str(tmp_path / "o.jsonl"))
    assert cmd.run(args, _UI()) == 0
    out = [json.loads(l) for l in open(tmp_path / "o.jsonl")]
    for r in out:
        p = int(r["epc"][1])
        assert math.dist([r["x"], r["y"], r["z"]], sc.tags[p]) < 0.05
        assert r["reliable"] and r["n_reads"] == 10 and r["sigma_m"] is not None
    with open(reads, "a") as fh:
        fh.write(json.dumps({"epc": "E0", "phase_rad": None, "antenna": "rx1", "round": 0}) + "\n")
    with pytest.raises(InputError, match="phase_rad"):
        cmd.run(args, _UI())
    cmd, args = _args(reads=str(tmp_path / "missing.jsonl"), rx_xyz=rx, out=str(tmp_path / "o.jsonl"))
    with pytest.raises(InputError, match="cannot open"):
        cmd.run(args, _UI())
