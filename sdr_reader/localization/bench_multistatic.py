"""Bench: the seed's multistatic setup (antennas at 0.9/1.2/1.5 m) — DoA, 2D and 3D.

Scenes from :mod:`multistatic_scene` (seeded): Tx at x = -0.5, Rx1 0, Rx2 0.15, Rx3 0.6 m on
one horizontal line, Rx4 0.15 m above Rx1 for 3D; tags 0.6-1.7 m away at DoA -40..40 deg
(3D: height +-0.4 m); ``n_reads`` reads per position with Gaussian phase noise; ground
reflection (floor Gamma -0.5 seen through the antennas' pattern) unless the scene name
says ``noground``; per-receiver offsets removed by the simulated tone calibration (whose
tone also bounces off the floor). Rows: {scene, method, n, mae_m | mae_deg, rmse, median,
p90, runtime_s, notes}; runtime is the mean wall-clock time per position.

Ground-aware rows (:mod:`ground`, on the same scenes and calibrated phases as the closed
forms, plus the simulated RSSI amplitudes): ``ground`` fits position + a free floor Gamma
per position; ``ground_shared`` fits one Gamma for the floor from all positions of the
scene (their measurements only) and refits each position with it (runtime: the free fit
plus its share of the shared stage); ``ground_shared_iso`` is the same with an isotropic
antenna model (pattern mismatch check: the scene's antennas are patches). The truth is
used only to score.
"""

import time
from typing import Dict, List

import numpy as np

from . import doa
from . import multistatic as mst
from . import multistatic_scene as ms
from . import tone_calibration as tc


def _row(scene, method, errs, times, unit, notes):
    e = np.asarray(errs, dtype=float)
    ok = np.isfinite(e)
    n_fail = int((~ok).sum())
    e = e[ok] if ok.any() else np.array([np.nan])
    note = notes + (f"; {n_fail} without solution" if n_fail else "")
    return {"scene": scene, "method": method, "n": int(ok.sum()), unit: float(np.mean(e)),
            "rmse": float(np.sqrt(np.mean(e ** 2))), "median": float(np.median(e)),
            "p90": float(np.percentile(e, 90)), "runtime_s": float(np.mean(times)), "notes": note}


def calibrated_phases(scene: ms.MultistaticScene) -> np.ndarray:
    """Scene phases (P, N, M) corrected with the offsets from its own tone record."""
    st = scene.setup
    cal = tc.calibrate_tone(scene.tone, st.ids, st.freq_hz, tone_xyz=scene.tone_xyz,
                            antenna_xyz=st.rx_xyz)
    return np.mod(scene.phases + cal.offsets_for(st.ids, st.freq_hz)[None, None, :], 2 * np.pi)


def doa_rows(height: float, noise_deg: float, n_pos: int, n_reads: int, seed: int) -> List[Dict]:
    st = ms.seed_setup(height, n_rx=3)
    sc = ms.simulate_scene(st, n_pos, n_reads, noise_deg, seed=seed)
    ph = calibrated_phases(sc)
    dx = float(np.linalg.norm(st.rx_xyz[1] - st.rx_xyz[0]))
    truth = np.array([doa.true_doa(t, st.rx_xyz[0], st.rx_xyz[1]) for t in sc.tags])
    rows = []
    for method in ("elldoa", "elldoa_ellipses", "music"):
        errs, times = [], []
        for p in range(len(sc.tags)):
            t0 = time.perf_counter()
            th = mst.doa_pair(ph[p][:, :2], dx, st.wavelength, method,
                              x_tx=float(st.tx_xyz[0] - st.rx_xyz[0][0]),
                              amplitudes=sc.amplitudes[p][:, :2])
            times.append(time.perf_counter() - t0)
            errs.append(abs(np.rad2deg(th - truth[p])))
        rows.append(_row(f"multistatic_doa_h{height:.1f}_noise{noise_deg:g}deg_{n_reads}reads", method, errs, times,
                         "mae_deg", sc.notes))
    return rows


def loc_rows(height: float, n_rx: int, noise_deg: float, n_pos: int, n_reads: int, seed: int,
             ground: bool = True, ground_methods: bool = True, mismatch: bool = False) -> List[Dict]:
    st = ms.seed_setup(height, n_rx=n_rx)
    dz = (-0.4, 0.4) if n_rx == 4 else (0.0, 0.0)
    sc = ms.simulate_scene(st, n_pos, n_reads, noise_deg, seed=seed, dz_m=dz,
                           ground_gamma=-0.5 if ground else 0.0)
    ph = calibrated_phases(sc)
    g = mst.Geometry(st.tx_xyz, st.rx_xyz, st.wavelength)
    rows = []
    dim = "3d" if n_rx == 4 else "2d"
    scene = (f"multistatic_{dim}_h{height:.1f}_noise{noise_deg:g}deg_{n_reads}reads"
             + ("" if ground else "_noground"))
    for method in mst.METHODS_2D:
        errs, times = [], []
        for p in range(len(sc.tags)):
            t0 = time.perf_counter()
            e = mst.locate(ph[p], g, method, q_window=(0.3, 2.5),
                           z_window=(height - 0.8, height + 0.8))
            times.append(time.perf_counter() - t0)
            errs.append(float(np.linalg.norm(e.xyz - sc.tags[p])))
        rows.append(_row(scene, method, errs, times, "mae_m", sc.notes))
    if ground_methods:
        rows += ground_rows(sc, ph, g, scene, height, mismatch)
    return rows


def ground_rows(sc: ms.MultistaticScene, ph: np.ndarray, g: "mst.Geometry", scene: str, height: float,
                mismatch: bool = False) -> List[Dict]:
    """Rows of the ground-aware methods on one scene (see the module docstring)."""
    from . import ground as gr
    kw = dict(q_window=(0.3, 2.5), z_window=(height - 0.8, height + 0.8))
    P = len(sc.tags)
    rows = []
    models = [("", gr.GroundModel())] + ([("_iso", gr.GroundModel(pattern_exp=0.0))] if mismatch else [])
    for suffix, model in models:
        free, t_free = [], []
        for p in range(P):
            t0 = time.perf_counter()
            free.append(mst.locate_ground(ph[p], g, sc.amplitudes[p], sc.tone_xyz, model, **kw))
            t_free.append(time.perf_counter() - t0)
        if not suffix:
            rows.append(_row(scene, "ground", [np.linalg.norm(e.xyz - t) for e, t in zip(free, sc.tags)],
                             t_free, "mae_m", sc.notes + "; free Gamma per position"))
        est, G = mst.locate_ground_shared(list(ph), g, list(sc.amplitudes), sc.tone_xyz, model,
                                          free=free, **kw)
        times = [tf + e.runtime_s for tf, e in zip(t_free, est)]
        rows.append(_row(scene, "ground_shared" + suffix, [np.linalg.norm(e.xyz - t) for e, t in zip(est, sc.tags)],
                         times, "mae_m", sc.notes + f"; shared Gamma {G.real:+.2f}{G.imag:+.2f}j over {P} positions"))
    return rows


def run(seed: int = 0, quick: bool = False, ground_methods: bool = True) -> List[Dict]:
    """All multistatic rows (DoA in degrees, 2D/3D in metres); ``n`` counts the positions
    with a solution (the notes say how many had none). ``quick``: height 1.2 m, 30
    positions, ground-aware rows on the 1-degree scenes only; ``ground_methods`` False
    leaves the ground-aware rows out."""
    n_pos = 30 if quick else 100
    heights = (1.2,) if quick else (0.9, 1.2, 1.5)
    rows: List[Dict] = []
    for h in heights:
        for noise, reads in (((10.0, 20),) if quick else ((1.0, 20), (10.0, 20), (25.0, 20), (10.0, 1))):
            rows += doa_rows(h, noise, n_pos, reads, seed)
    for h in heights:
        for noise, reads in (((1.0, 20), (10.0, 20)) if quick else
                             ((1.0, 20), (10.0, 20), (25.0, 20), (10.0, 100))):
            gm = ground_methods and (noise == 1.0 or not quick)
            rows += loc_rows(h, 3, noise, n_pos, reads, seed, ground_methods=gm,
                             mismatch=gm and noise == 1.0 and not quick)
    for h in heights:
        for noise in ((1.0,) if quick else (1.0, 25.0)):
            rows += loc_rows(h, 4, noise, n_pos, 20, seed, ground_methods=ground_methods,
                             mismatch=ground_methods and noise == 1.0 and not quick)
            rows += loc_rows(h, 4, noise, n_pos, 20, seed, ground=False,
                             ground_methods=ground_methods and not quick)
    return rows


def print_table(rows: List[Dict]) -> None:
    """Plain-text table of the rows (errors in cm or degrees)."""
    print(f"{'scene':<48} {'method':<18} {'n':>4} {'mae':>7} {'rmse':>7} {'median':>7} {'p90':>7} {'ms/pos':>8}")
    for r in rows:
        deg = "mae_deg" in r
        k = 1.0 if deg else 100.0
        mae = r["mae_deg"] if deg else r["mae_m"]
        print(f"{r['scene']:<48} {r['method']:<18} {r['n']:>4} {mae * k:>7.2f} {r['rmse'] * k:>7.2f} "
              f"{r['median'] * k:>7.2f} {r['p90'] * k:>7.2f} {r['runtime_s'] * 1e3:>8.1f}"
              + ("  deg" if deg else "  cm"))


if __name__ == "__main__":  # pragma: no cover - manual run
    import sys
    print_table(run(quick="--quick" in sys.argv))
